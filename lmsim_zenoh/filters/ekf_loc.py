"""EKF localization on the true map.

State: the pose x = (x, y, theta) and its 3x3 covariance P.

    predict   x' = move(x, u),  P' = F P F^T + G V G^T          (motion.jacobians)
    update    z_j = h(x, l_j) + w,  l_j the TRUE landmark j (set_true_landmarks)
              H = [Hx_1; ...; Hx_m] (2m x 3),  S = H P H^T + W_stack,  K = P H^T S^-1
              x += K nu (bearing innovations wrapped),  P = (I - K H) P (I - K H)^T + K W_stack K^T

All of a step's readings are fused in one batched update. Readings with an id
not in the true map are skipped; with hidden ids (-1) a reading is associated
to the nearest true landmark inside the chi-square ``gate`` (mutually
exclusive, :func:`~lmsim_zenoh.filters.association.greedy_assign`). Until the
map is set, ``update`` does nothing (the filter dead-reckons).

Outliers: a reading whose innovation fails the chi-square ``outlier_gate`` (with its own
S_i = Hx_i P Hx_i^T + W) is not used; a landmark's ``readmit``-th gated sighting in a row is used
after all, with P inflated to fit it (:mod:`~lmsim_zenoh.filters.gating`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from lmsim_zenoh.core import motion, sensing
from lmsim_zenoh.core.geometry import wrap
from lmsim_zenoh.core.options import opt
from lmsim_zenoh.filters.association import CHI2_2DOF_99, gated_nearest, in_reach
from lmsim_zenoh.filters.base import Estimate, Filter, as_readings, empty_landmarks
from lmsim_zenoh.filters.gating import (
    GATE_HELP,
    OUTLIER_GATE,
    READMIT,
    READMIT_HELP,
    OutlierGate,
    inflation,
    mahalanobis2,
)


class KnownMap:
    """The true landmark map a localization filter is given: ids, positions and each id's row."""

    _map_ids: np.ndarray
    _map_xy: np.ndarray
    _index: dict[int, int]

    def set_true_landmarks(self, ids: np.ndarray, xy: np.ndarray) -> None:
        self._map_ids = np.asarray(ids, dtype=np.int64).reshape(-1).copy()
        self._map_xy = np.asarray(xy, dtype=float).reshape(-1, 2).copy()
        self._index = {int(i): k for k, i in enumerate(self._map_ids)}


class EkfLoc(KnownMap, Filter):
    """Pose-only EKF using the true landmark positions."""

    name = "ekf_loc"
    needs_truth_landmarks = True

    @dataclass(frozen=True)
    class Options:
        gate: float = opt(CHI2_2DOF_99, "hidden ids: chi-square gate of a match to a true landmark (2 DOF)")
        prefilter_margin: float = opt(2.0, "hidden ids: true landmarks within max(range) + this (m) are tested")
        outlier_gate: float = opt(OUTLIER_GATE, GATE_HELP)
        readmit: int = opt(READMIT, READMIT_HELP)

    def __init__(self, init_pose, V, W, options: EkfLoc.Options | None = None, *, P0=None, **given: Any) -> None:
        super().__init__(init_pose, V, W, options, **given)
        self.outliers = OutlierGate(float(self.options.outlier_gate), int(self.options.readmit))
        self.gate = float(self.options.gate)
        self.prefilter_margin = float(self.options.prefilter_margin)
        self.x = self.init_pose.copy()
        self.x[2] = wrap(self.x[2])
        self.P = np.zeros((3, 3)) if P0 is None else np.array(P0, dtype=float).reshape(3, 3)
        KnownMap.set_true_landmarks(self, np.zeros(0, dtype=np.int64), np.zeros((0, 2)))  # none yet

    def predict(self, fwd: float, ang: float) -> None:
        self.x, self.P = motion.propagate(self.x, self.P, fwd, ang, self.V)

    def _associate(self, ids: np.ndarray, ranges: np.ndarray, bearings: np.ndarray) -> np.ndarray:
        """Index into the true map of each reading, or -1."""
        idx = np.array([self._index.get(int(i), -1) for i in ids], dtype=np.int64)
        hidden = np.flatnonzero(ids < 0)
        if hidden.size == 0:
            return idx
        cand = in_reach(self.x, self._map_xy, ranges[hidden], self.prefilter_margin)
        cand = np.setdiff1d(cand, idx[idx >= 0])  # a landmark already seen by id is not available
        if cand.size == 0:
            return idx
        zhat = np.zeros((cand.size, 2))
        S = np.zeros((cand.size, 2, 2))
        for k, c in enumerate(cand):
            zhat[k], Hx, _ = sensing.observation_jacobians(self.x, self._map_xy[c])
            S[k] = Hx @ self.P @ Hx.T + self.W
        a, _ = gated_nearest(ranges[hidden], bearings[hidden], zhat, S, self.gate)
        idx[hidden[a >= 0]] = cand[a[a >= 0]]
        return idx

    def update(self, ids: np.ndarray, ranges: np.ndarray, bearings: np.ndarray) -> None:
        ids, ranges, bearings = as_readings(ids, ranges, bearings)
        if self._map_xy.shape[0] == 0 or ids.size == 0:
            return
        idx = self._associate(ids, ranges, bearings)
        use = np.flatnonzero(idx >= 0)
        m = use.size
        if m == 0:
            return
        H = np.zeros((2 * m, 3))
        nu = np.zeros(2 * m)
        for k, i in enumerate(use):
            zhat, H[2 * k : 2 * k + 2], _ = sensing.observation_jacobians(self.x, self._map_xy[idx[i]])
            nu[2 * k : 2 * k + 2] = (ranges[i] - zhat[0], wrap(bearings[i] - zhat[1]))
        Hk = H.reshape(m, 2, 3)
        Sx = Hk @ self.P @ Hk.transpose(0, 2, 1)
        nuk = nu.reshape(m, 2)
        ok, back = self.outliers.screen(self._map_ids[idx[use]], mahalanobis2(nuk, Sx + self.W))
        if back.any():  # a lost filter: widen P until the re-admitted sightings fit the gate
            self.P = self.P * max(inflation(nuk[k], Sx[k] + self.W, Sx[k], self.outliers.gate)
                                  for k in np.flatnonzero(back))
        if not ok.all():
            m = int(ok.sum())
            if m == 0:
                return
            H, nu = Hk[ok].reshape(2 * m, 3), nuk[ok].reshape(-1)
        Wst = np.kron(np.eye(m), self.W)
        PHt = self.P @ H.T
        S = H @ PHt
        S = 0.5 * (S + S.T) + Wst
        K = np.linalg.solve(S, PHt.T).T  # S symmetric: K = P H^T S^-1
        self.x = self.x + K @ nu
        self.x[2] = wrap(self.x[2])
        IKH = np.eye(3) - K @ H
        P = IKH @ self.P @ IKH.T + K @ Wst @ K.T
        self.P = 0.5 * (P + P.T)

    def estimate(self) -> Estimate:
        return Estimate(self.x.copy(), self.P.copy(), *empty_landmarks(), stats=self.outliers.stats())
