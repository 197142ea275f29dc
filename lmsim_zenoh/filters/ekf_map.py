"""EKF mapping on the true pose.

The pose is known (``set_true_pose`` before each ``update``), so landmarks are
independent: the state is one 2-vector l_j and 2x2 covariance P_j per landmark
(the joint covariance is block diagonal and is stored as blocks).

    insert    l_j = g(x, z),  P_j = Gz W Gz^T                 (sensing.inverse_jacobians)
    update    z = h(x, l_j) + w,  S = Hl P_j Hl^T + W,  K = P_j Hl^T S^-1   (sensing.observation_jacobians)
              l_j += K nu,  P_j = (I - K Hl) P_j (I - K Hl)^T + K W K^T

Each reading costs O(1). ``predict`` does nothing (the pose is not estimated);
``estimate`` returns the last true pose with zero covariance (``init_pose``
until the first ``set_true_pose``).

With hidden ids (-1) a reading is associated to the nearest landmark inside
the chi-square ``gate`` (mutually exclusive); an unmatched reading farther than
``new_gate`` from every landmark becomes a candidate, promoted on its
``confirm``-th sighting, as in :class:`~lmsim_zenoh.filters.ekf_slam.EkfSlam`;
the filter then publishes its own ids 0, 1, 2, ...

Outliers (known ids): a reading of a mapped landmark whose innovation fails the chi-square
``outlier_gate`` is not used; the ``readmit``-th gated reading in a row, of two landmarks or more, is
used after all, with that landmark's covariance inflated to fit it (the pose is the truth here, so the
landmark is what is wrong; :mod:`~lmsim_zenoh.filters.gating`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from lmsim_zenoh.core import sensing
from lmsim_zenoh.core.geometry import wrap
from lmsim_zenoh.core.options import opt
from lmsim_zenoh.filters.association import CHI2_2DOF_99, CandidateTracker, gated_nearest, in_reach
from lmsim_zenoh.filters.base import Estimate, Filter, as_readings
from lmsim_zenoh.filters.gating import (
    GATE_HELP,
    OUTLIER_GATE,
    READMIT,
    READMIT_HELP,
    OutlierGate,
    inflation,
    mahalanobis2,
)


class EkfMap(Filter):
    """Landmark mapping with the true pose (independent 2x2 EKFs)."""

    name = "ekf_map"
    needs_truth_pose = True

    @dataclass(frozen=True)
    class Options:
        gate: float = opt(CHI2_2DOF_99, "hidden ids: chi-square gate of a match (2 DOF)")
        new_gate: float | None = opt(None, "hidden ids: a reading farther than this from every landmark is new "
                                     "(default 4 x gate)")
        confirm: int = opt(3, "hidden ids: sightings before a candidate becomes a landmark")
        candidate_ttl: int = opt(10, "hidden ids: steps a candidate survives unseen")
        prefilter_margin: float = opt(2.0, "hidden ids: landmarks within max(range) + this (m) are tested")
        outlier_gate: float = opt(OUTLIER_GATE, GATE_HELP)
        readmit: int = opt(READMIT, READMIT_HELP)

    def __init__(self, init_pose, V, W, options: EkfMap.Options | None = None, *, capacity: int = 16,
                 **given: Any) -> None:
        super().__init__(init_pose, V, W, options, **given)
        o = self.options
        self.pose = self.init_pose.copy()
        self.pose[2] = wrap(self.pose[2])
        self.gate = float(o.gate)
        self.new_gate = float(o.new_gate) if o.new_gate is not None else 4.0 * self.gate
        self.prefilter_margin = float(o.prefilter_margin)
        self.outliers = OutlierGate(float(o.outlier_gate), int(o.readmit))
        self.candidates = CandidateTracker(self.gate, int(o.confirm), int(o.candidate_ttl))
        self._n = 0
        self._l = np.zeros((capacity, 2))
        self._P = np.zeros((capacity, 2, 2))
        self._ids = np.zeros(capacity, dtype=np.int64)
        self._slot: dict[int, int] = {}
        self._next_id = 0
        self._steps = 0

    def set_true_pose(self, pose: np.ndarray) -> None:
        self.pose = np.asarray(pose, dtype=float).reshape(3).copy()

    def predict(self, fwd: float, ang: float) -> None:
        """Nothing to predict: the landmarks are static and the pose comes from set_true_pose."""

    def _insert(self, lid: int, r: float, b: float) -> None:
        if self._n == self._l.shape[0]:
            cap = 2 * self._n
            self._l = np.concatenate([self._l, np.zeros((cap - self._n, 2))])
            self._P = np.concatenate([self._P, np.zeros((cap - self._n, 2, 2))])
            self._ids = np.concatenate([self._ids, np.zeros(cap - self._n, dtype=np.int64)])
        k = self._n
        _, Gz = sensing.inverse_jacobians(self.pose, r, b)
        self._l[k] = sensing.inverse(self.pose, r, b)
        P = Gz @ self.W @ Gz.T
        self._P[k] = 0.5 * (P + P.T)
        self._ids[k] = lid
        self._slot[int(lid)] = k
        self._n += 1

    def _correct(self, k: int, r: float, b: float, gated: bool = False) -> None:
        zhat, _, Hl = sensing.observation_jacobians(self.pose, self._l[k])
        nu = np.array([r - zhat[0], wrap(b - zhat[1])])
        P = self._P[k]
        PHt = P @ Hl.T
        S = Hl @ PHt + self.W
        if gated:
            use, back = self.outliers.screen(self._ids[k : k + 1], mahalanobis2(nu[None], S[None]))
            if not use[0]:
                return
            if back[0]:  # the landmark, not the true pose, is wrong: widen it until the reading fits the gate
                P = P * inflation(nu, S, S - self.W, self.outliers.gate)
                PHt = P @ Hl.T
                S = Hl @ PHt + self.W
        K = np.linalg.solve(S, PHt.T).T
        self._l[k] = self._l[k] + K @ nu
        IKH = np.eye(2) - K @ Hl
        P = IKH @ P @ IKH.T + K @ self.W @ K.T
        self._P[k] = 0.5 * (P + P.T)

    def update(self, ids: np.ndarray, ranges: np.ndarray, bearings: np.ndarray) -> None:
        ids, ranges, bearings = as_readings(ids, ranges, bearings)
        self._steps += 1
        if ids.size and ids.min() < 0:
            self._update_nearest(ranges, bearings)
            return
        for i, r, b in zip(ids.tolist(), ranges.tolist(), bearings.tolist(), strict=True):
            k = self._slot.get(i)
            if k is None:
                self._insert(i, r, b)
            else:
                self._correct(k, r, b, gated=True)

    def _update_nearest(self, ranges: np.ndarray, bearings: np.ndarray) -> None:
        m = ranges.size
        match = np.full(m, -1, dtype=np.int64)
        near = np.zeros(m, dtype=bool)
        cand = in_reach(self.pose, self._l[: self._n], ranges, self.prefilter_margin)
        if cand.size:
            zhat = np.zeros((cand.size, 2))
            S = np.zeros((cand.size, 2, 2))
            for j, c in enumerate(cand):
                zhat[j], _, Hl = sensing.observation_jacobians(self.pose, self._l[c])
                S[j] = Hl @ self._P[c] @ Hl.T + self.W
            a, d2 = gated_nearest(ranges, bearings, zhat, S, self.gate)
            match[a >= 0] = cand[a[a >= 0]]
            near = d2.min(axis=1) < self.new_gate
        for i in np.flatnonzero(match >= 0):
            self._correct(int(match[i]), ranges[i], bearings[i])
        free = np.flatnonzero((match < 0) & ~near)
        pts = np.zeros((free.size, 2))
        covs = np.zeros((free.size, 2, 2))
        for j, i in enumerate(free):
            pts[j] = sensing.inverse(self.pose, ranges[i], bearings[i])
            _, Gz = sensing.inverse_jacobians(self.pose, ranges[i], bearings[i])
            covs[j] = Gz @ self.W @ Gz.T
        for i in free[self.candidates.observe(self._steps, pts, covs)]:
            self._insert(self._next_id, ranges[i], bearings[i])
            self._next_id += 1

    def estimate(self) -> Estimate:
        n = self._n
        return Estimate(self.pose.copy(), np.zeros((3, 3)), self._ids[:n].copy(), self._l[:n].copy(),
                        self._P[:n].copy(), stats=self.outliers.stats())
