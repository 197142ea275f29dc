"""Naive dead reckoning: integrate the commands, ignore the detections.

    x' = move(x, u),  P' = F P F^T + G V G^T   (F, G = motion.jacobians)

The covariance grows without bound, so NEES stays meaningful; no landmarks
are estimated. This is the baseline every comparison shows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from lmsim_zenoh.core import motion
from lmsim_zenoh.core.geometry import wrap
from lmsim_zenoh.filters.base import Estimate, Filter, as_readings, empty_landmarks


class Naive(Filter):
    """Dead reckoning from the executed commands (pose only)."""

    name = "naive"

    @dataclass(frozen=True)
    class Options:
        """No options."""

    def __init__(self, init_pose, V, W, options: Naive.Options | None = None, *, P0=None, **given: Any) -> None:
        super().__init__(init_pose, V, W, options, **given)
        self.x = self.init_pose.copy()
        self.x[2] = wrap(self.x[2])
        self.P = np.zeros((3, 3)) if P0 is None else np.array(P0, dtype=float).reshape(3, 3)

    def predict(self, fwd: float, ang: float) -> None:
        self.x, self.P = motion.propagate(self.x, self.P, fwd, ang, self.V)

    def update(self, ids: np.ndarray, ranges: np.ndarray, bearings: np.ndarray) -> None:
        """Detections are ignored (but must be well-formed, as for every filter)."""
        as_readings(ids, ranges, bearings)

    def estimate(self) -> Estimate:
        return Estimate(self.x.copy(), self.P.copy(), *empty_landmarks())
