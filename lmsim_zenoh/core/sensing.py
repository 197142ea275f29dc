"""Range-bearing landmark sensor.

For a landmark at (lx, ly) seen from pose (x, y, theta):

    r    = sqrt((lx - x)^2 + (ly - y)^2)
    beta = wrap(atan2(ly - y, lx - x) - theta)

A landmark is detected when r <= range_max and fov_min < beta < fov_max
(strict: a landmark exactly on the edge of the field of view is not seen).
Noise w ~ N(0, diag(sigma_range^2, sigma_bearing^2)) is added to the reading.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lmsim_zenoh.core.geometry import MAX_COORD, wrap_angle


@dataclass(frozen=True)
class SensorLimits:
    range_max: float = 3.0
    fov_min: float = -1.57
    fov_max: float = 1.57

    def check(self) -> None:
        """Raise ValueError unless 0 <= range_max <= MAX_COORD and -pi <= fov_min < fov_max <= pi."""
        if not 0 <= self.range_max <= MAX_COORD:
            raise ValueError(f"range_max must be in [0, {MAX_COORD:g}] m, got {self.range_max!r}")
        if not -np.pi <= self.fov_min < self.fov_max <= np.pi:
            raise ValueError(f"need -pi <= fov_min < fov_max <= pi, got [{self.fov_min!r}, {self.fov_max!r}]")


def range_bearing(pose: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact range and bearing from ``pose`` to each row of ``xy`` (n x 2)."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    dx = xy[:, 0] - pose[0]
    dy = xy[:, 1] - pose[1]
    return np.hypot(dx, dy), wrap_angle(np.arctan2(dy, dx) - pose[2])


def range_bearing_many(poses: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`range_bearing` from each row of ``poses`` (k x 3) at once: ranges and bearings (k, n), the same
    floating-point operations elementwise."""
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    dx = xy[None, :, 0] - poses[:, 0:1]
    dy = xy[None, :, 1] - poses[:, 1:2]
    return np.hypot(dx, dy), wrap_angle(np.arctan2(dy, dx) - poses[:, 2:3])


def visible(ranges: np.ndarray, bearings: np.ndarray, limits: SensorLimits) -> np.ndarray:
    """Boolean mask of the readings inside range and strictly inside the field of view."""
    return (ranges <= limits.range_max) & (bearings > limits.fov_min) & (bearings < limits.fov_max)


def observation_jacobians(pose: np.ndarray, lm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predicted (r, beta) of one landmark and the Jacobians w.r.t. the pose (2x3) and landmark (2x2)."""
    dx = float(lm[0] - pose[0])
    dy = float(lm[1] - pose[1])
    q = dx * dx + dy * dy
    r = np.sqrt(q)
    z = np.array([r, float(wrap_angle(np.arctan2(dy, dx) - pose[2]))])
    Hl = np.array([[dx / r, dy / r], [-dy / q, dx / q]])
    Hx = np.array([[-dx / r, -dy / r, 0.0], [dy / q, -dx / q, -1.0]])
    return z, Hx, Hl


def observation_jacobians_many(pose: np.ndarray, lms: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`observation_jacobians` of each row of ``lms`` (m x 2) at once: zhat (m, 2), Hx (m, 2, 3),
    Hl (m, 2, 2), the same floating-point operations elementwise (the filters' per-step cost was mostly
    numpy's per-call overhead of the one-landmark version)."""
    lms = np.asarray(lms, dtype=float).reshape(-1, 2)
    dx = lms[:, 0] - pose[0]
    dy = lms[:, 1] - pose[1]
    q = dx * dx + dy * dy
    r = np.sqrt(q)
    m = dx.size
    z = np.empty((m, 2))
    z[:, 0] = r
    z[:, 1] = wrap_angle(np.arctan2(dy, dx) - pose[2])
    Hl = np.empty((m, 2, 2))
    Hl[:, 0, 0], Hl[:, 0, 1], Hl[:, 1, 0], Hl[:, 1, 1] = dx / r, dy / r, -dy / q, dx / q
    Hx = np.empty((m, 2, 3))
    Hx[:, 0, 0], Hx[:, 0, 1], Hx[:, 0, 2] = -dx / r, -dy / r, 0.0
    Hx[:, 1, 0], Hx[:, 1, 1], Hx[:, 1, 2] = dy / q, -dx / q, -1.0
    return z, Hx, Hl


def inverse(pose: np.ndarray, r: float, beta: float) -> np.ndarray:
    """Landmark position from a range-bearing reading (the insertion function)."""
    a = pose[2] + beta
    return np.array([pose[0] + r * np.cos(a), pose[1] + r * np.sin(a)])


def inverse_jacobians(pose: np.ndarray, r: float, beta: float) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of :func:`inverse` w.r.t. the pose (2x3) and the reading (2x2)."""
    a = pose[2] + beta
    c, s = np.cos(a), np.sin(a)
    Gx = np.array([[1.0, 0.0, -r * s], [0.0, 1.0, r * c]])
    Gz = np.array([[c, -r * s], [s, r * c]])
    return Gx, Gz
