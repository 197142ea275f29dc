"""EKF-SLAM: joint pose + landmark-map extended Kalman filter.

State ``mean`` = [x, y, theta, l0x, l0y, l1x, l1y, ...] (N = 3 + 2n), ``cov`` = P (N x N).

Model (see :mod:`lmsim_zenoh.core.motion` and :mod:`lmsim_zenoh.core.sensing`):

    predict   x' = move(x, u),  u = (fwd, ang) + v,  v ~ N(0, V)
              P_xx = F P_xx F^T + G V G^T,  P_xm = F P_xm        (F, G = motion.jacobians)
    observe   z = h(x, l_j) + w,  w ~ N(0, W),  H_j = [Hx 0 .. Hl 0 ..]  (sensing.observation_jacobians)
    update    S = H P H^T + W,  K = P H^T S^-1,  mean += K nu,  P -= K S K^T
    insert    l = g(x, z),  P_ll = Gx P_xx Gx^T + Gz W Gz^T,  P_l: = Gx P_x:  (sensing.inverse_jacobians)

Consistency (``observability="constrained"``, the default): the observability-constrained EKF (OC-EKF,
Huang, Mourikis, Roumeliotis, IJRR 2010), as ukf_slam's. Range and bearing cannot see a global translation and
rotation of the pose and the whole map, N = [[I2, J p], [0, 1], [I2, J l_j] ...] (J the 90-degree rotation),
but the plain EKF's Jacobians, each at its newest estimate, make its linearised system observable along the
rotation: the heading gains information no reading carries and the covariance becomes overconfident. On MRCLAM
Dataset 6 (docs/results.md) that took robots 4 and 5, which see the first landmarks from 5 m with a heading
already 0.05 rad off and then go for tens of seconds unseen, to median NEES 18-20 and 0.72-0.78 m (232-268 and
1.02-1.15 m with the former calibration), against 4-7 and 0.41-0.50 m constrained; on the simulator's high noise
profile the mean NEES of 10 tours went from a median 4.3 (max 15.7) to 2.9 (max 5.5). The constrained filter
predicts with Phi = [[1, 0, -(y'_k+1 - y'_k)], [0, 1, x'_k+1 - x'_k], [0, 0, 1]] in place of F (x'_k the prior
- predicted - poses, so that Phi N_k = N_k+1) and projects each reading's Jacobian block onto H* N = 0
(H* = H (I - N (N^T N)^-1 N^T), the nearest such Jacobian) with N at the step's prior pose and the landmark's
first estimate, kept from its insertion. At the linearisation point itself H N = 0 already, so a reading of a
landmark that has not moved since its insertion, from a pose no update has moved, is unchanged. The outlier
gate and the association test the plain linearisation's S. ``"standard"``: the plain EKF.

Per step, all observations of landmarks already in the state are fused in one
batched update; new landmarks are inserted afterwards, from the updated pose
(a second batched update fuses any further readings of a just-inserted id in
the same step). The pose covariance starts at ``P0`` (default zero: the map
frame is anchored at the initial pose).

Cost per step is O(n^2) for m readings (the rank-2m update of P is O(n^2 m);
P H^T is O(n m^2): H is never formed densely) and predict is O(n). P is
stored C-contiguous in a flat buffer whose landmark capacity doubles; a step
that inserts landmarks re-lays the rows out in place (one O(n^2) pass, no
reallocation) - contiguous P makes the update about twice as fast as a strided
view into a capacity-sized square buffer.

Association:

* ``"known"``: ``ids`` are the landmark ids and are required (a negative id
  raises ``ValueError``; use ``"nearest"`` when the simulator hides ids). The
  published ids are the simulator's.
* ``"nearest"``: ids are ignored. Each detection is matched to the landmark
  with the smallest Mahalanobis distance inside the chi-square ``gate``, with
  mutual exclusion (:func:`~lmsim_zenoh.filters.association.greedy_assign`);
  only landmarks within ``max(range) + prefilter_margin`` of the predicted pose
  are considered. A match is dropped as ambiguous when another landmark not
  taken by this step's other detections is also inside the gate and less than
  ``ambiguity`` farther (squared Mahalanobis units: a likelihood ratio below
  e^(ambiguity/2)): with two landmarks close together and only one of them in
  view, guessing would corrupt the pose. An unmatched detection closer than ``new_gate`` to some
  landmark is ambiguous and dropped; one farther from every landmark enters the
  state at once as a *tentative* landmark (so its first readings are not
  wasted). A tentative landmark takes part in association and updates like any
  other and is confirmed on its ``confirm``-th sighting; one not seen again
  within ``candidate_ttl`` steps is removed from the state (marginalised out:
  its rows and columns are dropped), so a one-off outlier never becomes a
  phantom. Only confirmed landmarks are published, with the filter's own ids
  0, 1, 2, ... in order of confirmation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from lmsim_zenoh.core import motion, sensing
from lmsim_zenoh.core.geometry import wrap
from lmsim_zenoh.core.options import opt
from lmsim_zenoh.filters.association import CHI2_2DOF_99, SlamAssociation
from lmsim_zenoh.filters.base import Estimate, Filter, as_readings
from lmsim_zenoh.filters.gating import GATE_HELP, OUTLIER_GATE, READMIT, READMIT_HELP, OutlierGate

NOISE_BLOCKS_KEPT = 32  # readings per step up to which the stacked noise matrix is kept (0.4 MB in all)


class EkfSlam(SlamAssociation, Filter):
    """EKF-SLAM with known ids or gated nearest-neighbour association (see the module docstring)."""

    name = "ekf_slam"

    @dataclass(frozen=True)
    class Options:
        association: str = opt("known", "data association: known ids, or Mahalanobis nearest neighbour "
                               "(the node picks nearest when the sim hides ids)", choices=("known", "nearest"))
        gate: float = opt(CHI2_2DOF_99, "nearest: chi-square gate of a match (2 DOF)")
        new_gate: float | None = opt(None, "nearest: a reading farther than this from every landmark is new "
                                     "(default 4 x gate)")
        confirm: int = opt(3, "nearest: sightings before a tentative landmark is confirmed")
        candidate_ttl: int = opt(10, "nearest: steps a tentative landmark survives unseen")
        ambiguity: float = opt(6.0, "nearest: drop a match whose rival is less than this farther (squared "
                               "Mahalanobis units)")
        prefilter_margin: float = opt(2.0, "nearest: landmarks within max(range) + this (m) are tested")
        outlier_gate: float = opt(OUTLIER_GATE, GATE_HELP)
        readmit: int = opt(READMIT, READMIT_HELP)
        observability: str = opt("constrained", "constrained: the Jacobians keep the global translation and rotation "
                                 "unobservable (OC-EKF, a consistent covariance); standard: the plain EKF",
                                 choices=("constrained", "standard"))

    def __init__(self, init_pose, V, W, options: EkfSlam.Options | None = None, *, P0=None, capacity: int = 16,
                 symmetrize_every: int = 100, **given: Any) -> None:
        super().__init__(init_pose, V, W, options, **given)
        o = self.options
        if o.association not in ("known", "nearest"):
            raise ValueError(f"association must be 'known' or 'nearest', got {o.association!r}")
        if o.gate <= 0 or o.confirm < 1 or o.candidate_ttl < 0 or capacity < 1:
            raise ValueError("gate must be > 0, confirm >= 1, candidate_ttl >= 0, capacity >= 1")
        if o.observability not in ("constrained", "standard"):
            raise ValueError(f"observability must be 'constrained' or 'standard', got {o.observability!r}")
        self.constrained = o.observability == "constrained"
        self.association = o.association
        self.gate = float(o.gate)
        self.new_gate = float(o.new_gate) if o.new_gate is not None else 4.0 * self.gate
        self.prefilter_margin = float(o.prefilter_margin)
        self.outliers = OutlierGate(float(o.outlier_gate), int(o.readmit))
        self.symmetrize_every = int(symmetrize_every)
        self.ambiguity = float(o.ambiguity)
        self.confirm = int(o.confirm)
        self.candidate_ttl = int(o.candidate_ttl)
        self._n = 0
        self._cap = int(capacity)
        dim = 3 + 2 * self._cap
        self._x = np.zeros(dim)
        self._pbuf = np.zeros(dim * dim)
        self._ids = np.zeros(self._cap, dtype=np.int64)  # -1 while tentative ("nearest" mode)
        self._hits = np.zeros(self._cap, dtype=np.int64)  # sightings per slot
        self._last_seen = np.zeros(self._cap, dtype=np.int64)  # update() count at the last sighting
        self._first = np.zeros((self._cap, 2))  # per slot: the landmark's first estimate (the constrained nullspace)
        self._slot: dict[int, int] = {}  # landmark id -> slot k (state rows 3+2k, 4+2k)
        self._next_id = 0  # own ids in "nearest" mode
        self._steps = 0  # update() calls, for candidate ages and periodic symmetrization
        self._wblocks: dict[int, np.ndarray] = {}
        self._layout = 0  # bumped whenever slots are added or removed
        self._order_for: tuple[int, int] | None = None  # estimate(): (layout, next id) its slot order is for
        self._order: tuple[np.ndarray, np.ndarray, np.ndarray] = ()  # type: ignore[assignment]
        self._x[:3] = self.init_pose
        self._x[2] = wrap(self._x[2])
        self._prior = self._x[:3].tolist()  # the prior (predicted) pose of the current step (constrained)
        if P0 is not None:
            P0 = np.array(P0, dtype=float)
            if P0.shape != (3, 3):
                raise ValueError("P0 must be 3x3")
            self.cov[:, :] = 0.5 * (P0 + P0.T)

    # ------------------------------------------------------------------ state views

    @property
    def dim(self) -> int:
        return 3 + 2 * self._n

    @property
    def mean(self) -> np.ndarray:
        """State mean (view, length 3 + 2n)."""
        return self._x[: self.dim]

    @property
    def cov(self) -> np.ndarray:
        """State covariance (C-contiguous view, (3 + 2n)^2)."""
        N = self.dim
        return self._pbuf[: N * N].reshape(N, N)

    @property
    def landmark_ids(self) -> np.ndarray:
        """Landmark ids in state order (-1 for a tentative landmark in "nearest" mode)."""
        return self._ids[: self._n].copy()

    # ------------------------------------------------------------------ predict

    def predict(self, fwd: float, ang: float) -> None:
        if motion.is_stop(fwd, ang):
            return  # the vehicle stood still: no motion, no process noise
        x, P = self._x, self.cov
        x0, y0, th = x[:3].tolist()
        c, s = math.cos(th), math.sin(th)
        x1, y1 = x0 + fwd * c, y0 + fwd * s
        a, b = -fwd * s, fwd * c  # F's only off-diagonals, F[0, 2] and F[1, 2]
        if self.constrained:
            # Phi from the prior estimates, Phi[0, 2] = -(y'_k+1 - y'_k), Phi[1, 2] = x'_k+1 - x'_k, so that
            # Phi N_k = N_k+1: the linearised motion keeps the global rotation unobservable (with F it is
            # the same except by the last update's correction of the position).
            a, b = -(y1 - self._prior[1]), x1 - self._prior[0]
            P[:3, :3] = motion.phi_cov_step(P[:3, :3], self.V, a, b, c, s)
        else:
            P[:3, :3] = motion.pose_cov_step(P[:3, :3], self.V, fwd, c, s)
        if self._n:  # P_xm <- F P_xm: rows 0 and 1 gain a and b times row 2
            Pxm = P[:3, 3:]
            Pxm[0] += a * Pxm[2]
            Pxm[1] += b * Pxm[2]
            P[3:, :3] = Pxm.T
        x[:3] = (x1, y1, wrap(th + ang))
        self._prior = [x1, y1, float(x[2])]

    # ------------------------------------------------------------------ update

    def update(self, ids: np.ndarray, ranges: np.ndarray, bearings: np.ndarray) -> None:
        ids, ranges, bearings = as_readings(ids, ranges, bearings)
        self._steps += 1
        if self.association == "known":
            self._update_known(ids, ranges, bearings)
        else:
            self._update_nearest(ranges, bearings)
        if self.symmetrize_every > 0 and self._steps % self.symmetrize_every == 0:
            self._symmetrize()

    def _symmetrize(self, block: int = 64) -> None:
        """P = (P + P^T) / 2 in place, tile by tile (a whole-matrix P.T pass is cache-hostile).

        The row-block update ``P -= A^T A`` is symmetric only up to rounding; this
        runs every ``symmetrize_every`` updates so the asymmetry cannot accumulate.
        """
        P, N = self.cov, self.dim
        for i in range(0, N, block):
            d = P[i : i + block, i : i + block]
            d[...] = 0.5 * (d + d.T)
            for j in range(i + block, N, block):
                a, b = P[i : i + block, j : j + block], P[j : j + block, i : i + block]
                m = 0.5 * (a + b.T)
                a[...] = m
                b[...] = m.T

    def _pose_block(self) -> np.ndarray:
        return self.cov[:3, :3]

    def _pose_and_landmarks(self) -> tuple[np.ndarray, np.ndarray]:
        return self._x[:3], self._x[3 : self.dim].reshape(-1, 2)

    def _prune_tentative(self) -> None:
        """Marginalise out tentative landmarks not seen for ``candidate_ttl`` steps."""
        n = self._n
        stale = (self._ids[:n] < 0) & (self._steps - self._last_seen[:n] > self.candidate_ttl)
        if not stale.any():
            return
        keep_slot = ~stale
        keep = np.concatenate([np.ones(3, bool), np.repeat(keep_slot, 2)])
        x_new = self._x[: self.dim][keep]
        P_new = self.cov[np.ix_(keep, keep)]
        for arr in (self._ids, self._hits, self._last_seen, self._first):
            kept = arr[:n][keep_slot]
            arr[: kept.shape[0]] = kept
        self._n = int(keep_slot.sum())
        self._layout += 1
        self._x[: self.dim] = x_new
        self.cov[...] = P_new

    def _predicted_readings(self, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predicted (r, beta) (c,2) and innovation covariances S (c,2,2) of the landmarks in ``slots``."""
        x, P = self._x, self.cov
        zhat, Hx, Hl = sensing.observation_jacobians_many(x[:3], x[3 : self.dim].reshape(-1, 2)[slots])
        cols = 3 + 2 * slots[:, None] + np.arange(2)  # (c, 2)
        Pxl = P[:3][:, cols].transpose(1, 0, 2)  # (c, 3, 2)
        Pll = P[cols[:, :, None], cols[:, None, :]]  # (c, 2, 2)
        HxPxl_Hl = Hx @ Pxl @ Hl.transpose(0, 2, 1)
        S = Hx @ P[:3, :3] @ Hx.transpose(0, 2, 1) + HxPxl_Hl + HxPxl_Hl.transpose(0, 2, 1)
        S += Hl @ Pll @ Hl.transpose(0, 2, 1) + self.W
        return zhat, S

    def _batch_update(self, slots: np.ndarray, ranges: np.ndarray, bearings: np.ndarray) -> None:
        """One EKF update with the m readings of the landmarks in ``slots`` (duplicates allowed).

        H = Hs E: E picks the state columns a reading involves (the pose, then each reading's landmark;
        3 + 2m columns, a landmark read twice twice) and Hs (2m x (3 + 2m)) holds the Jacobians, built in
        Python floats. So P H^T = P[:, cols] Hs^T and H P H^T = Hs (P H^T)[cols] are two small products,
        O(N m^2), and the step's cost is the O(N^2 m) downdate of P: a step sees a few landmarks, and
        numpy's per-call overhead (a few microseconds a call), not the arithmetic, was the cost of the
        small maps' update - fewer calls made it about twice as fast.
        """
        m = len(slots)
        if m == 0:
            return
        N = self.dim
        x, P = self._x, self.cov
        x0, y0, th = x[:3].tolist()
        lms = x[3:N].tolist()
        slots_l = np.asarray(slots).tolist()
        cols = [0, 1, 2]
        Hs = np.zeros((2 * m, 3 + 2 * m))
        nu = [0.0] * (2 * m)
        for i, (s, r, b) in enumerate(zip(slots_l, np.asarray(ranges).tolist(), np.asarray(bearings).tolist(),
                                          strict=True)):
            dx, dy = lms[2 * s] - x0, lms[2 * s + 1] - y0
            q = dx * dx + dy * dy
            rq = math.sqrt(q)
            cols += (3 + 2 * s, 4 + 2 * s)
            c = 3 + 2 * i
            hr, hb = Hs[2 * i], Hs[2 * i + 1]
            hr[0], hr[1], hr[c], hr[c + 1] = -dx / rq, -dy / rq, dx / rq, dy / rq
            hb[0], hb[1], hb[2], hb[c], hb[c + 1] = dy / q, -dx / q, -1.0, -dy / q, dx / q
            nu[2 * i] = r - rq
            nu[2 * i + 1] = wrap(b - wrap(math.atan2(dy, dx) - th))
        if self.constrained:
            _constrain(Hs, self._prior, self._first[slots_l])
        PHt = P[:, cols] @ Hs.T  # (N x 2m)
        S = Hs @ PHt[cols]  # Cholesky reads its lower triangle only: no symmetrisation needed
        S += self._noise_blocks(m)
        # S = L L^T;  A = L^-1 (P H^T)^T  =>  K nu = A^T L^-1 nu,  K S K^T = A^T A.  The inverse of the small
        # triangular L times the (2m x N) right-hand side is one product (np.linalg.solve costs more per call).
        Linv = np.linalg.inv(np.linalg.cholesky(S))
        A = Linv @ PHt.T
        x[:N] += (Linv @ nu) @ A
        x[2] = wrap(x[2])
        # P -= A^T A, in place, in row blocks small enough for the temporary to stay in cache.
        At = np.ascontiguousarray(A.T)
        step = max(8, 32768 // N)
        for r0 in range(0, N, step):
            P[r0 : r0 + step] -= At[r0 : r0 + step] @ A

    def _noise_blocks(self, m: int) -> np.ndarray:
        """blockdiag(W, ..., W) of m readings, kept for the small counts a step usually has (a bounded
        cache: a step of hundreds of readings, genuine or forged, is rare and costs far more than this)."""
        blk = self._wblocks.get(m)
        if blk is None:
            blk = np.kron(np.eye(m), self.W)
            if m <= NOISE_BLOCKS_KEPT:
                blk.flags.writeable = False
                self._wblocks[m] = blk
        return blk

    # ------------------------------------------------------------------ insertion

    def _reserve(self, k: int) -> None:
        """Make room for k more landmarks, keeping P C-contiguous at its new size."""
        n_old, n_new = self._n, self._n + k
        N_old, N_new = 3 + 2 * n_old, 3 + 2 * n_new
        if n_new > self._cap:
            cap = max(2 * self._cap, n_new)
            dim = 3 + 2 * cap
            x = np.zeros(dim)
            x[:N_old] = self._x[:N_old]
            buf = np.zeros(dim * dim)
            buf[: N_new * N_new].reshape(N_new, N_new)[:N_old, :N_old] = self.cov
            grown = []
            for arr in (self._ids, self._hits, self._last_seen, self._first):
                a = np.zeros((cap, *arr.shape[1:]), dtype=arr.dtype)
                a[:n_old] = arr[:n_old]
                grown.append(a)
            self._x, self._pbuf, self._cap = x, buf, cap
            self._ids, self._hits, self._last_seen, self._first = grown
        else:
            buf = self._pbuf
            # Move rows to stride N_new, last rows first: a chunk's destination never covers a
            # row not yet moved (numpy copies through a temporary where a chunk overlaps itself).
            chunk = max(1, 65536 // N_new)
            hi = N_old
            while hi > 0:
                lo = max(0, hi - chunk)
                src = buf[lo * N_old : hi * N_old].reshape(hi - lo, N_old)
                dst = buf[lo * N_new : hi * N_new].reshape(hi - lo, N_new)
                dst[:, :N_old] = src
                dst[:, N_old:] = 0.0
                hi = lo
            buf[N_old * N_new : N_new * N_new] = 0.0
        self._n = n_new
        self._layout += 1

    def _insert(self, ids: np.ndarray, ranges: np.ndarray, bearings: np.ndarray) -> None:
        """Append landmarks from readings at the current pose (cross-covariances with everything)."""
        k = ids.size
        if k == 0:
            return
        N0 = self.dim
        self._reserve(k)
        x, P = self._x, self.cov
        pose = x[:3].copy()
        for i in range(k):
            j = N0 + 2 * i
            l = sensing.inverse(pose, ranges[i], bearings[i])  # noqa: E741
            Gx, Gz = sensing.inverse_jacobians(pose, ranges[i], bearings[i])
            Plx = Gx @ P[:3, :j]  # cross-covariances with the pose and every earlier landmark
            P[j : j + 2, :j] = Plx
            P[:j, j : j + 2] = Plx.T
            Pll = Gx @ P[:3, :3] @ Gx.T + Gz @ self.W @ Gz.T
            P[j : j + 2, j : j + 2] = 0.5 * (Pll + Pll.T)
            x[j : j + 2] = l
            slot = (j - 3) // 2
            self._first[slot] = l
            self._ids[slot] = ids[i]
            self._hits[slot] = 0
            if ids[i] >= 0:
                self._slot[int(ids[i])] = slot

    # ------------------------------------------------------------------ output

    def estimate(self) -> Estimate:
        """The pose, its covariance and every confirmed landmark with its 2x2 marginal, in id order."""
        n, N = self._n, self.dim
        if self._order_for != (self._layout, self._next_id):
            # Which slots are published, and where, changes only when landmarks are inserted or pruned (the
            # layout moves) or confirmed (the next own id moves).
            if self.association == "known":  # every landmark is confirmed
                slots = np.argsort(self._ids[:n], kind="stable")
            else:
                slots = np.flatnonzero(self._ids[:n] >= 0)
                slots = slots[np.argsort(self._ids[slots], kind="stable")]
            r = 3 + 2 * slots
            blocks = np.stack([r * N + r, r * N + r + 1, (r + 1) * N + r, (r + 1) * N + r + 1], axis=1)
            xy = np.stack([r, r + 1], axis=1)
            self._order = (slots, blocks, xy)
            self._order_for = (self._layout, self._next_id)
        slots, blocks, xy = self._order
        lcov = self._pbuf.take(blocks)  # (n, 4): the diagonal 2x2 blocks of P, row-major
        lcov[:, 1] = lcov[:, 2] = 0.5 * (lcov[:, 1] + lcov[:, 2])
        Pxx = self.cov[:3, :3]
        return Estimate(self._x[:3].copy(), 0.5 * (Pxx + Pxx.T), self._ids[slots], self._x.take(xy),
                        lcov.reshape(-1, 2, 2), "filter" if self.association == "nearest" else "truth",
                        self.outliers.stats())


def _constrain(Hs: np.ndarray, prior: list[float], first: np.ndarray) -> None:
    """Project each reading's Jacobian block onto H* N = 0, in place (the OC-EKF's nearest such Jacobian in the
    Frobenius norm, Huang, Mourikis, Roumeliotis, IJRR 2010): H* = H (I - N (N^T N)^-1 N^T).

    Reading i's block is over (pose, its landmark), rows 2i and 2i + 1 of ``Hs``, columns 0-2 and 3 + 2i, 4 + 2i;
    its N = [[I2, J p], [0, 1], [I2, J l]] spans the global translation and rotation at the step's prior pose p
    and the landmark's first estimate l (J the 90-degree rotation: J (x, y) = (-y, x))."""
    m = first.shape[0]
    i = np.arange(m)
    cols = np.concatenate([np.broadcast_to(np.arange(3), (m, 3)), 3 + 2 * i[:, None] + np.arange(2)], axis=1)
    rows = 2 * i[:, None] + np.arange(2)
    H = Hs[rows[:, :, None], cols[:, None, :]]  # (m, 2, 5)
    N = np.zeros((m, 5, 3))
    N[:, 0, 0] = N[:, 1, 1] = N[:, 2, 2] = N[:, 3, 0] = N[:, 4, 1] = 1.0
    N[:, 0, 2], N[:, 1, 2] = -prior[1], prior[0]
    N[:, 3, 2], N[:, 4, 2] = -first[:, 1], first[:, 0]
    Nt = N.transpose(0, 2, 1)
    HN = H @ N
    H -= HN @ np.linalg.solve(Nt @ N, Nt)
    Hs[rows[:, :, None], cols[:, None, :]] = H
