"""Filters against truth on seeded low-noise runs of the tiny pure simulation (tests/filter_sim.py)."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from filter_sim import Run, hide_ids, run_filter, simulate

from lmsim_zenoh.core.world import LandmarkMap, random_map
from lmsim_zenoh.filters import EkfMap, make_filter

SEEDS = (0, 1, 2, 3, 4)


@cache
def _run(seed: int) -> Run:
    return simulate(seed=seed, steps=1000)


@cache
def _result(seed: int, kind: str, hidden: bool = False, **opts):
    run = _run(seed)
    f = make_filter(kind, run.poses[0], run.V, run.W, **opts)
    return run_filter(f, run, hide_ids(run, seed) if hidden else None)


def _matched(run: Run, est, tol: float) -> np.ndarray:
    """For each filter landmark, the true landmark within tol (-1 if none)."""
    d = np.hypot(*(est.landmarks[:, None, :] - run.world.xy[None]).transpose(2, 0, 1))
    j = d.argmin(axis=1)
    return np.where(d[np.arange(len(j)), j] <= tol, run.world.ids[j], -1)


@pytest.mark.parametrize("seed", SEEDS[:3])
def test_ekf_slam_known_ids_accurate_and_consistent(seed):
    res = _result(seed, "ekf_slam")
    assert res.ate < 0.05
    assert res.pos_err.max() < 0.1
    assert 0.5 < np.nanmean(res.nees) < 6.0
    run = _run(seed)
    assert set(res.final.ids.tolist()) == run.seen_ids()
    err = np.hypot(*(res.final.landmarks - run.world.xy[res.final.ids]).T)
    assert err.max() < 0.15


def test_naive_is_the_baseline():
    for seed in SEEDS[:3]:
        naive, slam = _result(seed, "naive"), _result(seed, "ekf_slam")
        assert naive.ate > 3 * slam.ate
        assert len(naive.final.ids) == 0
    nees = np.mean([np.nanmean(_result(s, "naive").nees) for s in SEEDS])
    assert 0.5 < nees < 6.0


def test_ekf_loc_on_true_map():
    for seed in SEEDS[:3]:
        res = _result(seed, "ekf_loc")
        assert np.median(res.pos_err) < 0.015
        assert 0.5 < np.nanmean(res.nees) < 6.0
        hid = _result(seed, "ekf_loc", hidden=True)  # nearest gated true landmark
        assert hid.ate < 1.2 * res.ate + 1e-3


def test_ekf_loc_waits_for_the_map():
    run = _run(0)
    f = make_filter("ekf_loc", run.poses[0], run.V, run.W)
    g = make_filter("naive", run.poses[0], run.V, run.W)
    for cmd, m in zip(run.cmds[:20], run.meas[:20], strict=True):
        for h in (f, g):
            h.predict(*cmd)
            h.update(*m)
    np.testing.assert_allclose(f.estimate().pose, g.estimate().pose)


def test_ekf_map_on_true_pose():
    for seed in SEEDS[:3]:
        run = _run(seed)
        e = _result(seed, "ekf_map").final
        assert set(e.ids.tolist()) == run.seen_ids()
        assert np.hypot(*(e.landmarks - run.world.xy[e.ids]).T).max() <= 0.03
        np.testing.assert_allclose(e.pose, run.poses[-1])
        assert not e.pose_cov.any()
        h = _result(seed, "ekf_map", hidden=True).final
        assert len(h.ids) == len(run.seen_ids())
        assert len(set(_matched(run, h, 0.03).tolist()) - {-1}) == len(h.ids)


def test_ekf_map_block_update_is_exact():
    f = EkfMap([0, 0, 0], np.eye(2), np.diag([1e-4, 1e-4]))
    f.set_true_pose(np.array([0.0, 0.0, 0.0]))
    f.update(np.array([3]), np.array([2.0]), np.array([0.0]))
    np.testing.assert_allclose(f.estimate().landmark_cov[0], np.diag([1e-4, 4e-4]), atol=1e-15)
    f.update(np.array([3]), np.array([2.0]), np.array([0.0]))  # same reading, same pose: covariance halves
    np.testing.assert_allclose(f.estimate().landmark_cov[0], np.diag([0.5e-4, 2e-4]), atol=1e-12)


@pytest.mark.parametrize("confirm,tol", [(1, 0.10), (3, 0.10)])
def test_nearest_association_matches_known_ids(confirm, tol):
    known = np.mean([_result(s, "ekf_slam").ate for s in SEEDS])
    nn = np.mean([_result(s, "ekf_slam", True, association="nearest", confirm=confirm).ate for s in SEEDS])
    assert nn <= (1 + tol) * known
    for s in SEEDS:
        run, e = _run(s), _result(s, "ekf_slam", True, association="nearest", confirm=confirm).final
        assert list(e.ids) == list(range(len(e.ids)))  # the filter's own ids
        assert len(e.ids) == len(run.seen_ids())  # no phantoms, no merges
        assert len(set(_matched(run, e, 0.15).tolist()) - {-1}) == len(e.ids)  # one per true landmark


def test_nearest_keeps_close_landmarks_apart():
    rng = np.random.default_rng(11)
    base = random_map(rng, 14, 5.0, 1.2)
    pair = np.array([[2.0, 1.0], [2.5, 1.0], [-1.0, -2.0], [-1.0, -1.5]])  # two pairs 0.5 m apart
    far = np.hypot(*(base.xy[:, None] - pair[None]).transpose(2, 0, 1)).min(axis=1) > 1.0
    xy = np.vstack([base.xy[far], pair])
    world = LandmarkMap(np.arange(len(xy)), xy)
    run = simulate(seed=11, steps=1000, world=world)
    f = make_filter("ekf_slam", run.poses[0], run.V, run.W, association="nearest")
    res = run_filter(f, run, hide_ids(run))
    seen = run.seen_ids()
    assert {len(xy) - 4, len(xy) - 3, len(xy) - 2, len(xy) - 1} <= seen
    assert len(res.final.ids) == len(seen)
    m = _matched(run, res.final, 0.15)
    assert set(m.tolist()) == seen  # every true landmark, the close pairs included, is its own landmark
    assert res.ate < 0.05


def test_outlier_seen_once_is_not_a_landmark():
    run = _run(2)
    meas = [tuple(map(np.copy, m)) for m in hide_ids(run, 2)]
    k = 300
    ids, r, b = meas[k]
    meas[k] = (np.append(ids, -1), np.append(r, 1.7), np.append(b, 0.25))  # a detection of nothing
    pose = run.poses[k + 1]
    ghost = pose[:2] + 1.7 * np.array([np.cos(pose[2] + 0.25), np.sin(pose[2] + 0.25)])
    assert np.hypot(*(run.world.xy - ghost).T).min() > 0.5
    for confirm, phantom in ((3, False), (1, True)):
        f = make_filter("ekf_slam", run.poses[0], run.V, run.W, association="nearest", confirm=confirm)
        e = run_filter(f, run, meas).final
        near_ghost = np.hypot(*(e.landmarks - ghost).T).min() < 0.2
        assert near_ghost == phantom
        assert len(e.ids) == len(run.seen_ids()) + phantom
