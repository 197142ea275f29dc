"""The simulated world and vehicle: one noisy step per command, then noisy measurements."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from lmsim_zenoh.core.config import SimConfig
from lmsim_zenoh.core.geometry import wrap_angle
from lmsim_zenoh.core.motion import is_stop, move
from lmsim_zenoh.core.sensing import range_bearing, visible
from lmsim_zenoh.core.world import LandmarkMap, demo_map, grid_map, load_csv, random_map


def build_world(cfg: SimConfig, rng: np.random.Generator) -> LandmarkMap:
    w = cfg.world
    if w.kind == "random":
        return random_map(rng, w.num_landmarks, w.bound, w.min_sep)
    if w.kind == "grid":
        return grid_map(w.bound, w.grid_step)
    if w.kind == "demo":
        return demo_map()
    if w.kind == "csv":
        if not w.csv:
            raise ValueError("world kind 'csv' needs a csv file")
        return load_csv(w.csv)
    raise ValueError(f"unknown world kind {w.kind!r} (random | grid | demo | csv)")


@dataclass(frozen=True)
class StepResult:
    step: int
    t: float
    cmd: tuple[float, float]  # executed command: clipped, noise-free (the filter's odometry)
    pose: np.ndarray  # true pose after the step
    ids: np.ndarray
    ranges: np.ndarray
    bearings: np.ndarray
    collided: bool


class Simulator:
    """Owns the true state. ``step(fwd, ang)`` advances one step; all randomness comes from one Generator.

    The map is drawn first from the generator, then each step draws the process
    noise (2 normals) and the measurement noise (2 normals per detection), so the
    same seed and commands give bit-identical truth and measurements. A stop
    command leaves the pose as it is (no process noise; see motion.is_stop).
    """

    def __init__(self, cfg: SimConfig, landmarks: LandmarkMap | None = None,
                 occupied: Callable[[float, float], bool] | None = None) -> None:
        self.cfg = cfg
        self.rng = np.random.default_rng(cfg.seed)
        self.landmarks = landmarks if landmarks is not None else build_world(cfg, self.rng)
        self.pose = np.array(cfg.init_pose, dtype=float)
        self.pose[2] = float(wrap_angle(self.pose[2]))
        self.step_count = 0
        self.collisions = 0
        self._occupied = occupied
        n = cfg.noise  # the noise scales as arrays once (a tuple would be converted every step)
        self._sigma_motion = np.array([n.sigma_fwd, n.sigma_ang], dtype=float)
        self._sigma_sensor = np.array([n.sigma_range, n.sigma_bearing], dtype=float)

    def step(self, fwd: float, ang: float) -> StepResult:
        c, s = self.cfg.constraints, self.cfg.sensor
        cf, ca = c.clip(fwd, ang)
        v = self.rng.normal(0.0, 1.0, size=2) * self._sigma_motion  # drawn always: same stream
        if not is_stop(cf, ca):
            self.pose = move(self.pose, cf + v[0], ca + v[1])
        self.step_count += 1
        collided = bool(self._occupied is not None and self._occupied(self.pose[0], self.pose[1]))
        self.collisions += collided
        r, b = range_bearing(self.pose, self.landmarks.xy)
        mask = visible(r, b, s)
        k = int(np.count_nonzero(mask))
        w = self.rng.normal(0.0, 1.0, size=(k, 2)) * self._sigma_sensor
        ranges = np.abs(r[mask] + w[:, 0])  # a range can't be negative
        bearings = wrap_angle(b[mask] + w[:, 1])
        ids = self.landmarks.ids[mask] if not self.cfg.hide_ids else np.full(k, -1, dtype=np.int64)
        return StepResult(self.step_count, self.step_count * self.cfg.dt, (cf, ca), self.pose.copy(),
                          ids, ranges, bearings, collided)
