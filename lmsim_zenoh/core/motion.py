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

import math
from dataclasses import dataclass

import numpy as np

from lmsim_zenoh.core.geometry import wrap


@dataclass(frozen=True)
class Constraints:
    """Per-step command limits: fwd in [d_min, d_max], ang in [-th_max, th_max].

    ``d_min`` is 0 for the simulated vehicle (it never reverses); a recorded robot that does (a dataset
    source, :mod:`lmsim_zenoh.core.mrclam`) announces a negative one."""

    d_max: float = 0.1
    th_max: float = 0.0546
    d_min: float = 0.0

    def check(self) -> None:
        """Raise ValueError unless 0 <= d_max <= 1000 m, -1000 m <= d_min <= 0 and 0 <= th_max <= pi."""
        if not 0 <= self.d_max <= 1e3:
            raise ValueError(f"d_max must be in [0, 1000] m per step, got {self.d_max!r}")
        if not -1e3 <= self.d_min <= 0:
            raise ValueError(f"d_min must be in [-1000, 0] m per step, got {self.d_min!r}")
        if not 0 <= self.th_max <= np.pi:
            raise ValueError(f"th_max must be in [0, pi] rad per step, got {self.th_max!r}")

    def clip(self, fwd: float, ang: float) -> tuple[float, float]:
        return (float(min(max(fwd, self.d_min), self.d_max)), float(min(max(ang, -self.th_max), self.th_max)))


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


def pose_cov_step(P: np.ndarray, V: np.ndarray, fwd: float, c: float, s: float) -> np.ndarray:
    """F P F^T + G V G^T, symmetrised, for the 3x3 pose covariance P and the heading's (cos, sin) = (c, s).

    F = [[1, 0, -fwd s], [0, 1, fwd c], [0, 0, 1]] and G = [[c, 0], [s, 0], [0, 1]] (:func:`jacobians`):
    :func:`phi_cov_step` with F's off-diagonals.
    """
    return phi_cov_step(P, V, -fwd * s, fwd * c, c, s)


def phi_cov_step(P: np.ndarray, V: np.ndarray, a: float, b: float, c: float, s: float) -> np.ndarray:
    """Phi P Phi^T + G V G^T, symmetrised, Phi = [[1, 0, a], [0, 1, b], [0, 0, 1]], G = [[c, 0], [s, 0], [0, 1]]
    (the EKF's F, or the observability-constrained EKF's Phi, whose off-diagonals differ).

    Multiplied out in Python floats: for 3x3 matrices numpy's per-call cost was the whole cost of a
    prediction (the dead-reckoning filter's predict took 15 us, 6 us with this, in one benchmark run).
    """
    (p00, p01, p02), (p10, p11, p12), (p20, p21, p22) = np.asarray(P, dtype=float).reshape(3, 3).tolist()
    v00, v01, v10, v11 = np.asarray(V, dtype=float).reshape(4).tolist()
    q00, q01, q02 = p00 + a * p20, p01 + a * p21, p02 + a * p22  # Phi P
    q10, q11, q12 = p10 + b * p20, p11 + b * p21, p12 + b * p22
    r00, r01, r02 = q00 + a * q02 + c * c * v00, q01 + b * q02 + c * s * v00, q02 + c * v01  # (Phi P) Phi^T + G V G^T
    r10, r11, r12 = q10 + a * q12 + s * c * v00, q11 + b * q12 + s * s * v00, q12 + s * v01
    r20, r21, r22 = p20 + a * p22 + c * v10, p21 + b * p22 + s * v10, p22 + v11
    o01, o02, o12 = 0.5 * (r01 + r10), 0.5 * (r02 + r20), 0.5 * (r12 + r21)
    return np.array([[r00, o01, o02], [o01, r11, o12], [o02, o12, r22]])


def propagate(pose: np.ndarray, P: np.ndarray, fwd: float, ang: float, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """EKF prediction of a pose and its 3x3 covariance: x' = move(x, u), P' = F P F^T + G V G^T.

    A stop (:func:`is_stop`) returns them unchanged: the vehicle stood still, without noise.
    """
    if is_stop(fwd, ang):
        return pose, P
    x, y, th = np.asarray(pose, dtype=float).reshape(3).tolist()
    c, s = math.cos(th), math.sin(th)
    return np.array([x + fwd * c, y + fwd * s, wrap(th + ang)]), pose_cov_step(P, V, fwd, c, s)
