"""Vehicle motion model: unicycle odometry, one command per step.

A command u = (d, dtheta) moves the vehicle ``d`` metres along its current
heading, then turns it by ``dtheta``:

    x' = x + d cos(theta)
    y' = y + d sin(theta)
    theta' = wrap(theta + dtheta)

The simulator clips each command to the constraints, then adds Gaussian
process noise v ~ N(0, diag(sigma_fwd^2, sigma_ang^2)) to obtain the true motion.
A *stop* (fwd = 0 and ang = 0 after clipping) is the exception: a vehicle told
to stand still stays where it is, with no noise (see :func:`is_stop`), so the
filters skip their prediction for it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lmsim_zenoh.geometry import wrap


@dataclass(frozen=True)
class Constraints:
    """Per-step command limits: fwd in [0, d_max], ang in [-th_max, th_max]."""

    d_max: float = 0.1
    th_max: float = 0.0546

    def check(self) -> None:
        """Raise ValueError unless 0 <= d_max <= 1000 m and 0 <= th_max <= pi."""
        if not 0 <= self.d_max <= 1e3:
            raise ValueError(f"d_max must be in [0, 1000] m per step, got {self.d_max!r}")
        if not 0 <= self.th_max <= np.pi:
            raise ValueError(f"th_max must be in [0, pi] rad per step, got {self.th_max!r}")

    def clip(self, fwd: float, ang: float) -> tuple[float, float]:
        return (float(min(max(fwd, 0.0), self.d_max)), float(min(max(ang, -self.th_max), self.th_max)))


def is_stop(fwd: float, ang: float) -> bool:
    """True for the (clipped) command (0, 0): the vehicle stands still and no process noise applies."""
    return fwd == 0.0 and ang == 0.0


def move(pose: np.ndarray, fwd: float, ang: float) -> np.ndarray:
    """Apply one odometry step to ``pose`` = [x, y, theta]; returns a new array."""
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    return np.array([x + fwd * np.cos(th), y + fwd * np.sin(th), wrap(th + ang)])


def jacobians(pose: np.ndarray, fwd: float) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of :func:`move` w.r.t. the pose (F, 3x3) and the command (G, 3x2)."""
    th = float(pose[2])
    c, s = np.cos(th), np.sin(th)
    F = np.array([[1.0, 0.0, -fwd * s], [0.0, 1.0, fwd * c], [0.0, 0.0, 1.0]])
    G = np.array([[c, 0.0], [s, 0.0], [0.0, 1.0]])
    return F, G


def propagate(pose: np.ndarray, P: np.ndarray, fwd: float, ang: float, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """EKF prediction of a pose and its 3x3 covariance: x' = move(x, u), P' = F P F^T + G V G^T.

    A stop (:func:`is_stop`) returns them unchanged: the vehicle stood still, without noise.
    """
    if is_stop(fwd, ang):
        return pose, P
    F, G = jacobians(pose, fwd)
    P = F @ P @ F.T + G @ V @ G.T
    return move(pose, fwd, ang), 0.5 * (P + P.T)
