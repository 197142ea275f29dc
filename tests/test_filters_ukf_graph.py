"""UKF-SLAM, UKF localization and graph SLAM: exactness on linear/closed-form cases, then against truth."""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest
from filter_sim import Run, hide_ids, run_filter, simulate, simulate_tour

from lmsim_zenoh.core import metrics, motion, sensing
from lmsim_zenoh.core.config import NOISE_PROFILES
from lmsim_zenoh.core.geometry import wrap_angle
from lmsim_zenoh.filters import EkfLoc, EkfSlam
from lmsim_zenoh.filters.ukf_loc import UkfLoc
from lmsim_zenoh.filters.ukf_slam import UkfSlam
from lmsim_zenoh.filters.unscented import marginal_update, sqrt_psd, unscented_transform, weighted_mean

try:  # graph_slam needs gtsam; the UKF tests run without it
    from lmsim_zenoh.filters.graph_slam import GraphSlam
except ImportError:
    GraphSlam = None
needs_gtsam = pytest.mark.skipif(GraphSlam is None, reason="gtsam is not installed")
GRAPH = ("graph_slam",) if GraphSlam is not None else ()

HIGH = NOISE_PROFILES["high"]
SIGMA_SETS = [dict(alpha=1.0, beta=2.0, kappa=0.0), dict(alpha=1e-3, beta=2.0, kappa=0.0),
              dict(alpha=0.5, beta=0.0, kappa=1.0)]


def _random_cov(rng: np.random.Generator, n: int, rank: int | None = None) -> np.ndarray:
    A = rng.normal(size=(n, rank or n))
    return A @ A.T + (1e-3 * np.eye(n) if rank is None else 0.0)


# ---------------------------------------------------------------------- the unscented transform


@pytest.mark.parametrize("sigma", SIGMA_SETS)
@pytest.mark.parametrize("rank", [None, 2])  # full rank (Cholesky) and singular (eigendecomposition)
def test_unscented_transform_is_exact_for_linear_maps(sigma, rank):
    rng = np.random.default_rng(1)
    n, m = 4, 3
    mu, P = rng.normal(size=n), _random_cov(rng, n, rank)
    A, b = rng.normal(size=(m, n)), rng.normal(size=m)
    t = unscented_transform(lambda X: X @ A.T + b, mu, P, **sigma)
    np.testing.assert_allclose(t.mean, A @ mu + b, atol=1e-9)
    np.testing.assert_allclose(t.cov, A @ P @ A.T, atol=1e-8)
    np.testing.assert_allclose(t.cross, P @ A.T, atol=1e-8)
    np.testing.assert_allclose(P @ t.gain, P @ A.T, atol=1e-8)  # the regression reproduces the cross-covariance


def test_sqrt_psd_pseudo_inverse_factor():
    rng = np.random.default_rng(2)
    for P in (_random_cov(rng, 5), _random_cov(rng, 5, 3), np.zeros((3, 3))):
        L, R = sqrt_psd(P)
        np.testing.assert_allclose(L @ L.T, P, atol=1e-10)
        np.testing.assert_allclose(R, np.linalg.pinv(P) @ L, atol=1e-8)


@pytest.mark.parametrize("iterations", [1, 3])
@pytest.mark.parametrize("sigma", SIGMA_SETS)
def test_marginal_update_equals_kalman_on_a_linear_measurement(sigma, iterations):
    """z = H_a x[a] + w with a subset a of the state: the marginal UKF update is the Kalman update."""
    rng = np.random.default_rng(3)
    N, a = 9, np.array([0, 1, 2, 5, 6])
    x, P = rng.normal(size=N), _random_cov(rng, N)
    Ha = rng.normal(size=(4, a.size))
    H = np.zeros((4, N))
    H[:, a] = Ha
    R = _random_cov(rng, 4)
    z = rng.normal(size=4)
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    x_kf, P_kf = x + K @ (z - H @ x), P - K @ S @ K.T
    xu, Pu = x.copy(), P.copy()
    nu, Su = marginal_update(xu, Pu, a, lambda X: X @ Ha.T, z, R, **sigma, iterations=iterations)
    np.testing.assert_allclose(Su, S, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(xu, x_kf, atol=1e-8)
    np.testing.assert_allclose(Pu, P_kf, atol=1e-8)


def test_iterated_update_converges_to_the_posterior_linearisation():
    """z = x + x^2/2 (root 1 for z = 1.5) from N(0, 1): one pass is the UKF on the wide prior; the iterations
    relinearise on the tightening posterior and converge to the root, with variance R / h'(1)^2."""
    h = lambda X: X + 0.5 * X**2  # noqa: E731
    z, R = np.array([1.5]), np.array([[1e-6]])
    out = {}
    for it in (1, 8):
        x, P = np.zeros(1), np.eye(1)
        marginal_update(x, P, np.arange(1), h, z, R, iterations=it)
        out[it] = (float(x[0]), float(P[0, 0]))
    assert abs(out[1][0] - 1.0) > 0.2
    assert abs(out[8][0] - 1.0) < 1e-5
    assert out[8][1] == pytest.approx(R[0, 0] / 4.0, rel=1e-3)


def test_circular_mean_across_the_branch_cut():
    Y = np.array([[np.pi - 0.01], [-np.pi + 0.03], [np.pi - 0.05]])
    m = weighted_mean(Y, np.array([0.5, 0.25, 0.25]), angles=(0,))
    assert abs(float(wrap_angle(m[0] - (np.pi - 0.01)))) < 1e-4  # a linear mean would give about 1.6
    t = unscented_transform(lambda X: X, np.array([np.pi - 1e-3]), np.array([[1e-4]]), angles_out=(0,))
    assert abs(float(wrap_angle(t.mean[0] - (np.pi - 1e-3)))) < 1e-9
    np.testing.assert_allclose(t.cov, [[1e-4]], rtol=1e-6)


# ---------------------------------------------------------------------- UKFs against the EKFs, tiny noise


def _tiny(scale: float = 1e-6):
    V = np.diag([0.01, 0.001]) ** 2 * scale
    W = np.diag([0.01, 0.01]) ** 2 * scale
    return V, W


def test_ukf_loc_with_tiny_noise_equals_ekf_loc_on_one_step():
    V, W = _tiny()
    P0 = np.diag([1e-8, 2e-8, 1e-9])
    pose = np.array([0.3, -0.2, 3.1])  # heading near pi: the wrap is exercised
    xy = np.array([[1.5, 0.4], [-1.0, 0.3], [0.0, 2.0]])
    ids = np.array([0, 1, 2])
    e, u = EkfLoc(pose, V, W, P0=P0), UkfLoc(pose, V, W, P0=P0)
    for f in (e, u):
        f.set_true_landmarks(ids, xy)
        f.predict(0.1, 0.05)
    pred = motion.move(pose, 0.1, 0.05)
    r, b = sensing.range_bearing(pred + np.array([1e-5, -1e-5, 2e-6]), xy)
    for f in (e, u):
        f.update(ids, r, b)
    ee, eu = e.estimate(), u.estimate()
    np.testing.assert_allclose(eu.pose, ee.pose, atol=1e-9)
    np.testing.assert_allclose(eu.pose_cov, ee.pose_cov, rtol=1e-4, atol=1e-16)


@pytest.mark.parametrize("observability", ["standard", "constrained"])
def test_ukf_slam_with_tiny_noise_equals_ekf_slam(observability):
    """The plain filters on the run; the constrained ones on its one reading per step: ukf_slam projects a
    step's readings jointly onto the nullspace and ekf_slam each reading's Jacobian block on its own, which
    agree for one reading (to 1e-10 here) and differ by up to 7e-4 m in the landmarks with several."""
    run = simulate(seed=4, steps=60)
    V, W = _tiny()
    # the tiny noise is not the simulation's: every innovation would fail the outlier gate, so it is off
    e = EkfSlam(run.poses[0], V, W, outlier_gate=math.inf, observability=observability)
    u = UkfSlam(run.poses[0], V, W, observability=observability, outlier_gate=math.inf)
    for k, (cmd, m) in enumerate(zip(run.cmds, run.meas, strict=True)):
        if observability == "constrained":  # one reading, a different one each step
            m = tuple(a[k % max(1, a.size) :][:1] for a in m)
        for f in (e, u):
            f.predict(*cmd)
            f.update(*m)
    ee, eu = e.estimate(), u.estimate()
    assert list(eu.ids) == list(ee.ids) and len(ee.ids) >= 3
    np.testing.assert_allclose(eu.pose, ee.pose, atol=1e-6)
    np.testing.assert_allclose(eu.landmarks, ee.landmarks, atol=1e-6)
    np.testing.assert_allclose(u.cov, e.cov, rtol=1e-3, atol=1e-3 * np.abs(e.cov).max())


def _unobservable(pose: np.ndarray, lms: np.ndarray) -> np.ndarray:
    """The global translation and rotation of (pose, landmarks) as columns (3 + 2n) x 3."""
    rows = [[1, 0, -pose[1]], [0, 1, pose[0]], [0, 0, 1]]
    for lx, ly in lms:
        rows += [[1, 0, -ly], [0, 1, lx]]
    return np.array(rows, dtype=float)


@pytest.mark.parametrize("observability", ["constrained", "standard"])
def test_ukf_slam_constrained_update_gains_no_information_on_the_global_rotation(observability):
    """N^T P^-1 N (the information along the global translation and rotation) is unchanged by a constrained
    update (A* N = 0, N from the step's prior pose and the landmarks' first estimates); the plain UKF gains some."""
    V, W = np.diag([0.03, 0.005]) ** 2, np.diag([0.1, 0.05]) ** 2
    f = UkfSlam([0.0, 0.0, 0.3], V, W, P0=np.diag([0.05, 0.05, 0.02]) ** 2, observability=observability)
    ids = np.array([0, 1])
    xy = np.array([[2.0, 1.5], [1.0, -1.2]])
    f.predict(0.1, 0.02)
    r, b = sensing.range_bearing(f.mean[:3], xy)
    f.update(ids, r, b)  # inserts both landmarks: their first estimates
    first = f.mean[3:].reshape(-1, 2).copy()
    change = []
    for _ in range(5):
        f.predict(0.1, 0.02)
        prior, P = f.mean[:3].copy(), f.cov.copy()
        r, b = sensing.range_bearing(prior + [0.1, -0.1, 0.05], xy)  # readings that move the landmarks
        f.update(ids, r, b)
        N = _unobservable(prior, first)
        before = N.T @ np.linalg.solve(P, N)
        change.append(np.abs(N.T @ np.linalg.solve(f.cov, N) - before).max() / np.abs(before).max())
    if observability == "constrained":
        assert max(change) < 1e-12, change
    else:
        assert max(change) > 1e-4, change  # linearised at moved estimates: spurious information


def test_ukf_slam_stop_skips_prediction_and_known_needs_ids():
    f = UkfSlam([1.0, 2.0, 0.5], *_tiny())
    f.predict(0.0, 0.0)
    np.testing.assert_array_equal(f.estimate().pose, [1.0, 2.0, 0.5])
    assert not f.estimate().pose_cov.any()
    with pytest.raises(ValueError, match="nearest"):
        f.update(np.array([-1]), np.array([1.0]), np.array([0.0]))


# ---------------------------------------------------------------------- graph SLAM: closed form


@needs_gtsam
def test_graph_two_poses_one_landmark_equals_the_closed_form():
    """Noise-free readings: the MAP is the truth; the marginals are the inverse of the information matrix."""
    V = np.diag([0.02, 0.004]) ** 2
    W = np.diag([0.05, 0.03]) ** 2
    x0, u, lm = np.array([0.5, -0.3, 0.4]), (0.1, 0.05), np.array([1.6, 1.2])
    x1 = motion.move(x0, *u)
    z0, z1 = sensing.observation_jacobians(x0, lm)[0], sensing.observation_jacobians(x1, lm)[0]
    floor, ps = 1e-4, 1e-6
    g = GraphSlam(x0, V, W, prior_sigmas=(ps, ps, ps), odom_floor=floor, marginals_every=1)
    g.update(np.array([7]), z0[:1], z0[1:])
    g.predict(*u)
    g.update(np.array([7]), z1[:1], z1[1:])
    est = g.estimate()
    np.testing.assert_allclose(est.pose, x1, atol=1e-9)
    np.testing.assert_allclose(est.landmarks, [lm], atol=1e-9)
    assert list(est.ids) == [7] and est.id_source == "truth"
    # Information matrix over (x0, x1, l) in world-frame perturbations.
    F, G = motion.jacobians(x0, u[0])
    Q = G @ V @ G.T + floor**2 * np.eye(3)
    J_odo = np.hstack([-F, np.eye(3), np.zeros((3, 2))])
    Lam = np.zeros((8, 8))
    Lam[:3, :3] = np.eye(3) / ps**2
    Lam += J_odo.T @ np.linalg.solve(Q, J_odo)
    for i, x in ((0, x0), (1, x1)):
        _, Hx, Hl = sensing.observation_jacobians(x, lm)
        J = np.zeros((2, 8))
        J[:, 3 * i : 3 * i + 3] = Hx
        J[:, 6:] = Hl
        Lam += J.T @ np.linalg.solve(W, J)
    C = np.linalg.inv(Lam)
    np.testing.assert_allclose(est.pose_cov, C[3:6, 3:6], rtol=1e-6, atol=1e-14)
    np.testing.assert_allclose(est.landmark_cov[0], C[6:, 6:], rtol=1e-6, atol=1e-14)
    np.testing.assert_allclose(g.smoothed_trajectory(), [x0, x1], atol=1e-9)


@needs_gtsam
def test_graph_stop_factorizations_and_propagated_pose_covariance():
    run = simulate(seed=1, steps=150, noise=HIGH)
    cmds = run.cmds.copy()
    cmds[40:45] = 0.0  # stops: the simulator adds no noise, the graph adds no pose
    meas = list(run.meas)
    outs = {}
    for opts in (dict(factorization="cholesky"), dict(factorization="qr"),
                 dict(pose_marginal="propagate", marginals_every=7)):
        g = GraphSlam(run.poses[0], run.V, run.W, **opts)
        for c, m in zip(cmds, meas, strict=True):
            g.predict(*c)
            g.update(*m)
            P = g.estimate().pose_cov
            assert np.linalg.eigvalsh(P).min() > 0
        outs[opts.get("factorization", "propagate")] = g
    assert outs["qr"]._k == outs["cholesky"]._k == 150 - 5
    sm = outs["qr"].smoothed_trajectory()
    assert sm.shape == (150, 3)
    np.testing.assert_array_equal(sm[40:45], np.repeat(sm[39:40], 5, axis=0))
    # the two factorizations' Levenberg-Marquardt runs stop at their own iterate (within its 1e-9 relative
    # error tolerance, through the robust kernel's reweighting): a few microradians apart
    np.testing.assert_allclose(sm, outs["cholesky"].smoothed_trajectory(), atol=1e-5)
    np.testing.assert_allclose(outs["qr"].estimate().pose, outs["cholesky"].estimate().pose, atol=1e-6)
    with pytest.raises(ValueError, match="ids"):
        outs["qr"].update(np.array([-1]), np.array([1.0]), np.array([0.0]))


@needs_gtsam
def test_graph_falls_back_to_qr_when_cholesky_fails():
    run = simulate(seed=2, steps=120, noise=HIGH)

    class Indeterminant:
        def update(self, *args):
            raise RuntimeError("Indeterminant linear system detected")

    auto, qr = GraphSlam(run.poses[0], run.V, run.W), GraphSlam(run.poses[0], run.V, run.W, factorization="qr")
    for k, (c, m) in enumerate(zip(run.cmds, run.meas, strict=True)):
        if k == 60:
            auto.isam = Indeterminant()  # the next update fails as Cholesky would on an indeterminant system
        for g in (auto, qr):
            g.predict(*c)
            g.update(*m)
    assert auto._qr and auto.isam.params().getFactorization() == qr.isam.params().getFactorization()
    np.testing.assert_allclose(auto.estimate().pose, qr.estimate().pose, atol=1e-2)  # other relinearisations
    np.testing.assert_allclose(auto.smoothed_trajectory(), qr.smoothed_trajectory(), atol=1e-4)  # LM tolerance
    with pytest.raises(RuntimeError):
        strict = GraphSlam(run.poses[0], run.V, run.W, factorization="cholesky")
        strict.isam = Indeterminant()
        strict.update(np.array([0]), np.array([1.0]), np.array([0.0]))


# ---------------------------------------------------------------------- options


# ---------------------------------------------------------------------- against truth


@cache
def _run(seed: int, noise: str) -> Run:
    if noise == "low":
        return simulate(seed=seed, steps=1000)  # dense 20-landmark world, closed-loop visits
    return simulate_tour(seed=seed, steps=1000, noise="high")  # the demo's world and tour


@cache
def _result(seed: int, noise: str, kind: str, hidden: bool = False, **opts):
    run = _run(seed, noise)
    cls = {"ekf_slam": EkfSlam, "ukf_slam": UkfSlam, "ekf_loc": EkfLoc, "ukf_loc": UkfLoc, "graph_slam": GraphSlam}
    f = cls[kind](run.poses[0], run.V, run.W, **opts)
    res = run_filter(f, run, hide_ids(run, seed) if hidden else None)
    sm = None
    if kind == "graph_slam":
        sm = float(np.sqrt(np.mean(metrics.pose_errors(run.poses[1:], f.smoothed_trajectory())[0] ** 2)))
    return res, sm


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_low_noise_against_truth(seed):
    run = _run(seed, "low")
    for kind in ("ukf_slam", *GRAPH):
        res, _ = _result(seed, "low", kind)
        assert res.ate < 0.05, kind
        assert res.pos_err.max() < 0.1, kind
        assert set(res.final.ids.tolist()) == run.seen_ids(), kind
        assert np.hypot(*(res.final.landmarks - run.world.xy[res.final.ids]).T).max() < 0.15, kind
        assert res.final.landmark_cov.shape == (len(res.final.ids), 2, 2)
    if GRAPH:
        _, smoothed = _result(seed, "low", "graph_slam")
        assert smoothed < 1.05 * _result(seed, "low", "graph_slam")[0].ate  # the gauge error is shared
    loc, _ = _result(seed, "low", "ukf_loc")
    assert np.median(loc.pos_err) < 0.015
    hid, _ = _result(seed, "low", "ukf_loc", True)
    assert hid.ate < 1.2 * loc.ate + 1e-3


def test_ukf_slam_estimate_format_equals_ekf_slam():
    run = _run(0, "low")
    for hidden, opts in ((False, {}), (True, {"association": "nearest"})):
        e = run_filter(EkfSlam(run.poses[0], run.V, run.W, **opts), run, hide_ids(run) if hidden else None).final
        u = _result(0, "low", "ukf_slam", hidden, **opts)[0].final
        assert u.id_source == e.id_source == ("filter" if hidden else "truth")
        assert list(u.ids) == list(e.ids)
        for a, b in ((u.pose, e.pose), (u.pose_cov, e.pose_cov), (u.landmarks, e.landmarks),
                     (u.landmark_cov, e.landmark_cov)):
            assert a.shape == b.shape and a.dtype == b.dtype


def test_ukf_slam_nearest_association_matches_known_ids():
    for s in (0, 1, 2):
        run = _run(s, "low")
        known = _result(s, "low", "ukf_slam")[0]
        nn = _result(s, "low", "ukf_slam", True, association="nearest")[0]
        assert nn.ate <= 1.1 * known.ate + 1e-3
        assert list(nn.final.ids) == list(range(len(nn.final.ids)))
        assert len(nn.final.ids) == len(run.seen_ids())


SEEDS_HIGH = (0, 1, 2, 3, 4)


def _med(kind: str, what: str = "ate", noise: str = "high", seeds=SEEDS_HIGH) -> float:
    vals = []
    for s in seeds:
        res, sm = _result(s, noise, kind)
        vals.append({"ate": res.ate, "nees": float(np.nanmean(res.nees)), "smoothed": sm}[what])
    return float(np.median(vals))


def test_high_noise_accuracy_against_ekf():
    ekf = _med("ekf_slam")
    assert _med("ukf_slam") <= 1.1 * ekf
    if GRAPH:
        assert _med("graph_slam") <= 1.1 * ekf
        assert _med("graph_slam", "smoothed") <= 0.85 * ekf
    assert _med("ukf_loc") <= 1.05 * _med("ekf_loc")
    assert _med("ukf_loc") < 0.5 * _med("ukf_slam")  # the true map helps


@pytest.mark.parametrize("noise", ["low", "high"])
def test_nees_consistency_over_seeds(noise):
    seeds = (0, 1, 2) if noise == "low" else SEEDS_HIGH
    for kind in ("ukf_slam", "ukf_loc", *GRAPH):
        per_seed = [float(np.nanmean(_result(s, noise, kind)[0].nees)) for s in seeds]
        assert 1.0 <= float(np.median(per_seed)) <= 4.5, (kind, per_seed)
        if kind != "ukf_slam":
            assert max(per_seed) < 10.0, (kind, per_seed)
    ekf = [float(np.nanmean(_result(s, noise, "ekf_slam")[0].nees)) for s in seeds]
    ukf = [float(np.nanmean(_result(s, noise, "ukf_slam")[0].nees)) for s in seeds]
    assert np.median(ukf) <= 1.1 * np.median(ekf) and max(ukf) <= 1.1 * max(ekf), (ukf, ekf)
