"""UKF localization on the true map.

State: the pose x = (x, y, theta) and its 3x3 covariance P.

    predict   x' = move(x, u + v),  v ~ N(0, V): unscented transform over (x, v), 5-D, 11 sigma points
    update    z = [h(x, l_j)]_j + w,  w ~ N(0, W_stack),  l_j the TRUE landmarks (set_true_landmarks):
              unscented transform of h over N(x, P) (3-D, 7 points): zbar, P_zz, P_xz
              S = P_zz + W_stack,  K = P_xz S^-1,  x += K nu,  P -= K S K^T
              (``iterations`` > 1: iterated posterior linearisation, see unscented.marginal_update)

Scaled sigma points (``alpha``, ``beta``, ``kappa``; see
:mod:`~lmsim_zenoh.filters.unscented`); the heading and the bearings are
averaged as circular means and their residuals wrapped. A stop command
(:func:`~lmsim_zenoh.core.motion.is_stop`) skips the prediction.

Association is EkfLoc's: all of a step's readings are fused in one batched
update, readings with an id not in the true map are skipped, and with hidden ids
(-1) a reading is associated to the nearest true landmark inside the chi-square
``gate`` (mutually exclusive, :func:`~lmsim_zenoh.filters.association.greedy_assign`),
here with the unscented innovation covariance of each candidate. Until the map
is set, ``update`` does nothing (the filter dead-reckons).

Outliers: a reading whose innovation fails the chi-square ``outlier_gate`` (its unscented
predicted reading and S_i = P_zz,i + W) is not used; a landmark's ``readmit``-th gated sighting in a
row is used after all, with P inflated to fit it (:mod:`~lmsim_zenoh.filters.gating`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lmsim_zenoh.core import motion
from lmsim_zenoh.core.geometry import wrap, wrap_angle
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
from lmsim_zenoh.filters.ukf_slam import SIGMA_HELP, move_points
from lmsim_zenoh.filters.unscented import marginal_update, unscented_transform


def observe_map(X: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Stacked (r, beta) of the fixed landmarks ``xy`` (m, 2) from the poses X (k, 3); returns (k, 2m)."""
    dx = xy[None, :, 0] - X[:, 0:1]
    dy = xy[None, :, 1] - X[:, 1:2]
    Z = np.empty((X.shape[0], 2 * xy.shape[0]))
    Z[:, 0::2] = np.hypot(dx, dy)
    Z[:, 1::2] = wrap_angle(np.arctan2(dy, dx) - X[:, 2:3])
    return Z


class UkfLoc(Filter):
    """Pose-only UKF using the true landmark positions."""

    name = "ukf_loc"
    needs_truth_landmarks = True

    @dataclass(frozen=True)
    class Options:
        alpha: float = field(default=1.0, metadata={"help": SIGMA_HELP["alpha"]})
        beta: float = field(default=2.0, metadata={"help": SIGMA_HELP["beta"]})
        kappa: float = field(default=0.0, metadata={"help": SIGMA_HELP["kappa"]})
        iterations: int = field(default=1, metadata={
            "help": "update passes: 1 the UKF, more the iterated posterior linearisation filter"})
        gate: float = field(default=CHI2_2DOF_99, metadata={"help": "hidden ids: chi-square gate (2 DOF)"})
        prefilter_margin: float = field(default=2.0, metadata={
            "help": "hidden ids: only true landmarks within max range + this (m) are candidates"})
        outlier_gate: float = field(default=OUTLIER_GATE, metadata={"help": GATE_HELP})
        readmit: int = field(default=READMIT, metadata={"help": READMIT_HELP})

    def __init__(self, init_pose, V, W, options: UkfLoc.Options | None = None, *, P0=None, **given: Any) -> None:
        super().__init__(init_pose, V, W, options, **given)
        o = self.options
        if o.alpha <= 0 or o.alpha * o.alpha * (3 + o.kappa) <= 0 or o.gate <= 0 or o.iterations < 1:
            raise ValueError("alpha must be > 0, alpha^2 (3 + kappa) > 0, gate > 0 and iterations >= 1")
        self.alpha, self.beta, self.kappa = float(o.alpha), float(o.beta), float(o.kappa)
        self.iterations = int(o.iterations)
        self.gate = float(o.gate)
        self.prefilter_margin = float(o.prefilter_margin)
        self.outliers = OutlierGate(float(o.outlier_gate), int(o.readmit))
        self.x = self.init_pose.copy()
        self.x[2] = wrap(self.x[2])
        self.P = np.zeros((3, 3)) if P0 is None else np.array(P0, dtype=float).reshape(3, 3)
        self._map_ids = np.zeros(0, dtype=np.int64)
        self._map_xy = np.zeros((0, 2))
        self._index: dict[int, int] = {}

    @property
    def _sigma(self) -> tuple[float, float, float]:
        return self.alpha, self.beta, self.kappa

    def set_true_landmarks(self, ids: np.ndarray, xy: np.ndarray) -> None:
        self._map_ids = np.asarray(ids, dtype=np.int64).reshape(-1).copy()
        self._map_xy = np.asarray(xy, dtype=float).reshape(-1, 2).copy()
        self._index = {int(i): k for k, i in enumerate(self._map_ids)}

    def predict(self, fwd: float, ang: float) -> None:
        if motion.is_stop(fwd, ang):
            return
        Pa = np.zeros((5, 5))
        Pa[:3, :3] = self.P
        Pa[3:, 3:] = self.V
        t = unscented_transform(lambda X: move_points(X, fwd, ang), np.concatenate([self.x, [0.0, 0.0]]), Pa,
                                *self._sigma, angles_out=(2,))
        self.x, self.P = t.mean, t.cov

    def _associate(self, ids: np.ndarray, ranges: np.ndarray, bearings: np.ndarray) -> np.ndarray:
        """Index into the true map of each reading, or -1."""
        idx = np.array([self._index.get(int(i), -1) for i in ids], dtype=np.int64)
        hidden = np.flatnonzero(ids < 0)
        if hidden.size == 0 or self._map_xy.shape[0] == 0:
            return idx
        cand = in_reach(self.x, self._map_xy, ranges[hidden], self.prefilter_margin)
        cand = np.setdiff1d(cand, idx[idx >= 0])  # a landmark already seen by id is not available
        if cand.size == 0:
            return idx
        t = unscented_transform(lambda X: observe_map(X, self._map_xy[cand]), self.x, self.P, *self._sigma,
                                angles_out=np.arange(1, 2 * cand.size, 2))
        zhat = t.mean.reshape(-1, 2)
        k = np.arange(cand.size)
        S = t.cov.reshape(cand.size, 2, cand.size, 2)[k, :, k, :] + self.W  # per-candidate 2x2 blocks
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
        use = self._screen(use, idx, ranges, bearings)
        m = use.size
        if m == 0:
            return
        xy = self._map_xy[idx[use]]
        z = np.stack([ranges[use], bearings[use]], axis=1).ravel()
        marginal_update(self.x, self.P, np.arange(3), lambda X: observe_map(X, xy), z, np.kron(np.eye(m), self.W),
                        *self._sigma, angles_z=np.arange(1, 2 * m, 2), angles_x=(2,), iterations=self.iterations)

    def _screen(self, use: np.ndarray, idx: np.ndarray, ranges: np.ndarray, bearings: np.ndarray) -> np.ndarray:
        """The readings ``use`` that pass the outlier gate (:mod:`~lmsim_zenoh.filters.gating`), with the
        unscented predicted readings; a re-admitted one first inflates P to fit it."""
        if not np.isfinite(self.outliers.gate):
            return use
        m = use.size
        t = unscented_transform(lambda X: observe_map(X, self._map_xy[idx[use]]), self.x, self.P, *self._sigma,
                                angles_out=np.arange(1, 2 * m, 2))
        k = np.arange(m)
        Sx = t.cov.reshape(m, 2, m, 2)[k, :, k, :]
        nu = np.stack([ranges[use], bearings[use]], axis=1) - t.mean.reshape(m, 2)
        nu[:, 1] = wrap_angle(nu[:, 1])
        ok, back = self.outliers.screen(self._map_ids[idx[use]], mahalanobis2(nu, Sx + self.W))
        if back.any():  # a lost filter: widen P until the re-admitted sightings fit the gate
            self.P = self.P * max(inflation(nu[j], Sx[j] + self.W, Sx[j], self.outliers.gate)
                                  for j in np.flatnonzero(back))
        return use[ok]

    def estimate(self) -> Estimate:
        return Estimate(self.x.copy(), self.P.copy(), *empty_landmarks(), stats=self.outliers.stats())
