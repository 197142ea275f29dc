"""Noise of a recorded run estimated from its ground truth: the four sigmas of :class:`NoiseProfile`, as the
filters use them (a discrete random walk of the commands, white Gaussian readings with outliers gated).

Odometry (``sigma_fwd``, ``sigma_ang``, per step): the filters' model is a random walk, the per-step errors
independent, so the variance of the error of m dead-reckoned moving steps is m sigma^2. The commands are
dead-reckoned over windows of ``window_s`` seconds (default 5 s), each from the true pose at the window's start,
and compared with the true pose at its end (in the frame of the start pose: the along-track and heading errors);
the windows start every ``stride_s`` seconds (overlapping: more windows, the same expectation), and

    sigma^2 = sum of the windows' squared errors / sum of their moving steps

(the variance of the window increments per step, about zero: a drift common to all windows counts, since the
filters cannot remove it either; the filters do not gate odometry, so no robust estimator either). Real odometry's
errors are correlated over seconds, so this per-step variance grows with the window until the window is longer
than the correlation; from there on the random-walk model holds and the estimate levels off (Dataset 6: from
about 5 s, docs/datasets.md). Windows in which the robot stood still most of the time are left out: a stop has
no process noise.

Sensor (``sigma_range``, ``sigma_bearing``): the residual of every landmark sighting against the range and
bearing from the true pose at its step's end (the pose the filters pair it with, so the step's timing is part of
the noise they meet). The filters use a reading when its squared Mahalanobis distance is inside the outlier gate
(chi-square 2 DOF, default 25: ``lmsim_zenoh.filters.gating.OUTLIER_GATE``), so the inliers are the residuals
inside that gate of the sigmas themselves, found as a fixed point: from the robust 1.4826 x MAD start, the
residuals with (dr/sr)^2 + (db/sb)^2 <= gate give the next (sr, sb) as their RMS (about zero: a bias is an error
the filters do not model), until they move by less than 1e-4 relative (``range_white``, ``bearing_white``;
``inliers`` is the fraction inside). The filters also take successive readings as independent, and a camera's
readings of one landmark are not: the same error recurs over seconds. So, as for the odometry, the sigma is the
one that gives the sums of the errors over a window the variance they have: the inliers are grouped by landmark
and by window of ``window_s``, and sigma^2 = sum of the groups' squared error sums / number of readings (equal to
the RMS for white readings, sqrt(n) times it for n readings with one error). The medians are reported as
``*_bias``.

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
GATE = 25.0  # the filters' default outlier gate (chi-square, 2 DOF; filters.gating.OUTLIER_GATE, a layer above)
WINDOW_S = 5.0  # odometry window (s): on Dataset 6 the per-step variance levels off from here (docs/datasets.md)
STRIDE_S = 1.0  # a window starts every second
FIXED_POINT_TOL = 1e-4  # relative change of the gated sigmas at which the iteration stops
FIXED_POINT_MAX = 50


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
    inliers: float = math.nan  # fraction of the sightings inside the gate
    range_white: float = math.nan  # the gated RMS of single readings (m), before the window's correlation
    bearing_white: float = math.nan  # rad

    def profile(self) -> NoiseProfile:
        return NoiseProfile(self.sigma_fwd, self.sigma_ang, self.sigma_range, self.sigma_bearing)

    def as_dict(self) -> dict[str, float | int]:
        return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in asdict(self).items()}


def _mad(x: np.ndarray) -> float:
    return MAD_SCALE * float(np.median(np.abs(x - np.median(x)))) if x.size else math.nan


def _per_step(e: np.ndarray, m: np.ndarray) -> float:
    """sqrt(sum e^2 / sum m): the per-step sigma of a random walk whose m-step increments are e."""
    return math.sqrt(float(np.sum(e * e)) / float(np.sum(m))) if e.size else math.nan


def _bounded(s: float) -> float:
    return float(min(max(s, SIGMA_FLOOR), SIGMA_MAX)) if math.isfinite(s) else math.nan


def odometry_errors(run: MrclamRun, window: int, steps: int | None = None,
                    stride: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-window (along-track error, heading error, moving steps) of the dead-reckoned commands, windows of
    ``window`` steps starting every ``stride`` (default ``window``: disjoint); windows with fewer than half their
    steps moving are left out."""
    n = run.steps if steps is None else min(steps, run.steps)
    stride = window if stride is None else max(1, stride)
    if n < window:
        return np.zeros(0), np.zeros(0), np.zeros(0, dtype=np.int64)
    starts = np.arange(0, n - window + 1, stride)
    start_pose = np.vstack([run.init_pose, run.truth[:-1]])[starts]  # truth at the end of the previous step
    idx = starts[:, None] + np.arange(window)
    d = run.cmd[idx, 0] * run.dt
    a = run.cmd[idx, 1] * run.dt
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
    return along[keep], heading[keep], moving[keep]


def _sightings(run: MrclamRun, steps: int | None) -> tuple[np.ndarray, np.ndarray]:
    """(step of each landmark sighting, its rows subject/range/bearing) over the first ``steps`` steps."""
    n = run.steps if steps is None else min(steps, run.steps)
    rows = [(k, s) for k, s in enumerate(run.sightings[:n]) if s.shape[0]]
    if not rows:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3))
    return np.concatenate([np.full(s.shape[0], k) for k, s in rows]), np.vstack([s for _, s in rows])


def sensor_residuals(run: MrclamRun, steps: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(range, bearing) residuals of every landmark sighting against the true pose at its step's end."""
    step, z = _sightings(run, steps)
    if not step.size:
        return np.zeros(0), np.zeros(0)
    index = {int(i): j for j, i in enumerate(run.landmark_ids.tolist())}
    lm = run.landmark_xy[[index[int(i)] for i in z[:, 0].tolist()]]
    pose = run.truth[step]
    dx, dy = lm[:, 0] - pose[:, 0], lm[:, 1] - pose[:, 1]
    return z[:, 1] - np.hypot(dx, dy), wrap_angle(z[:, 2] - (np.arctan2(dy, dx) - pose[:, 2]))


def windowed_sigma(e: np.ndarray, step: np.ndarray, subject: np.ndarray, window: int) -> float:
    """sqrt(sum over (landmark, window) groups of (sum e)^2 / number of readings): the per-reading sigma that,
    taken as white, gives each group's summed error the variance it has (the readings' errors are correlated)."""
    if e.size == 0:
        return math.nan
    _, group = np.unique(np.stack([subject.astype(np.int64), step // window]), axis=1, return_inverse=True)
    sums = np.bincount(group.ravel(), weights=e)
    return math.sqrt(float(np.sum(sums * sums)) / e.size)


def gated_sigmas(dr: np.ndarray, db: np.ndarray, gate: float = GATE) -> tuple[float, float, float]:
    """(sigma_range, sigma_bearing, inlier fraction): the RMS about zero of the residuals inside the chi-square
    ``gate`` of those sigmas (the module docstring's fixed point). NaN without residuals."""
    if dr.size == 0:
        return math.nan, math.nan, math.nan
    sr, sb = max(_mad(dr), SIGMA_FLOOR), max(_mad(db), SIGMA_FLOOR)
    inside = np.ones(dr.shape, dtype=bool)
    for _ in range(FIXED_POINT_MAX):
        inside = (dr / sr) ** 2 + (db / sb) ** 2 <= gate
        if not inside.any():
            break
        nr = max(math.sqrt(float(np.mean(dr[inside] ** 2))), SIGMA_FLOOR)
        nb = max(math.sqrt(float(np.mean(db[inside] ** 2))), SIGMA_FLOOR)
        done = abs(nr - sr) <= FIXED_POINT_TOL * sr and abs(nb - sb) <= FIXED_POINT_TOL * sb
        sr, sb = nr, nb
        if done:
            break
    return sr, sb, float(np.count_nonzero(inside)) / dr.size


def calibrate(run: MrclamRun, window_s: float = WINDOW_S, steps: int | None = None, gate: float = GATE,
              stride_s: float = STRIDE_S) -> NoiseEstimate:
    """The four sigmas of ``run`` (its first ``steps`` steps) from its ground truth (see the module docstring).
    A sigma with no data to estimate it from (no moving window, no sighting) is NaN."""
    window = max(1, int(round(window_s / run.dt)))
    stride = max(1, min(window, int(round(stride_s / run.dt))))
    along, heading, moving = odometry_errors(run, window, steps, stride)
    dr, db = sensor_residuals(run, steps)
    sr, sb, inliers = gated_sigmas(dr, db, gate)
    white = (sr, sb)
    if dr.size:
        step, z = _sightings(run, steps)
        inside = (dr / sr) ** 2 + (db / sb) ** 2 <= gate
        sr = windowed_sigma(dr[inside], step[inside], z[inside, 0], window)
        sb = windowed_sigma(db[inside], step[inside], z[inside, 0], window)
    return NoiseEstimate(
        sigma_fwd=_bounded(_per_step(along, moving)), sigma_ang=_bounded(_per_step(heading, moving)),
        sigma_range=_bounded(sr), sigma_bearing=_bounded(sb),
        range_bias=float(np.median(dr)) if dr.size else math.nan,
        bearing_bias=float(np.median(db)) if db.size else math.nan,
        window_steps=window, windows=int(along.size), sightings=int(dr.size), inliers=inliers,
        range_white=white[0], bearing_white=white[1])
