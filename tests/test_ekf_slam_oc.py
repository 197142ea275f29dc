"""The observability-constrained EKF-SLAM (EkfSlam observability="constrained", the default): its Jacobians keep
the global translation and rotation unobservable, it stays consistent where the plain EKF is overconfident, and on
the robots of MRCLAM Dataset 6 where the plain one diverged it holds (skipped without the dataset)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import DATASET6
from filter_sim import simulate_tour

from lmsim_zenoh.core import metrics
from lmsim_zenoh.filters import EkfSlam, noise_covariances
from lmsim_zenoh.filters.ekf_slam import _constrain


def _nullspace(p: np.ndarray, l: np.ndarray) -> np.ndarray:  # noqa: E741
    """N over (pose, landmark): the global translation (two columns) and rotation about the origin."""
    return np.array([[1, 0, -p[1]], [0, 1, p[0]], [0, 0, 1], [1, 0, -l[1]], [0, 1, l[0]]], dtype=float)


def _jacobian(p: np.ndarray, l: np.ndarray) -> np.ndarray:  # noqa: E741
    dx, dy = l - p[:2]
    q = dx * dx + dy * dy
    r = math.sqrt(q)
    return np.array([[-dx / r, -dy / r, 0, dx / r, dy / r], [dy / q, -dx / q, -1, -dy / q, dx / q]])


def test_constrained_jacobians_annihilate_the_nullspace_of_the_first_estimates():
    rng = np.random.default_rng(7)
    prior = np.array([0.4, -0.3, 0.2])
    first = rng.uniform(-4, 4, (3, 2))
    now = first + rng.normal(0, 0.3, (3, 2))  # the landmarks' current estimates moved since their insertion
    pose = prior + [0.05, -0.04, 0.03]
    Hs = np.zeros((6, 9))
    for i in range(3):
        h = _jacobian(pose, now[i])
        Hs[2 * i : 2 * i + 2, :3], Hs[2 * i : 2 * i + 2, 3 + 2 * i : 5 + 2 * i] = h[:, :3], h[:, 3:]
    before = Hs.copy()
    _constrain(Hs, prior.tolist(), first)
    for i in range(3):
        cols = [0, 1, 2, 3 + 2 * i, 4 + 2 * i]
        h = Hs[2 * i : 2 * i + 2][:, cols]
        assert np.abs(h @ _nullspace(prior, first[i])).max() < 1e-12
        assert np.abs(before[2 * i : 2 * i + 2][:, cols] @ _nullspace(prior, first[i])).max() > 1e-3  # it moved
        other = [c for c in range(9) if c not in cols]
        assert not Hs[2 * i : 2 * i + 2][:, other].any()  # a reading's row stays on its pose and landmark
    # at the linearisation point itself, the plain Jacobian already is unobservable along N: unchanged
    H0 = np.zeros((2, 5))
    H0[:] = _jacobian(prior, first[0])
    H1 = H0.copy()
    _constrain(H1, prior.tolist(), first[:1])
    np.testing.assert_allclose(H1, H0, atol=1e-14)


def test_constrained_prediction_keeps_the_rotation_unobservable():
    """Between two steps the constrained filter's pose Jacobian maps N_k (the prior pose of step k) onto N_k+1."""
    f = EkfSlam([0.0, 0.0, 0.3], np.diag([1e-4, 1e-4]), np.diag([1e-2, 1e-4]), P0=np.diag([1e-2, 1e-2, 1e-3]))
    f.update(np.array([1]), np.array([2.0]), np.array([0.1]))
    f.predict(0.1, 0.02)
    p_k = np.array(f._prior)
    f.update(np.array([1]), np.array([1.95]), np.array([0.1]))  # moves the pose: the posterior is not the prior
    assert np.abs(f.mean[:3] - p_k).max() > 1e-4
    P_before = f.cov.copy()
    f.predict(0.1, 0.02)
    p_k1 = np.array(f._prior)
    phi = np.array([[1, 0, -(p_k1[1] - p_k[1])], [0, 1, p_k1[0] - p_k[0]], [0, 0, 1]])
    np.testing.assert_allclose(phi @ _nullspace(p_k, p_k[:2])[:3], _nullspace(p_k1, p_k1[:2])[:3], atol=1e-15)
    # the landmark's cross-covariance went through Phi, not through F at the posterior heading
    np.testing.assert_allclose(f.cov[:3, 3:], phi @ P_before[:3, 3:], atol=1e-15)


def _mean_nees(seed: int, observability: str) -> tuple[float, float]:
    run = simulate_tour(seed=seed, steps=1000, noise="high")
    f = EkfSlam(run.poses[0], run.V, run.W, observability=observability)
    poses, covs = np.empty((len(run.cmds), 3)), np.empty((len(run.cmds), 3, 3))
    for k, (cmd, (ids, r, b)) in enumerate(zip(run.cmds, run.meas, strict=True)):
        f.predict(float(cmd[0]), float(cmd[1]))
        f.update(ids, r, b)
        e = f.estimate()
        poses[k], covs[k] = e.pose, e.pose_cov
    pos, _ = metrics.pose_errors(run.poses[1:], poses)
    return float(np.nanmean(metrics.nees(run.poses[1:], poses, covs))), float(np.sqrt(np.mean(pos**2)))


def test_constrained_is_consistent_where_the_plain_ekf_is_not():
    """Seed 4 of the demo's tour on the high noise profile: the plain EKF's mean NEES is 15.7 (3 is consistent),
    the constrained one's 3.2, and its ATE is lower too (1.02 m against 1.69 m)."""
    plain, oc = _mean_nees(4, "standard"), _mean_nees(4, "constrained")
    assert plain[0] > 10 and oc[0] < 6, (plain, oc)
    assert oc[1] < plain[1], (plain, oc)


@pytest.mark.skipif(not DATASET6.is_dir(), reason=f"MRCLAM Dataset 6 not present at {DATASET6}")
@pytest.mark.parametrize("robot", [4, 5])
def test_dataset6_robots_the_plain_ekf_lost(robot):
    """Robots 4 and 5, the whole logs, calibrated noise: the plain EKF-SLAM drifted to 0.78 / 0.72 m with median
    NEES 18 / 20; the constrained one holds (measured 0.500 / 0.409 m, median NEES 7.4 / 4.2)."""
    from lmsim_zenoh.core.calibration import calibrate
    from lmsim_zenoh.core.mrclam import load_mrclam

    run = load_mrclam(DATASET6, robot)
    V, W = noise_covariances(calibrate(run).profile())
    f = EkfSlam(run.init_pose, V, W)
    poses, covs = np.zeros((run.steps, 3)), np.zeros((run.steps, 3, 3))
    move = run.cmd * run.dt
    for k in range(run.steps):
        f.predict(float(move[k, 0]), float(move[k, 1]))
        z = run.sightings[k].reshape(-1, 3)
        f.update(z[:, 0].astype(np.int64), z[:, 1], z[:, 2])
        e = f.estimate()
        poses[k], covs[k] = e.pose, e.pose_cov
    pos, _ = metrics.pose_errors(run.truth, poses)
    ate = float(np.sqrt(np.mean(pos**2)))
    nees = float(np.nanmedian(metrics.nees(run.truth, poses, covs)))
    assert ate < 0.6 and 1.0 < nees < 8.0, (ate, nees)


def test_phi_covariance_is_the_dense_product():
    from lmsim_zenoh.core import motion

    _phi_cov = motion.phi_cov_step

    rng = np.random.default_rng(2)
    A = rng.normal(size=(3, 3))
    P, V = A @ A.T, np.diag([1e-3, 2e-3])
    c, s = math.cos(0.7), math.sin(0.7)
    a, b = 0.03, -0.02
    Phi, G = np.array([[1, 0, a], [0, 1, b], [0, 0, 1.0]]), np.array([[c, 0], [s, 0], [0, 1.0]])
    np.testing.assert_allclose(_phi_cov(P, V, a, b, c, s), Phi @ P @ Phi.T + G @ V @ G.T, rtol=0, atol=1e-15)
    # with F's own off-diagonals it is the plain prediction
    np.testing.assert_allclose(_phi_cov(P, V, -0.1 * s, 0.1 * c, c, s), motion.pose_cov_step(P, V, 0.1, c, s),
                               rtol=0, atol=1e-15)
