"""Noise of a recorded run estimated from its ground truth: the four sigmas of :class:`NoiseProfile`.

Odometry (``sigma_fwd``, ``sigma_ang``, per step): the commands are dead-reckoned over windows of
about ``window_s`` seconds, each from the true pose at the window's start, and compared with the true
pose at its end (in the frame of the start pose: the along-track and heading errors). The errors of
real odometry are correlated over seconds, so per-step differences would say several times too little;
over a window of m moving steps an uncorrelated per-step sigma would grow as sqrt(m), so each window's
error is divided by sqrt(m) and the sigma is the robust spread about zero (1.4826 x the median
absolute value: a drift common to all windows counts, since the filters cannot remove it either).
Windows in which the robot stood still most of the time are left out: a stop has no process noise.

Sensor (``sigma_range``, ``sigma_bearing``): the residual of every landmark sighting against the
range and bearing from the true pose at its step's end (the pose the filters pair it with, so the
step's timing is part of the noise they meet), robust spread 1.4826 x MAD about the median; outliers
(misreadings far beyond 5 sigma) do not move it. The medians are reported as ``*_bias``.

Pure numpy, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from lmsim_zenoh.core.config import SIGMA_MAX, NoiseProfile
from lmsim_zenoh.core.geometry import wrap_angle
from lmsim_zenoh.core.mrclam import MrclamRun

MAD_SCALE = 1.4826  # a Gaussian's sigma per median absolute deviation
SIGMA_FLOOR = 1e-6  # a sigma is positive (NoiseProfile.check): a perfect log gets this


@dataclass(frozen=True)
class NoiseEstimate:
    sigma_fwd: float  # m per step
    sigma_ang: float  # rad per step
    sigma_range: float  # m
    sigma_bearing: float  # rad
    range_bias: float  # median residual, m
    bearing_bias: float  # rad
    window_steps: int
    windows: int  # odometry windows used
    sightings: int  # landmark sightings used

    def profile(self) -> NoiseProfile:
        return NoiseProfile(self.sigma_fwd, self.sigma_ang, self.sigma_range, self.sigma_bearing)

    def as_dict(self) -> dict[str, float | int]:
        return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in asdict(self).items()}


def _sigma(x: np.ndarray, about_median: bool) -> float:
    if x.size == 0:
        return math.nan
    c = float(np.median(x)) if about_median else 0.0
    return MAD_SCALE * float(np.median(np.abs(x - c)))


def _bounded(s: float) -> float:
    return float(min(max(s, SIGMA_FLOOR), SIGMA_MAX)) if math.isfinite(s) else math.nan


def odometry_errors(run: MrclamRun, window: int, steps: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-window (along-track, heading) errors of the dead-reckoned commands, each divided by sqrt(moving
    steps); windows with fewer than half their steps moving are left out."""
    n = run.steps if steps is None else min(steps, run.steps)
    k = n // window
    if k == 0:
        return np.zeros(0), np.zeros(0)
    starts = np.arange(k) * window
    start_pose = np.vstack([run.init_pose, run.truth[:-1]])[starts]  # truth at the end of the previous step
    d = run.cmd[: k * window, 0].reshape(k, window) * run.dt
    a = run.cmd[: k * window, 1].reshape(k, window) * run.dt
    x, y, th = start_pose[:, 0].copy(), start_pose[:, 1].copy(), start_pose[:, 2].copy()
    for j in range(window):  # the motion model of lmsim_zenoh.core.motion.move, all windows at once
        x += d[:, j] * np.cos(th)
        y += d[:, j] * np.sin(th)
        th += a[:, j]
    end = run.truth[starts + window - 1]
    c, s = np.cos(start_pose[:, 2]), np.sin(start_pose[:, 2])
    along = c * (end[:, 0] - x) + s * (end[:, 1] - y)
    heading = wrap_angle(end[:, 2] - th)
    moving = np.count_nonzero((d != 0.0) | (a != 0.0), axis=1)
    keep = moving >= max(1, window // 2)
    root = np.sqrt(moving[keep])
    return along[keep] / root, heading[keep] / root


def sensor_residuals(run: MrclamRun, steps: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(range, bearing) residuals of every landmark sighting against the true pose at its step's end."""
    n = run.steps if steps is None else min(steps, run.steps)
    rows = [(k, s) for k, s in enumerate(run.sightings[:n]) if s.shape[0]]
    if not rows:
        return np.zeros(0), np.zeros(0)
    step = np.concatenate([np.full(s.shape[0], k) for k, s in rows])
    z = np.vstack([s for _, s in rows])
    index = {int(i): j for j, i in enumerate(run.landmark_ids.tolist())}
    lm = run.landmark_xy[[index[int(i)] for i in z[:, 0].tolist()]]
    pose = run.truth[step]
    dx, dy = lm[:, 0] - pose[:, 0], lm[:, 1] - pose[:, 1]
    return z[:, 1] - np.hypot(dx, dy), wrap_angle(z[:, 2] - (np.arctan2(dy, dx) - pose[:, 2]))


def calibrate(run: MrclamRun, window_s: float = 1.0, steps: int | None = None) -> NoiseEstimate:
    """The four sigmas of ``run`` (its first ``steps`` steps) from its ground truth (see the module docstring).
    A sigma with no data to estimate it from (no moving window, no sighting) is NaN."""
    window = max(1, int(round(window_s / run.dt)))
    along, heading = odometry_errors(run, window, steps)
    dr, db = sensor_residuals(run, steps)
    return NoiseEstimate(
        sigma_fwd=_bounded(_sigma(along, about_median=False)), sigma_ang=_bounded(_sigma(heading, about_median=False)),
        sigma_range=_bounded(_sigma(dr, about_median=True)), sigma_bearing=_bounded(_sigma(db, about_median=True)),
        range_bias=float(np.median(dr)) if dr.size else math.nan,
        bearing_bias=float(np.median(db)) if db.size else math.nan,
        window_steps=window, windows=int(along.size), sightings=int(dr.size))
