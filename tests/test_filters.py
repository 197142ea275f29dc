"""EKF-SLAM algebra against plain dense formulas, and the filter interface."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filter_sim import run_filter, simulate

from lmsim_zenoh.core.geometry import wrap
from lmsim_zenoh.filters import FILTERS, EkfLoc, EkfMap, EkfSlam, Estimate, Filter, Naive, make_filter
from lmsim_zenoh.wire import protocol

V = np.diag([0.01**2, 0.001**2])
W = np.diag([0.01**2, 0.01**2])


# ----------------------------------------------------------------------------- dense reference

def F_G(x, fwd):
    """Motion Jacobians written out by hand."""
    th = x[2]
    F = np.array([[1, 0, -fwd * np.sin(th)], [0, 1, fwd * np.cos(th)], [0, 0, 1.0]])
    G = np.array([[np.cos(th), 0], [np.sin(th), 0], [0, 1.0]])
    return F, G


def h_H(x, lm):
    """Predicted reading and the dense-row Jacobians (2x3 pose, 2x2 landmark), by hand."""
    dx, dy = lm[0] - x[0], lm[1] - x[1]
    q = dx * dx + dy * dy
    r = np.sqrt(q)
    z = np.array([r, wrap(np.arctan2(dy, dx) - x[2])])
    Hx = np.array([[-dx / r, -dy / r, 0], [dy / q, -dx / q, -1]])
    return z, Hx, np.array([[dx / r, dy / r], [-dy / q, dx / q]])


class DenseSlam:
    """EKF-SLAM with dense (N x N) matrices everywhere: the O(n^3) textbook version."""

    def __init__(self, x0, P0=None):
        self.x = np.array(x0, dtype=float)
        self.P = np.zeros((3, 3)) if P0 is None else np.array(P0, dtype=float)
        self.ids: list[int] = []

    def predict(self, fwd, ang):
        N = self.x.size
        F3, G3 = F_G(self.x, fwd)
        F = np.eye(N)
        F[:3, :3] = F3
        G = np.zeros((N, 2))
        G[:3] = G3
        th = self.x[2]
        self.x[:3] += [fwd * np.cos(th), fwd * np.sin(th), ang]
        self.x[2] = wrap(self.x[2])
        self.P = F @ self.P @ F.T + G @ V @ G.T

    def insert(self, lid, r, b):
        N = self.x.size
        a = self.x[2] + b
        l = self.x[:2] + r * np.array([np.cos(a), np.sin(a)])  # noqa: E741
        Gx = np.array([[1, 0, -r * np.sin(a)], [0, 1, r * np.cos(a)]])
        Gz = np.array([[np.cos(a), -r * np.sin(a)], [np.sin(a), r * np.cos(a)]])
        J = np.zeros((N + 2, N))
        J[:N] = np.eye(N)
        J[N:, :3] = Gx
        Q = np.zeros((N + 2, N + 2))
        Q[N:, N:] = Gz @ W @ Gz.T
        self.P = J @ self.P @ J.T + Q
        self.x = np.concatenate([self.x, l])
        self.ids.append(lid)

    def stacked(self, ids, ranges, bearings):
        N = self.x.size
        m = len(ids)
        H = np.zeros((2 * m, N))
        nu = np.zeros(2 * m)
        for k, (i, r, b) in enumerate(zip(ids, ranges, bearings, strict=True)):
            j = 3 + 2 * self.ids.index(i)
            z, Hx, Hl = h_H(self.x, self.x[j : j + 2])
            H[2 * k : 2 * k + 2, :3] = Hx
            H[2 * k : 2 * k + 2, j : j + 2] = Hl
            nu[2 * k : 2 * k + 2] = r - z[0], wrap(b - z[1])
        return H, nu, np.kron(np.eye(m), W)

    def update(self, ids, ranges, bearings):
        if not len(ids):
            return
        H, nu, Wst = self.stacked(ids, ranges, bearings)
        S = H @ self.P @ H.T + Wst
        K = self.P @ H.T @ np.linalg.inv(S)
        self.x = self.x + K @ nu
        self.x[2] = wrap(self.x[2])
        self.P = self.P - K @ S @ K.T

    def step(self, ids, ranges, bearings):
        """Known landmarks first (one batch), then the new ones, as EkfSlam documents."""
        known = [k for k, i in enumerate(ids) if i in self.ids]
        self.update([ids[k] for k in known], ranges[known], bearings[known])
        for k, i in enumerate(ids):
            if i not in self.ids:
                self.insert(int(i), ranges[k], bearings[k])


# ----------------------------------------------------------------------------- tests

def test_one_predict_one_update_by_hand():
    x0 = np.array([0.1, -0.2, 0.3])
    P0 = np.diag([1e-3, 2e-3, 5e-4])
    f = EkfSlam(x0, V, W, P0=P0, observability="standard")  # the plain EKF, by hand
    # Step 1: a new landmark (id 7) is inserted from r=2, beta=0.4.
    f.update(np.array([7]), np.array([2.0]), np.array([0.4]))
    a = 0.3 + 0.4
    lm = np.array([0.1 + 2 * np.cos(a), -0.2 + 2 * np.sin(a)])
    Gx = np.array([[1, 0, -2 * np.sin(a)], [0, 1, 2 * np.cos(a)]])
    Gz = np.array([[np.cos(a), -2 * np.sin(a)], [np.sin(a), 2 * np.cos(a)]])
    P = np.zeros((5, 5))
    P[:3, :3] = P0
    P[3:, :3] = Gx @ P0
    P[:3, 3:] = (Gx @ P0).T
    P[3:, 3:] = Gx @ P0 @ Gx.T + Gz @ W @ Gz.T
    x = np.concatenate([x0, lm])
    np.testing.assert_allclose(f.mean, x, atol=1e-12)
    np.testing.assert_allclose(f.cov, P, atol=1e-12)
    # Step 2: predict (0.1, 0.05), then observe id 7 at (1.95, 0.38).
    f.predict(0.1, 0.05)
    F = np.eye(5)
    F[:3, :3] = [[1, 0, -0.1 * np.sin(0.3)], [0, 1, 0.1 * np.cos(0.3)], [0, 0, 1]]
    G = np.zeros((5, 2))
    G[:3] = [[np.cos(0.3), 0], [np.sin(0.3), 0], [0, 1]]
    x = x + [0.1 * np.cos(0.3), 0.1 * np.sin(0.3), 0.05, 0, 0]
    P = F @ P @ F.T + G @ V @ G.T
    np.testing.assert_allclose(f.mean, x, atol=1e-12)
    np.testing.assert_allclose(f.cov, P, atol=1e-12)
    f.update(np.array([7]), np.array([1.95]), np.array([0.38]))
    dx, dy = x[3] - x[0], x[4] - x[1]
    q = dx * dx + dy * dy
    H = np.array([[-dx / np.sqrt(q), -dy / np.sqrt(q), 0, dx / np.sqrt(q), dy / np.sqrt(q)],
                  [dy / q, -dx / q, -1, -dy / q, dx / q]])
    nu = np.array([1.95 - np.sqrt(q), wrap(0.38 - (np.arctan2(dy, dx) - x[2]))])
    S = H @ P @ H.T + W
    K = P @ H.T @ np.linalg.inv(S)
    x = x + K @ nu
    P = P - K @ S @ K.T
    np.testing.assert_allclose(f.mean, x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(f.cov, P, rtol=0, atol=1e-9)
    assert list(f.landmark_ids) == [7]


def _correlated_filter(n_lm: int = 5, seed: int = 3) -> EkfSlam:
    """An EkfSlam whose P has real cross-covariances (a few predict/update cycles). Its readings are random,
    not drawn from the model, so the outlier gate is off: these tests check the update's algebra."""
    rng = np.random.default_rng(seed)
    f = EkfSlam([0, 0, 0.2], V * 100, W * 10, P0=np.diag([1e-3, 1e-3, 1e-4]), capacity=2, outlier_gate=math.inf,
                observability="standard")
    ids = np.arange(n_lm)
    f.update(ids, rng.uniform(1, 3, n_lm), rng.uniform(-1, 1, n_lm))
    for _ in range(3):
        f.predict(0.1, 0.03)
        f.update(ids[:3], rng.uniform(1, 3, 3), rng.uniform(-1, 1, 3))
    return f


def test_insertion_cross_covariances():
    f = _correlated_filter()
    N = f.dim
    x, P = f.mean.copy(), f.cov.copy()
    assert np.abs(P[3:, :3]).max() > 1e-6 and np.abs(P[3:5, 5:7]).max() > 1e-7  # correlated already
    r, b = 2.2, -0.3
    f.update(np.array([42]), np.array([r]), np.array([b]))
    a = x[2] + b
    Gx = np.array([[1, 0, -r * np.sin(a)], [0, 1, r * np.cos(a)]])
    Gz = np.array([[np.cos(a), -r * np.sin(a)], [np.sin(a), r * np.cos(a)]])
    Pn = f.cov
    np.testing.assert_allclose(Pn[:N, :N], P, atol=1e-15)
    np.testing.assert_allclose(Pn[N:, :N], Gx @ P[:3, :N], atol=1e-15)  # pose AND landmark cross terms
    np.testing.assert_allclose(Pn[:N, N:], (Gx @ P[:3, :N]).T, atol=1e-15)
    np.testing.assert_allclose(Pn[N:, N:], Gx @ P[:3, :3] @ Gx.T + Gz @ f.W @ Gz.T, atol=1e-15)
    np.testing.assert_allclose(f.mean[N:], x[:2] + r * np.array([np.cos(a), np.sin(a)]), atol=1e-15)


def test_batched_update_equals_dense_and_sequential():
    f = _correlated_filter(n_lm=6)
    x, P, W10 = f.mean.copy(), f.cov.copy(), f.W
    ids = np.array([4, 1, 5, 1])  # several landmarks, one seen twice
    ranges = np.array([2.1, 1.4, 2.8, 1.45])
    bearings = np.array([0.2, -0.5, 0.9, -0.52])
    ref = DenseSlam(x, P)
    ref.ids = list(f.landmark_ids)
    H, nu, _ = ref.stacked(ids, ranges, bearings)
    Wst = np.kron(np.eye(4), W10)
    # Dense batch.
    S = H @ P @ H.T + Wst
    K = P @ H.T @ np.linalg.inv(S)
    xb, Pb = x + K @ nu, P - K @ S @ K.T
    # Sequential (linearised at the prior, so it must equal the batch).
    xs, Ps = x.copy(), P.copy()
    for k in range(4):
        Hk = H[2 * k : 2 * k + 2]
        Sk = Hk @ Ps @ Hk.T + W10
        Kk = Ps @ Hk.T @ np.linalg.inv(Sk)
        xs = xs + Kk @ (nu[2 * k : 2 * k + 2] - Hk @ (xs - x))
        Ps = Ps - Kk @ Sk @ Kk.T
    np.testing.assert_allclose(xs, xb, atol=1e-12)
    np.testing.assert_allclose(Ps, Pb, atol=1e-12)
    f.update(ids, ranges, bearings)
    xb[2] = wrap(xb[2])
    np.testing.assert_allclose(f.mean, xb, rtol=0, atol=1e-10)
    np.testing.assert_allclose(f.cov, Pb, rtol=0, atol=1e-12)


def test_matches_dense_reference_through_capacity_growth():
    """100 steps of a seeded run vs the dense textbook EKF (the plain one); capacity 1 forces regrowth and re-layout."""
    run = simulate(seed=5, steps=100)
    f = EkfSlam(run.poses[0], V, W, capacity=1, observability="standard")
    ref = DenseSlam(run.poses[0])
    for cmd, (ids, r, b) in zip(run.cmds, run.meas, strict=True):
        f.predict(*cmd)
        ref.predict(*cmd)
        f.update(ids, r, b)
        ref.step(ids, r, b)
        assert list(f.landmark_ids) == ref.ids
        np.testing.assert_allclose(f.mean, ref.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(f.cov, ref.P, rtol=0, atol=1e-10)
    assert len(ref.ids) >= 5


def test_covariance_symmetric_pd_over_long_run():
    run = simulate(seed=1, steps=1000)
    f = EkfSlam(run.poses[0], run.V, run.W, symmetrize_every=0)  # no periodic clean-up: worst case
    worst_asym, worst_eig = 0.0, np.inf
    for k, (cmd, (ids, r, b)) in enumerate(zip(run.cmds, run.meas, strict=True)):
        f.predict(*cmd)
        f.update(ids, r, b)
        if k % 50 == 49:
            P = f.cov
            worst_asym = max(worst_asym, np.abs(P - P.T).max() / np.abs(P).max())
            worst_eig = min(worst_eig, np.linalg.eigvalsh(0.5 * (P + P.T)).min())
            e = f.estimate()
            assert np.all(np.linalg.eigvalsh(e.landmark_cov) > 0)
    assert worst_asym < 1e-12
    assert worst_eig > 0


def test_estimate_maps_onto_filter_state():
    run = simulate(seed=0, steps=50)
    f = EkfSlam(run.poses[0], run.V, run.W)
    res = run_filter(f, run)
    e = res.final
    assert isinstance(e, Estimate)
    assert e.pose.shape == (3,) and e.pose_cov.shape == (3, 3)
    n = len(e.ids)
    assert n > 0 and e.ids.dtype == np.int64
    assert e.landmarks.shape == (n, 2) and e.landmark_cov.shape == (n, 2, 2)
    msg = protocol.decode("filter/state/ekf_slam", protocol.encode(e.to_filter_state(50, 2.5, "ekf_slam")))
    np.testing.assert_allclose(msg.landmarks, e.landmarks)
    np.testing.assert_allclose(msg.landmark_cov, e.landmark_cov)
    assert list(msg.ids) == list(e.ids)


def test_registry_and_make_filter():
    assert all(cls.name == kind and issubclass(cls, Filter) for kind, cls in FILTERS.items())
    assert {EkfSlam, Naive, EkfLoc, EkfMap} <= set(FILTERS.values())
    with pytest.raises(TypeError):
        FILTERS["x"] = Naive  # type: ignore[index]
    f = make_filter("ekf_slam", [1, 2, 0.5], V, W, association="nearest", confirm=2)
    assert isinstance(f, EkfSlam) and isinstance(f, Filter) and f.association == "nearest"
    np.testing.assert_allclose(f.estimate().pose, [1, 2, 0.5])
    with pytest.raises(ValueError, match="valid kinds: " + ", ".join(sorted(FILTERS))):
        make_filter("ukf", [0, 0, 0], V, W)
    assert EkfLoc.needs_truth_landmarks and not EkfLoc.needs_truth_pose
    assert EkfMap.needs_truth_pose and not EkfMap.needs_truth_landmarks
    assert not EkfSlam.needs_truth_pose and not Naive.needs_truth_landmarks


def test_known_association_requires_ids():
    f = EkfSlam([0, 0, 0], V, W)
    with pytest.raises(ValueError, match="nearest"):
        f.update(np.array([-1]), np.array([1.0]), np.array([0.0]))


def test_bad_arguments():
    with pytest.raises(ValueError):
        EkfSlam([0, 0], V, W)
    with pytest.raises(ValueError):
        EkfSlam([0, 0, 0], -V, W)
    with pytest.raises(ValueError):
        EkfSlam([0, 0, 0], V, W, association="hungarian")
    with pytest.raises(ValueError):
        EkfSlam([0, 0, 0], V, W).update([1, 2], [1.0], [0.0])


def test_the_batched_observation_jacobians_equal_the_one_landmark_ones_bit_for_bit():
    """EKF-SLAM computes a step's readings at once (sensing.observation_jacobians_many); its estimates
    must stay those of the one-landmark version, to the last bit."""
    from lmsim_zenoh.core import sensing

    rng = np.random.default_rng(7)
    for _ in range(300):
        pose = np.array([*rng.uniform(-50, 50, 2), rng.uniform(-np.pi, np.pi)])
        lms = pose[:2] + rng.uniform(-5, 5, (int(rng.integers(1, 12)), 2)) * 10.0 ** rng.integers(-3, 2)
        z, Hx, Hl = sensing.observation_jacobians_many(pose, lms)
        for k, lm in enumerate(lms):
            z1, Hx1, Hl1 = sensing.observation_jacobians(pose, lm)
            assert np.array_equal(z1, z[k]) and np.array_equal(Hx1, Hx[k]) and np.array_equal(Hl1, Hl[k])
