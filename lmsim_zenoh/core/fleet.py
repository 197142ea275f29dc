"""One world, N robots: every robot steps, senses the landmarks and sights the other robots, deterministically.

A fleet is the landmark map of a :class:`~lmsim_zenoh.core.config.SimConfig` plus a table of robots
(:class:`RobotSpec`: start pose, constraints, noise, sensor), stepped together: ``step(cmds)`` moves every
robot with its own command, then each robot reads the landmarks (exactly as the single-robot
:class:`~lmsim_zenoh.core.simulator.Simulator` does) and the other robots inside its own sensor limits.

Random streams, so that a robot's results depend on the seed and its id, never on how many robots
there are or how they are split over processes:

* robot 0's stream is ``default_rng(seed)``, the map drawn from it first: robot 0 of any fleet gives
  the single-robot simulator's truth and landmark readings bit for bit (same seed, same commands);
* robot k > 0 draws its motion and landmark noise from ``SeedSequence(seed, spawn_key=(k,))``;
* every robot's robot-sighting noise comes from its own stream, ``spawn_key=(k, 1)``, so
  that sighting another robot never shifts its landmark noise (robot 0 of a fleet of five reads the
  landmarks as robot 0 alone does).

A robot sighting is (id, range, bearing) of another robot's centre, with that robot's sensor noise
(range and bearing sigmas), seen when inside range_max and strictly inside the field of view.

Pure numpy, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from lmsim_zenoh.core.config import NOISE_PROFILES, ConfigError, NoiseProfile, SimConfig
from lmsim_zenoh.core.geometry import MAX_COORD, wrap_angle
from lmsim_zenoh.core.motion import Constraints, move
from lmsim_zenoh.core.sensing import SensorLimits, range_bearing, range_bearing_many, visible
from lmsim_zenoh.core.simulator import Simulator, StepResult
from lmsim_zenoh.core.tour import Tour, TourConfig
from lmsim_zenoh.core.world import LandmarkMap

MAX_ROBOTS = 1024
SPACING = 1.0  # m: robots of a fleet given by count start side by side, this far apart, left of robot 0
SIGHTING_STREAM = 1  # the second word of a robot's sighting stream's spawn key (its motion stream has one)
TOUR_STREAM = 2  # ... and of its tour's stream (the noisy copy of the map it plans on)


@dataclass(frozen=True)
class RobotSpec:
    """One robot of a fleet: its id (its index in the fleet), start pose, command limits, noise and sensor, and
    its tour's settings (None: the fleet's, see :func:`robot_tours`)."""

    id: int
    init_pose: tuple[float, float, float]
    constraints: Constraints
    noise: NoiseProfile
    sensor: SensorLimits
    tour: TourConfig | None = None


def robot_stream(seed: int, robot: int, stream: int | None = None) -> np.random.Generator:
    """The random stream of ``robot`` (see the module docstring); robot 0's motion stream is ``default_rng(seed)``."""
    # A spawn key, not more entropy words: SeedSequence([seed, k]) would be the stream of another seed (one
    # above 2**32) and SeedSequence([seed, 0]) is SeedSequence(seed).
    if stream is None:
        return np.random.default_rng(seed if robot == 0 else np.random.SeedSequence(seed, spawn_key=(robot,)))
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(robot, stream)))


def _pose(v: Any, where: str) -> tuple[float, float, float]:
    if (not isinstance(v, list | tuple) or len(v) != 3
            or not all(isinstance(c, int | float) and not isinstance(c, bool) for c in v)):
        raise ConfigError(f"{where}: init_pose must be [x, y, yaw]")
    x, y, yaw = (float(c) for c in v)
    if not all(math.isfinite(c) for c in (x, y, yaw)) or max(abs(x), abs(y)) > MAX_COORD:
        raise ConfigError(f"{where}: init_pose must be finite, within +-{MAX_COORD:g} m, got {list(v)}")
    return x, y, yaw


def _section(cls, base, v: Any, where: str):
    """``base`` with the keys of table ``v`` replaced (numbers only), checked by the class's own ``check``."""
    if not isinstance(v, Mapping):
        raise ConfigError(f"{where}: expected a table of numbers, got {v!r}")
    names = {f.name for f in fields(cls)}
    unknown = set(v) - names
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
    bad = [k for k, x in v.items() if not isinstance(x, int | float) or isinstance(x, bool)]
    if bad:
        raise ConfigError(f"{where}: {', '.join(sorted(bad))} must be numbers")
    out = replace(base, **{k: float(x) for k, x in v.items()})
    try:
        out.check()
    except ValueError as e:
        raise ConfigError(f"{where}: {e}") from None
    return out


def _noise(v: Any, base: NoiseProfile, where: str) -> NoiseProfile:
    if isinstance(v, str):
        if v not in NOISE_PROFILES:
            raise ConfigError(f"{where}: unknown noise profile {v!r} ({' | '.join(NOISE_PROFILES)})")
        return NOISE_PROFILES[v]
    return _section(NoiseProfile, base, v, where)


def _tour(v: Any, where: str) -> TourConfig:
    if not isinstance(v, Mapping):
        raise ConfigError(f"{where}: expected a table, got {v!r}")
    unknown = set(v) - {f.name for f in fields(TourConfig)}
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
    n = v.get("num_iterations", TourConfig.num_iterations)
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ConfigError(f"{where}: num_iterations must be an integer >= 0, got {n!r}")
    out = {}
    for k in ("landmark_noise", "visitation_threshold"):
        x = v.get(k, getattr(TourConfig, k))
        if isinstance(x, bool) or not isinstance(x, int | float) or not 0 <= x <= MAX_COORD:
            raise ConfigError(f"{where}: {k} must be a number in [0, {MAX_COORD:g}] m, got {x!r}")
        out[k] = float(x)
    return TourConfig(num_iterations=n, **out)


ROBOT_KEYS = ("init_pose", "noise", "sensor", "constraints", "tour")


def robot_specs(cfg: SimConfig, robots: int | Sequence[Mapping[str, Any]] = 1) -> tuple[RobotSpec, ...]:
    """The robots of a scenario: a count, or a table (one mapping per robot, ids in order from 0).

    A count gives every robot the scenario's constraints, noise and sensor, robot 0 at ``cfg.init_pose``
    and robot k ``k * SPACING`` metres to its left, same heading. A table row may set ``init_pose``,
    ``noise`` (a profile name or a table of sigmas), ``sensor``, ``constraints`` and ``tour`` (tables of
    their fields, :class:`~lmsim_zenoh.core.tour.TourConfig`'s for the tour); what it leaves out is the
    scenario's. Raises ConfigError naming the robot and key."""
    if isinstance(robots, bool) or not isinstance(robots, int | Sequence) or isinstance(robots, str):
        raise ConfigError(f"robots: expected a count or a list of robot tables, got {robots!r}")
    if isinstance(robots, int):
        if not 1 <= robots <= MAX_ROBOTS:
            raise ConfigError(f"robots: the count must be in [1, {MAX_ROBOTS}], got {robots}")
        x, y, yaw = cfg.init_pose
        ox, oy = -math.sin(yaw) * SPACING, math.cos(yaw) * SPACING
        return tuple(RobotSpec(k, (x + k * ox, y + k * oy, yaw), cfg.constraints, cfg.noise, cfg.sensor)
                     for k in range(robots))
    if not 1 <= len(robots) <= MAX_ROBOTS:
        raise ConfigError(f"robots: between 1 and {MAX_ROBOTS} robots, got {len(robots)}")
    out = []
    for k, row in enumerate(robots):
        where = f"robots[{k}]"
        if not isinstance(row, Mapping):
            raise ConfigError(f"{where}: expected a table, got {row!r}")
        unknown = set(row) - set(ROBOT_KEYS)
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {', '.join(sorted(unknown))} ({', '.join(ROBOT_KEYS)})")
        out.append(RobotSpec(
            k, _pose(row["init_pose"], where) if "init_pose" in row else cfg.init_pose,
            _section(Constraints, cfg.constraints, row["constraints"], f"{where}.constraints")
            if "constraints" in row else cfg.constraints,
            _noise(row["noise"], cfg.noise, f"{where}.noise") if "noise" in row else cfg.noise,
            _section(SensorLimits, cfg.sensor, row["sensor"], f"{where}.sensor") if "sensor" in row else cfg.sensor,
            _tour(row["tour"], f"{where}.tour") if "tour" in row else None))
    return tuple(out)


@dataclass(frozen=True)
class FleetStep:
    """One robot's step: its :class:`StepResult` (as the single-robot simulator gives it) and its robot
    sightings ``robots`` (k, 3): sighted robot id, noisy range, noisy bearing, ids ascending."""

    result: StepResult
    robots: np.ndarray


class Fleet:
    """The world and its robots. ``step(cmds)`` takes one (fwd, ang) per robot, in id order."""

    def __init__(self, cfg: SimConfig, robots: int | Sequence[Mapping[str, Any]] | Sequence[RobotSpec] = 1,
                 landmarks: LandmarkMap | None = None,
                 occupied: Callable[[float, float], bool] | None = None) -> None:
        specs = (tuple(robots) if not isinstance(robots, int) and robots and isinstance(robots[0], RobotSpec)
                 else robot_specs(cfg, robots))  # type: ignore[arg-type]
        if [getattr(s, "id", None) for s in specs] != list(range(len(specs))):
            raise ValueError("a fleet's robots are RobotSpecs with ids 0, 1, ... in order")
        self.cfg = cfg
        self.specs: tuple[RobotSpec, ...] = specs
        # Robot 0 is a single-robot Simulator (its stream draws the map first); the others share its map.
        self.sims: list[Simulator] = []
        for s in specs:
            rcfg = replace(cfg, init_pose=s.init_pose, constraints=s.constraints, noise=s.noise, sensor=s.sensor)
            sim = Simulator(rcfg, landmarks if s.id == 0 else self.sims[0].landmarks, occupied)
            if s.id != 0:
                sim.rng = robot_stream(cfg.seed, s.id)
            self.sims.append(sim)
        self.landmarks = self.sims[0].landmarks
        self._sight_rng = [robot_stream(cfg.seed, s.id, SIGHTING_STREAM) for s in specs]
        self._sigma_sight = [np.array([s.noise.sigma_range, s.noise.sigma_bearing]) for s in specs]
        self.sighting_count = [0] * len(specs)

    def __len__(self) -> int:
        return len(self.specs)

    @property
    def poses(self) -> np.ndarray:
        """The true poses (N, 3), in id order."""
        return np.array([sim.pose for sim in self.sims], dtype=float).reshape(-1, 3)

    def sightings_of_robots(self, k: int, poses: np.ndarray, exact: tuple[np.ndarray, np.ndarray] | None = None
                            ) -> np.ndarray:
        """Robot ``k``'s noisy sightings of the other robots at ``poses`` (N, 3); draws from its sighting stream.
        ``exact``: the (range, bearing) rows from robot k to every robot, when the caller has them already."""
        others = np.array([j for j in range(len(self.specs)) if j != k], dtype=np.int64)
        if others.size == 0:
            return np.zeros((0, 3))
        r, b = range_bearing(poses[k], poses[others, :2]) if exact is None else (exact[0][others], exact[1][others])
        mask = visible(r, b, self.specs[k].sensor)
        n = int(np.count_nonzero(mask))
        w = self._sight_rng[k].normal(0.0, 1.0, size=(n, 2)) * self._sigma_sight[k]
        self.sighting_count[k] += n
        return np.column_stack([others[mask].astype(float), np.abs(r[mask] + w[:, 0]),
                                wrap_angle(b[mask] + w[:, 1])])

    def step(self, cmds: Sequence[tuple[float, float]] | np.ndarray) -> list[FleetStep]:
        """Every robot moves with its command and reads the landmarks, then sights the others where all now are."""
        cmds = np.asarray(cmds, dtype=float).reshape(-1, 2)
        if cmds.shape[0] != len(self.specs):
            raise ValueError(f"need one command per robot ({len(self.specs)}), got {cmds.shape[0]}")
        results = [sim.step(float(c[0]), float(c[1])) for sim, c in zip(self.sims, cmds.tolist(), strict=True)]
        poses = self.poses
        # Every pair at once (the same floating-point operations elementwise as one robot's range_bearing): the
        # per-robot numpy calls were half of a 64-robot world's step.
        R, B = range_bearing_many(poses, poses[:, :2])
        return [FleetStep(res, self.sightings_of_robots(k, poses, (R[k], B[k]))) for k, res in enumerate(results)]


def robot_tours(fleet: Fleet, tour: TourConfig, seed: int) -> list[Tour]:
    """One open-loop tour per robot, each from its own start pose on its own noisy copy of the map (drawn from
    ``spawn_key=(robot, TOUR_STREAM)``): the robots spread out instead of driving in convoy. A robot's own
    ``tour`` settings replace ``tour``."""
    return [Tour(fleet.landmarks.xy, np.array(s.init_pose), s.constraints, s.tour or tour,
                 robot_stream(seed, s.id, TOUR_STREAM)) for s in fleet.specs]


def tour_commands(tours: Sequence[Tour]) -> np.ndarray:
    """The next command of every tour (N, 2), each tour advanced along its own commanded path."""
    out = np.zeros((len(tours), 2))
    for k, t in enumerate(tours):
        out[k] = t.command_for(t.pose)
        t.pose = move(t.pose, out[k, 0], out[k, 1])
    return out
