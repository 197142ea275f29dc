"""UKF-SLAM: joint pose + landmark-map unscented Kalman filter (marginal / augmented formulation).

State ``mean`` = [x, y, theta, l0x, l0y, l1x, l1y, ...] (N = 3 + 2n), ``cov`` = P (N x N),
the same layout and conventions as :class:`~lmsim_zenoh.filters.ekf_slam.EkfSlam`.

Model (see :mod:`lmsim_zenoh.core.motion` and :mod:`lmsim_zenoh.core.sensing`):

    predict   x' = move(x, u + v),  v ~ N(0, V)        sigma points over (pose, v): 5-D, 11 points
              A = P_{x'x} P_xx^+ (the statistical linearisation),  Q = P_x'x' - A P_xx A^T (noise + residual)
              standard:     P_xx = A P_xx A^T + Q (the UT covariance),  P_xm = A P_xm
              constrained:  the same with Phi for A,  Phi = [[1, 0, -(y'_k+1 - y'_k)], [0, 1, x'_k+1 - x'_k], [0, 0, 1]]
    observe   z_j = h(x, l_j) + w,  w ~ N(0, W)        sigma points over (pose, observed landmarks)
    update    A = P_za P_aa^+,  Omega = P_zz - A P_aa A^T   (a = pose + the landmarks read this step)
              standard:     S = P_zz + W_stack,  K = P_{:a} A^T S^-1
              constrained:  A* = A (I - N (N^T N)^-1 N^T),  S = A* P_aa A*^T + Omega + W_stack,  K = P_{:a} A*^T S^-1
              mean += K nu,  P -= K S K^T
              (``iterations`` > 1: iterated posterior linearisation, see unscented.marginal_update)
    insert    l = g(x, z + w)                         sigma points over (pose, w): 5-D, 11 points
              P_ll = UT covariance,  P_l: = B P_x:,  B = P_{lx} P_xx^+

Consistency (``observability="constrained"``, the default). A SLAM state has three
directions no measurement can see: a global translation and rotation of the pose and
the whole map, N = [[I2, J p], [0, 1], [I2, J l_j] ...] (J the 90-degree rotation).
Range and bearing are invariant to them, but a filter that linearises each step at its
newest estimate - the EKF with Jacobians and the UKF with its sigma-point regressions
alike - makes the linearised system observable along the global rotation: the heading
gains information that no reading carries, and the covariance becomes overconfident
(on the high noise profile both reach a median pose NEES of 4 and single runs of 10-22).
Following the observability-constrained EKF (Huang, Mourikis, Roumeliotis, IJRR 2010),
the constrained UKF keeps the unobservable subspace of its own linearised system: the
prediction's pose Jacobian is Phi (written with the prior estimates x'_k, so that
Phi N_k = N_k+1), and each update's regression is projected onto A* N = 0 with N built
from the prior pose of the step and each landmark's first estimate (kept from its
insertion); the linearisation error Omega stays in S. ``"standard"`` is the plain UKF.

The unscented transforms use Van der Merwe's scaled sigma points
(:mod:`~lmsim_zenoh.filters.unscented`): ``alpha`` sets their spread,
``beta`` the centre covariance weight (2 is optimal for Gaussians), ``kappa`` the
secondary scaling. Means of angles (the heading, the bearings) are circular
means (atan2 of the weighted sums of sin and cos) and their residuals are wrapped.

Only the pose, the noise and the landmarks observed in the step get sigma
points; the rest of the state follows through its cross-covariances with
them, which is exact for the unobserved landmarks (they enter neither model)
up to the statistical linearisation that defines the UKF's cross-covariance.
Cost per step, n landmarks and m readings: predict O(n) (11 points, one 3 x 2n
product), update O(m^3 + n m + n^2 m) (2(3 + 2m) + 1 points, the rank-2m
downdate of P dominates; the constraint adds an O(m^2) projection), insertion O(n)
per new landmark plus one O(n^2) re-layout of P: O(n^2) per step, as EKF-SLAM. The
first estimates are O(n) memory.

Association is EkfSlam's (see its module docstring for ``gate``, ``new_gate``,
``ambiguity``, ``confirm``, ``candidate_ttl``, ``prefilter_margin``): ``"known"``
requires ids; ``"nearest"`` gates each detection on the Mahalanobis distance
with the unscented innovation covariance of each candidate landmark (sigma points
over its pose + landmark block), takes the greedy mutually exclusive nearest
neighbours, drops ambiguous ones, and adds tentative landmarks confirmed on
their ``confirm``-th sighting; only confirmed landmarks are published, with the
filter's own ids 0, 1, 2, ... in order of confirmation (``id_source`` "filter").
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lmsim_zenoh.core import motion
from lmsim_zenoh.core.geometry import wrap, wrap_angle
from lmsim_zenoh.filters.association import (
    CHI2_2DOF_99,
    SlamAssociation,
)
from lmsim_zenoh.filters.base import Estimate, Filter, as_readings
from lmsim_zenoh.filters.gating import GATE_HELP, OUTLIER_GATE, READMIT, READMIT_HELP, OutlierGate
from lmsim_zenoh.filters.unscented import (
    marginal_update,
    merwe_weights,
    moments,
    residuals,
    sigma_points,
    sqrt_psd,
    unscented_transform,
    weighted_mean,
)

SIGMA_HELP = {
    "alpha": "sigma-point spread (small: close to the EKF linearisation; 1: unscaled)",
    "beta": "prior knowledge of the distribution in the centre weight (2: Gaussian)",
    "kappa": "secondary sigma-point scaling (0, or 3 - n)",
}


def move_points(X: np.ndarray, fwd: float, ang: float) -> np.ndarray:
    """motion.move on sigma points X (k, 5) = (x, y, theta, v_fwd, v_ang); returns (k, 3)."""
    d = fwd + X[:, 3]
    th = X[:, 2]
    return np.stack([X[:, 0] + d * np.cos(th), X[:, 1] + d * np.sin(th), th + ang + X[:, 4]], axis=1)


def observe_points(X: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Stacked (r, beta) readings of the landmarks at columns ``cols`` (and cols + 1) from the pose X[:, :3]."""
    dx = X[:, cols] - X[:, 0:1]
    dy = X[:, cols + 1] - X[:, 1:2]
    Z = np.empty((X.shape[0], 2 * cols.size))
    Z[:, 0::2] = np.hypot(dx, dy)
    Z[:, 1::2] = wrap_angle(np.arctan2(dy, dx) - X[:, 2:3])
    return Z


class UkfSlam(SlamAssociation, Filter):
    """UKF-SLAM with known ids or gated nearest-neighbour association (see the module docstring)."""

    name = "ukf_slam"

    @dataclass(frozen=True)
    class Options:
        association: str = field(default="known", metadata={
            "help": "data association: the simulator's ids, or gated nearest neighbour",
            "choices": ("known", "nearest")})
        alpha: float = field(default=1.0, metadata={"help": SIGMA_HELP["alpha"]})
        beta: float = field(default=2.0, metadata={"help": SIGMA_HELP["beta"]})
        kappa: float = field(default=0.0, metadata={"help": SIGMA_HELP["kappa"]})
        iterations: int = field(default=1, metadata={
            "help": "update passes: 1 the UKF, more the iterated posterior linearisation filter"})
        observability: str = field(default="constrained", metadata={
            "help": "constrained: the linearisation keeps the global translation and rotation unobservable "
                    "(consistent covariance); standard: the plain UKF", "choices": ("constrained", "standard")})
        gate: float = field(default=CHI2_2DOF_99, metadata={"help": "nearest: chi-square gate (2 DOF)"})
        new_gate: float | None = field(default=None, metadata={
            "help": "nearest: a detection closer than this to a landmark is not a new one (default 4 x gate)"})
        confirm: int = field(default=3, metadata={"help": "nearest: sightings before a landmark is published"})
        candidate_ttl: int = field(default=10, metadata={
            "help": "nearest: steps a tentative landmark may go unseen before it is dropped"})
        ambiguity: float = field(default=6.0, metadata={
            "help": "nearest: drop a match with a rival less than this farther (squared Mahalanobis)"})
        prefilter_margin: float = field(default=2.0, metadata={
            "help": "nearest: only landmarks within max range + this (m) are candidates"})
        outlier_gate: float = field(default=OUTLIER_GATE, metadata={"help": GATE_HELP})
        readmit: int = field(default=READMIT, metadata={"help": READMIT_HELP})

    def __init__(self, init_pose, V, W, options: UkfSlam.Options | None = None, *, P0=None, **given: Any) -> None:
        super().__init__(init_pose, V, W, options, **given)
        o = self.options
        if o.association not in ("known", "nearest"):
            raise ValueError(f"association must be 'known' or 'nearest', got {o.association!r}")
        if o.gate <= 0 or o.confirm < 1 or o.candidate_ttl < 0:
            raise ValueError("gate must be > 0, confirm >= 1, candidate_ttl >= 0")
        if o.alpha <= 0 or o.alpha * o.alpha * (3 + o.kappa) <= 0 or o.iterations < 1:
            raise ValueError("alpha must be > 0, alpha^2 (3 + kappa) > 0 and iterations >= 1")
        if o.observability not in ("constrained", "standard"):
            raise ValueError(f"observability must be 'constrained' or 'standard', got {o.observability!r}")
        self.association = o.association
        self.constrained = o.observability == "constrained"
        self.alpha, self.beta, self.kappa = float(o.alpha), float(o.beta), float(o.kappa)
        self.iterations = int(o.iterations)
        self.gate = float(o.gate)
        self.new_gate = float(o.new_gate) if o.new_gate is not None else 4.0 * self.gate
        self.confirm = int(o.confirm)
        self.candidate_ttl = int(o.candidate_ttl)
        self.ambiguity = float(o.ambiguity)
        self.prefilter_margin = float(o.prefilter_margin)
        self.outliers = OutlierGate(float(o.outlier_gate), int(o.readmit))
        self.x = self.init_pose.copy()
        self.x[2] = wrap(self.x[2])
        self.P = np.zeros((3, 3))
        if P0 is not None:
            P0 = np.array(P0, dtype=float)
            if P0.shape != (3, 3):
                raise ValueError("P0 must be 3x3")
            self.P[:, :] = 0.5 * (P0 + P0.T)
        self._ids = np.zeros(0, dtype=np.int64)  # per slot; -1 while tentative ("nearest" mode)
        self._hits = np.zeros(0, dtype=np.int64)
        self._last_seen = np.zeros(0, dtype=np.int64)
        self._slot: dict[int, int] = {}  # landmark id -> slot k (state rows 3+2k, 4+2k), "known" mode
        self._next_id = 0
        self._steps = 0
        self._prior = self.x[:3].copy()  # the prior (predicted) pose of the current step
        self._first = np.zeros((0, 2))  # per slot: the landmark's first estimate (the constrained nullspace)

    # ------------------------------------------------------------------ state views

    @property
    def n(self) -> int:
        return self._ids.size

    @property
    def mean(self) -> np.ndarray:
        return self.x

    @property
    def cov(self) -> np.ndarray:
        return self.P

    @property
    def landmark_ids(self) -> np.ndarray:
        return self._ids.copy()

    @property
    def _sigma(self) -> tuple[float, float, float]:
        return self.alpha, self.beta, self.kappa

    # ------------------------------------------------------------------ predict

    def predict(self, fwd: float, ang: float) -> None:
        if motion.is_stop(fwd, ang):
            return  # the vehicle stood still: no motion, no process noise
        x, P = self.x, self.P
        Pa = np.zeros((5, 5))
        Pa[:3, :3] = P[:3, :3]
        Pa[3:, 3:] = self.V
        t = unscented_transform(lambda X: move_points(X, fwd, ang), np.concatenate([x[:3], [0.0, 0.0]]), Pa,
                                *self._sigma, angles_out=(2,))
        A = t.gain[:3].T  # P_{x'x} P_xx^+ (3 x 3)
        if self.constrained:
            # Phi from the prior estimates (Phi N_k = N_k+1); Q: the noise and what A does not explain.
            Q = t.cov - A @ P[:3, :3] @ A.T
            A = np.eye(3)
            A[0, 2] = -(t.mean[1] - self._prior[1])
            A[1, 2] = t.mean[0] - self._prior[0]
            Pxx = A @ P[:3, :3] @ A.T + 0.5 * (Q + Q.T)
            P[:3, :3] = 0.5 * (Pxx + Pxx.T)
        else:
            P[:3, :3] = t.cov
        x[:3] = t.mean
        self._prior = x[:3].copy()
        if self.n:
            Pxm = A @ P[:3, 3:]
            P[:3, 3:] = Pxm
            P[3:, :3] = Pxm.T

    # ------------------------------------------------------------------ update

    def update(self, ids: np.ndarray, ranges: np.ndarray, bearings: np.ndarray) -> None:
        ids, ranges, bearings = as_readings(ids, ranges, bearings)
        self._steps += 1
        if self.association == "known":
            self._update_known(ids, ranges, bearings)
        else:
            self._update_nearest(ranges, bearings)

    def _pose_block(self) -> np.ndarray:
        return self.P[:3, :3]

    def _pose_and_landmarks(self) -> tuple[np.ndarray, np.ndarray]:
        return self.x[:3], self.x[3:].reshape(-1, 2)

    def _prune_tentative(self) -> None:
        """Marginalise out tentative landmarks not seen for ``candidate_ttl`` steps (drop their rows)."""
        stale = (self._ids < 0) & (self._steps - self._last_seen > self.candidate_ttl)
        if not stale.any():
            return
        keep_slot = ~stale
        keep = np.concatenate([np.ones(3, bool), np.repeat(keep_slot, 2)])
        self._first = self._first[keep_slot]
        self.x = self.x[keep]
        self.P = np.ascontiguousarray(self.P[np.ix_(keep, keep)])
        self._ids, self._hits, self._last_seen = (a[keep_slot] for a in (self._ids, self._hits, self._last_seen))

    def _predicted_readings(self, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unscented predicted (r, beta) (c,2) and innovation covariances S (c,2,2) of the landmarks in ``slots``."""
        c = slots.size
        idx = np.concatenate([np.broadcast_to(np.arange(3), (c, 3)), 3 + 2 * slots[:, None] + np.arange(2)], axis=1)
        mu = self.x[idx]  # (c, 5)
        Pa = self.P[idx[:, :, None], idx[:, None, :]]  # (c, 5, 5)
        w = merwe_weights(5, *self._sigma)
        L, _ = sqrt_psd(Pa)
        X = sigma_points(mu, L, w.gamma)  # (c, 11, 5)
        Z = observe_points(X.reshape(-1, 5), np.array([3])).reshape(c, 11, 2)
        zhat = weighted_mean(Z, w.Wm, (1,))
        S, _ = moments(residuals(Z, zhat, (1,)), w)
        return zhat, S + self.W

    def _batch_update(self, slots: np.ndarray, ranges: np.ndarray, bearings: np.ndarray) -> None:
        """One unscented update with the m readings of the landmarks in ``slots`` (duplicates allowed)."""
        m = slots.size
        if m == 0:
            return
        uniq, pos = np.unique(slots, return_inverse=True)
        a = np.concatenate([np.arange(3), (3 + 2 * uniq[:, None] + np.arange(2)).ravel()])
        cols = 3 + 2 * pos.reshape(-1)  # column of each reading's landmark among the sigma-point components
        z = np.stack([ranges, bearings], axis=1).ravel()
        Wz = np.zeros((2 * m, 2 * m))
        k = np.arange(m)
        Wz.reshape(m, 2, m, 2)[k, :, k, :] = self.W
        N = None
        if self.constrained:  # the global translation and rotation at the prior pose and the first estimates
            pts = np.vstack([self._prior[:2], self._first[uniq]])
            N = np.zeros((pts.shape[0], 2, 3))
            N[:, 0, 0] = N[:, 1, 1] = 1.0
            N[:, 0, 2], N[:, 1, 2] = -pts[:, 1], pts[:, 0]
            N = np.insert(N.reshape(-1, 3), 2, [0.0, 0.0, 1.0], axis=0)  # the heading row, after x and y
        marginal_update(self.x, self.P, a, lambda X: observe_points(X, cols), z, Wz, *self._sigma,
                        angles_z=np.arange(1, 2 * m, 2), angles_x=(2,), iterations=self.iterations, nullspace=N)

    # ------------------------------------------------------------------ insertion

    def _insert(self, ids: np.ndarray, ranges: np.ndarray, bearings: np.ndarray) -> None:
        """Append landmarks from readings at the current pose, one unscented inverse observation each."""
        k = ids.size
        if k == 0:
            return
        N0 = self.x.size
        x = np.zeros(N0 + 2 * k)
        x[:N0] = self.x
        P = np.zeros((N0 + 2 * k, N0 + 2 * k))
        P[:N0, :N0] = self.P
        Pa = np.zeros((5, 5))
        Pa[:3, :3] = P[:3, :3]
        Pa[3:, 3:] = self.W
        mu = np.concatenate([x[:3], [0.0, 0.0]])
        for i in range(k):
            r, b = float(ranges[i]), float(bearings[i])

            def g(X, r=r, b=b):
                a = X[:, 2] + b + X[:, 4]
                return np.stack([X[:, 0] + (r + X[:, 3]) * np.cos(a), X[:, 1] + (r + X[:, 3]) * np.sin(a)], axis=1)

            t = unscented_transform(g, mu, Pa, *self._sigma)
            j = N0 + 2 * i
            Plx = t.gain[:3].T @ P[:3, :j]  # B P_x: (2 x j): with the pose and every earlier landmark
            P[j : j + 2, :j] = Plx
            P[:j, j : j + 2] = Plx.T
            P[j : j + 2, j : j + 2] = t.cov
            x[j : j + 2] = t.mean
        self.x, self.P = x, P
        self._first = np.concatenate([self._first, x[N0:].reshape(-1, 2)])
        n0 = self._ids.size
        self._ids = np.concatenate([self._ids, ids.astype(np.int64)])
        self._hits = np.concatenate([self._hits, np.zeros(k, dtype=np.int64)])
        self._last_seen = np.concatenate([self._last_seen, np.full(k, self._steps, dtype=np.int64)])
        for i, lid in enumerate(ids):
            if lid >= 0:
                self._slot[int(lid)] = n0 + i

    # ------------------------------------------------------------------ output

    def estimate(self) -> Estimate:
        P = self.P
        slots = np.flatnonzero(self._ids >= 0)  # confirmed landmarks only, in id order
        slots = slots[np.argsort(self._ids[slots], kind="stable")]
        i = 3 + 2 * slots
        lcov = np.empty((slots.size, 2, 2))
        lcov[:, 0, 0] = P[i, i]
        lcov[:, 1, 1] = P[i + 1, i + 1]
        lcov[:, 0, 1] = lcov[:, 1, 0] = 0.5 * (P[i, i + 1] + P[i + 1, i])
        Pxx = P[:3, :3]
        return Estimate(self.x[:3].copy(), 0.5 * (Pxx + Pxx.T), self._ids[slots].copy(),
                        self.x[3:].reshape(-1, 2)[slots].copy(), lcov,
                        "filter" if self.association == "nearest" else "truth", self.outliers.stats())
