"""Motion and sensor models, worlds and the simulator core."""

from __future__ import annotations

import numpy as np
import pytest

from lmsim_zenoh.core.config import load_sim_config
from lmsim_zenoh.core.geometry import wrap, wrap_angle
from lmsim_zenoh.core.motion import Constraints, jacobians, move, pose_cov_step, propagate
from lmsim_zenoh.core.sensing import SensorLimits, range_bearing, range_bearing_many, visible
from lmsim_zenoh.core.simulator import Simulator
from lmsim_zenoh.core.world import demo_map, grid_map, load_csv, random_map


def test_wrap_is_half_open_at_pi():
    assert wrap(np.pi) == pytest.approx(-np.pi)
    assert wrap(-np.pi) == pytest.approx(-np.pi)
    assert wrap(3 * np.pi / 2) == pytest.approx(-np.pi / 2)
    a = wrap_angle(np.linspace(-20, 20, 1001))
    assert np.all(a >= -np.pi) and np.all(a < np.pi)


def test_clip_to_constraints():
    c = Constraints(0.1, 0.0546)
    assert c.clip(0.5, 1.0) == (0.1, 0.0546)
    assert c.clip(-0.2, -1.0) == (0.0, -0.0546)
    assert c.clip(0.05, 0.01) == (0.05, 0.01)


def test_move_translates_along_old_heading_then_turns():
    p = move(np.array([1.0, 2.0, np.pi / 2]), 0.1, 0.05)
    assert p == pytest.approx([1.0, 2.1, np.pi / 2 + 0.05])


def test_move_wraps_heading_across_pi():
    p = move(np.array([0.0, 0.0, np.pi - 0.01]), 0.0, 0.05)
    assert p[2] == pytest.approx(-np.pi + 0.04)
    p = move(np.array([0.0, 0.0, -np.pi + 0.01]), 0.0, -0.05)
    assert p[2] == pytest.approx(np.pi - 0.04)


def test_motion_jacobian_matches_finite_differences():
    pose, fwd = np.array([0.3, -0.2, 0.7]), 0.08
    F, G = jacobians(pose, fwd)
    eps = 1e-7
    for i in range(3):
        d = np.zeros(3)
        d[i] = eps
        assert (move(pose + d, fwd, 0.01) - move(pose, fwd, 0.01)) / eps == pytest.approx(F[:, i], abs=1e-6)
    assert (move(pose, fwd + eps, 0.01) - move(pose, fwd, 0.01)) / eps == pytest.approx(G[:, 0], abs=1e-6)


def test_the_multiplied_out_pose_prediction_is_the_matrix_one():
    """motion.pose_cov_step writes F P F^T + G V G^T out in floats (naive, ekf_loc, EKF-SLAM's predict): it must
    stay the product of :func:`jacobians`, for any symmetric P and any V (correlated command noise too)."""
    rng = np.random.default_rng(11)
    for _ in range(50):
        pose = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi)])
        fwd, ang = rng.uniform(0, 0.1), rng.uniform(-0.05, 0.05)
        A, B = rng.normal(size=(3, 3)), rng.normal(size=(2, 2))
        P, V = A @ A.T, 1e-3 * (B @ B.T)
        F, G = jacobians(pose, fwd)
        want = F @ P @ F.T + G @ V @ G.T
        got = pose_cov_step(P, V, fwd, np.cos(pose[2]), np.sin(pose[2]))
        assert np.allclose(got, 0.5 * (want + want.T), rtol=1e-12, atol=1e-15) and np.array_equal(got, got.T)
        x, Pp = propagate(pose, P, fwd, ang, V)
        assert np.allclose(x, move(pose, fwd, ang), rtol=0, atol=1e-15) and np.array_equal(Pp, got)


def test_fov_edges_are_strict_and_range_inclusive():
    lim = SensorLimits(3.0, -1.0, 1.0)
    r = np.array([1.0, 1.0, 1.0, 3.0, 3.0 + 1e-9])
    b = np.array([1.0, -1.0, 0.999, 0.0, 0.0])
    assert visible(r, b, lim).tolist() == [False, False, True, True, False]


def test_bearing_wraps_behind_the_vehicle():
    # heading ~pi, landmark just across the +-pi seam: bearing is small, not ~2pi
    pose = np.array([0.0, 0.0, np.pi - 0.01])
    r, b = range_bearing(pose, np.array([[-2.0, -0.02]]))
    assert r[0] == pytest.approx(2.0001, abs=1e-3)
    assert abs(b[0]) < 0.05


def test_range_bearing_many_equals_the_one_pose_version_bit_for_bit():
    """The recorder's count of true landmarks seen tests a run's whole path at once (range_bearing_many):
    each element must be what range_bearing gives for that pose, so the count cannot change."""
    rng = np.random.default_rng(7)
    poses = np.column_stack([rng.uniform(-20, 20, (500, 2)), rng.uniform(-np.pi, np.pi, 500)])
    xy = rng.uniform(-20, 20, (37, 2))
    R, B = range_bearing_many(poses, xy)
    assert R.shape == B.shape == (500, 37)
    for k, pose in enumerate(poses):
        r, b = range_bearing(pose, xy)
        assert r.tobytes() == R[k].tobytes() and b.tobytes() == B[k].tobytes()


def test_worlds():
    rng = np.random.default_rng(3)
    m = random_map(rng, 50, 10.0, 0.5)
    assert len(m) == 50 and np.all(np.abs(m.xy) <= 10)
    d = np.linalg.norm(m.xy[:, None] - m.xy[None], axis=2) + np.eye(50) * 99
    assert d.min() >= 0.5
    g = grid_map(10.0, 4.0)
    assert len(g) == 25 and set(np.unique(g.xy)) == {-8.0, -4.0, 0.0, 4.0, 8.0}
    assert len(demo_map()) == 20
    with pytest.raises(ValueError):
        random_map(rng, 1000, 1.0, 1.0, max_tries=10_000)


def test_csv_world(tmp_path):
    f = tmp_path / "lm.csv"
    f.write_text("id,x,y\n3,1.5,2\n# comment\n7,-1,0.25\n")
    m = load_csv(f)
    assert m.ids.tolist() == [3, 7] and m.xy.tolist() == [[1.5, 2.0], [-1.0, 0.25]]
    f.write_text("id,x,y\n1,2,3\n1,4,5\n")
    with pytest.raises(ValueError, match="unique"):
        load_csv(f)


def _run(seed: int, n: int = 300):
    sim = Simulator(load_sim_config(seed=seed))
    out = []
    for k in range(n):
        out.append(sim.step(0.1, 0.03 * np.sin(k / 20)))
    return sim, out


def test_simulator_is_bit_identical_for_a_seed():
    _, a = _run(5)
    _, b = _run(5)
    for x, y in zip(a, b, strict=True):
        assert x.pose.tobytes() == y.pose.tobytes()
        assert x.ranges.tobytes() == y.ranges.tobytes() and x.bearings.tobytes() == y.bearings.tobytes()
        assert x.ids.tolist() == y.ids.tolist()
    _, c = _run(6)
    assert any(x.pose.tobytes() != z.pose.tobytes() for x, z in zip(a, c, strict=True))


def test_simulator_clips_commands_and_noise_statistics():
    cfg = load_sim_config(seed=1)
    sim = Simulator(cfg)
    steps = [sim.step(5.0, -3.0) for _ in range(2000)]
    assert all(s.cmd == (0.1, -0.0546) for s in steps)
    # The true motion differs from the command by N(0, sigma): recover sigma from consecutive poses.
    poses = np.array([np.array(cfg.init_pose)] + [s.pose for s in steps])
    d = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    dth = wrap_angle(np.diff(poses[:, 2]))
    assert np.std(d - 0.1) == pytest.approx(cfg.noise.sigma_fwd, rel=0.1)
    assert np.std(dth + 0.0546) == pytest.approx(cfg.noise.sigma_ang, rel=0.1)


def test_measurements_follow_the_model():
    cfg = load_sim_config(seed=2)
    sim = Simulator(cfg)
    for _ in range(200):
        r = sim.step(0.1, 0.02)
        true_r, true_b = range_bearing(r.pose, sim.landmarks.xy)
        mask = visible(true_r, true_b, cfg.sensor)
        assert r.ids.tolist() == sim.landmarks.ids[mask].tolist()
        assert np.all(np.abs(r.ranges - true_r[mask]) < 6 * cfg.noise.sigma_range)
        assert np.all(np.abs(wrap_angle(r.bearings - true_b[mask])) < 6 * cfg.noise.sigma_bearing)


def test_hidden_ids():
    sim = Simulator(load_sim_config(seed=2, hide_ids=True))
    seen = [sim.step(0.1, 0.02) for _ in range(200)]
    ids = np.concatenate([s.ids for s in seen])
    assert ids.size > 0 and np.all(ids == -1)


def test_a_stop_stands_still_without_noise():
    sim = Simulator(load_sim_config(seed=4))
    sim.step(0.1, 0.02)
    before = sim.pose.copy()
    for _ in range(50):
        r = sim.step(0.0, 0.0)
        assert r.cmd == (0.0, 0.0)
    assert sim.pose.tobytes() == before.tobytes()
    r = sim.step(-1.0, 0.0)  # clips to a stop too
    assert r.cmd == (0.0, 0.0) and sim.pose.tobytes() == before.tobytes()


def test_filters_skip_the_prediction_of_a_stop():
    from lmsim_zenoh.filters import make_filter

    V, W = np.diag([1e-4, 1e-6]), np.diag([1e-4, 1e-4])
    for kind in ("ekf_slam", "naive", "ekf_loc"):
        f = make_filter(kind, np.zeros(3), V, W)
        f.predict(0.1, 0.01)
        e0 = f.estimate()
        f.predict(0.0, 0.0)
        e1 = f.estimate()
        assert e1.pose.tobytes() == e0.pose.tobytes() and e1.pose_cov.tobytes() == e0.pose_cov.tobytes(), kind
