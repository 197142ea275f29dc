"""The cooperative filter (lmsim_zenoh.filters.coop_ekf) on small simulated fleets: without robot sightings it is
N independent ekf_loc filters, with them the robots that see no landmarks are localized through the one that does."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lmsim_zenoh.core.config import NOISE_PROFILES, SimConfig, WorldConfig
from lmsim_zenoh.core.fleet import Fleet, robot_tours, tour_commands
from lmsim_zenoh.core.tour import TourConfig
from lmsim_zenoh.filters import EkfLoc, EkfSlam, noise_covariances
from lmsim_zenoh.filters.coop_ekf import CoopEkf, CoopOptions, CoopSlam, run_fleet

ALL_ROUND = {"fov_min": -math.pi, "fov_max": math.pi}


def _record(fleet: Fleet, cmds_of, steps: int):
    cmds, lm, rb, truth = [], [], [], []
    for t in range(steps):
        out = fleet.step(cmds_of(t))
        cmds.append([o.result.cmd for o in out])
        lm.append([np.column_stack([o.result.ids, o.result.ranges, o.result.bearings]) for o in out])
        rb.append([o.robots for o in out])
        truth.append(fleet.poses)
    return np.array(cmds), lm, rb, np.array(truth)


def _ate(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(np.sum((est[:, :, :2] - truth[:, :, :2]) ** 2, axis=2), axis=0))


def _coop(fleet: Fleet, use_robots: bool) -> CoopEkf:
    V, W = noise_covariances(fleet.cfg.noise)
    f = CoopEkf([s.init_pose for s in fleet.specs], V, W, options=CoopOptions(use_robots=use_robots))
    f.set_true_landmarks(fleet.landmarks.ids, fleet.landmarks.xy)
    return f


def test_without_robot_sightings_it_is_independent_ekf_loc() -> None:
    cfg = SimConfig(seed=2, noise=NOISE_PROFILES["high"])
    fleet = Fleet(cfg, 3)
    tours = robot_tours(fleet, TourConfig(num_iterations=500), seed=2)
    cmds, lm, rb, _ = _record(fleet, lambda t: tour_commands(tours), 500)
    assert sum(r.shape[0] for s in rb for r in s) > 0  # there were sightings to ignore
    f = _coop(fleet, use_robots=False)
    joint = run_fleet(f, cmds, lm, rb)
    V, W = noise_covariances(cfg.noise)
    for k, spec in enumerate(fleet.specs):
        e = EkfLoc(spec.init_pose, V, W)
        e.set_true_landmarks(fleet.landmarks.ids, fleet.landmarks.xy)
        for t in range(len(cmds)):
            e.predict(*cmds[t, k])
            e.update(lm[t][k][:, 0].astype(np.int64), lm[t][k][:, 1], lm[t][k][:, 2])
            assert np.allclose(joint[t, k], e.x, rtol=0, atol=1e-9), (k, t)
        assert np.allclose(f.pose_cov(k), e.P, rtol=0, atol=1e-12)
    assert f.stats()["robot_used"] == 0


@pytest.mark.parametrize("seed", [0, 1])
def test_sightings_localize_robots_that_see_no_landmarks(seed: int) -> None:
    """Robots 1 and 2 have no sensor of their own; robot 0 sees landmarks all round within 4 m and them, 1 m away
    on either side: five independent filters leave 1 and 2 dead-reckoning, the cooperative one keeps them
    within a few centimetres (measured: 0.06-0.08 m against 0.6-1.4 m)."""
    cfg = SimConfig(world=WorldConfig(num_landmarks=20), seed=seed, noise=NOISE_PROFILES["high"],
                    init_pose=(-8.0, -3.0, 0.0))
    fleet = Fleet(cfg, [{"sensor": {"range_max": 4.0, **ALL_ROUND}},
                        {"init_pose": [-8.0, -2.0, 0.0], "sensor": {"range_max": 0.0}},
                        {"init_pose": [-8.0, -4.0, 0.0], "sensor": {"range_max": 0.0}}])
    cmds, lm, rb, truth = _record(fleet, lambda t: [(0.05, 0.0)] * 3, 400)
    assert all(lm[t][k].size == 0 and rb[t][k].size == 0 for t in range(400) for k in (1, 2))
    coop, alone = _coop(fleet, True), _coop(fleet, False)
    ate_coop, ate_alone = _ate(run_fleet(coop, cmds, lm, rb), truth), _ate(run_fleet(alone, cmds, lm, rb), truth)
    assert coop.stats()["robot_used"] == 800 and coop.stats()["robot_gated"] == 0
    assert np.all(ate_coop[1:] < 0.3 * ate_alone[1:]), (ate_coop, ate_alone)
    assert np.all(ate_coop[1:] < 0.15)
    assert ate_coop[0] < 0.15 and ate_alone[0] < 0.15  # robot 0 is localized either way


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="one per robot"):
        CoopEkf(np.zeros((2, 3)), np.zeros((3, 2, 2)), np.eye(2))
    with pytest.raises(ValueError, match="start poses"):
        CoopEkf(np.full((1, 3), np.nan), np.eye(2), np.eye(2))
    f = CoopEkf(np.zeros((2, 3)), np.eye(2) * 1e-4, np.eye(2) * 1e-4)
    with pytest.raises(ValueError, match="robot index"):
        f.predict(2, 0.1, 0.0)
    f.update_robots(0, [0, 5], [1.0, 1.0], [0.0, 0.0])  # itself and an unknown robot: skipped
    f.update_robots(0, [1], [1.0], [0.0])  # both estimates at the origin: nothing to linearise about
    assert f.stats()["robot_used"] == 0 and f.stats()["robot_gated"] == 1
    assert np.array_equal(f.poses(), np.zeros((2, 3)))


def test_coop_slam_of_one_robot_is_ekf_slam() -> None:
    """One robot: the joint SLAM is the plain ekf_slam with known ids (to rounding), landmarks entered at first
    sight (CoopSlam has no observability constraint: ekf_slam's ``observability="standard"``)."""
    cfg = SimConfig(seed=2, noise=NOISE_PROFILES["high"])
    fleet = Fleet(cfg, 1)
    tours = robot_tours(fleet, TourConfig(num_iterations=600), seed=2)
    V, W = noise_covariances(cfg.noise)
    coop, alone = CoopSlam([fleet.specs[0].init_pose], V, W), EkfSlam(fleet.specs[0].init_pose, V, W,
                                                                          observability="standard")
    for _ in range(600):
        r = fleet.step(tour_commands(tours))[0].result
        coop.predict(0, *r.cmd)
        alone.predict(*r.cmd)
        coop.update_landmarks(0, r.ids, r.ranges, r.bearings)
        alone.update(r.ids, r.ranges, r.bearings)
        assert np.allclose(coop.pose(0), alone.estimate().pose, rtol=0, atol=1e-9)
    est = alone.estimate()
    ids, xy = coop.landmarks()
    assert len(ids) >= 10 and np.array_equal(ids, np.sort(est.ids))
    assert np.allclose(xy, est.landmarks[np.argsort(est.ids)], rtol=0, atol=1e-9)
    assert np.allclose(coop.pose_cov(0), est.pose_cov, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="no true map"):
        coop.set_true_landmarks(fleet.landmarks.ids, fleet.landmarks.xy)


@pytest.mark.parametrize("seed", [0, 1])
def test_coop_slam_shares_the_map(seed: int) -> None:
    """Three robots on their own tours: the joint SLAM (one shared map, with or without the robot sightings)
    localizes every robot better than a SLAM of its own (a one-robot CoopSlam: ekf_slam, as tested above; measured
    on these seeds 0.13-0.26 m against 0.30-1.73 m, benchmarks/fleet_coop_sim.py --slam)."""
    cfg = SimConfig(seed=seed, noise=NOISE_PROFILES["high"])
    fleet = Fleet(cfg, 3)
    tours = robot_tours(fleet, TourConfig(num_iterations=1500), seed=seed)
    cmds, lm, rb, truth = _record(fleet, lambda t: tour_commands(tours), 1500)
    V, W = noise_covariances(cfg.noise)
    ates = {}
    for name, use in (("sightings", True), ("map", False)):
        f = CoopSlam([s.init_pose for s in fleet.specs], V, W, options=CoopOptions(use_robots=use))
        ates[name] = _ate(run_fleet(f, cmds, lm, rb), truth)
    none = [[np.zeros((0, 3))] for _ in lm]
    ates["alone"] = np.array([_ate(run_fleet(CoopSlam([s.init_pose], V, W), cmds[:, k:k + 1],
                                             [[row[k]] for row in lm], none), truth[:, k:k + 1])[0]
                              for k, s in enumerate(fleet.specs)])
    assert np.all(ates["sightings"] < ates["alone"]) and np.all(ates["map"] < ates["alone"]), ates
    assert np.all(ates["sightings"] < 0.3) and np.all(ates["map"] < 0.3), ates
