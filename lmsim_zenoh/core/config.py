"""Scenario configuration: dataclasses loaded from TOML files in configs/.

A scenario file has the sections [world], [vehicle], [sensor], [noise] and
[run]; every key is optional and falls back to the reference's defaults.
"""

from __future__ import annotations

import difflib
import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any

from lmsim_zenoh.core.geometry import MAX_COORD, WORLD_BOUND
from lmsim_zenoh.core.motion import Constraints
from lmsim_zenoh.core.sensing import SensorLimits


def _data_root() -> Path:
    """Where configs/ and schemas/ are: inside the package (lmsim_zenoh/data) when installed from a
    wheel, beside it in a source checkout (an editable install)."""
    here = Path(__file__).resolve().parents[1]  # lmsim_zenoh/
    return here / "data" if (here / "data" / "configs").is_dir() else here.parent


PROJECT_ROOT = _data_root()  # paths such as "configs/zenoh/driver.json5" resolve against it
CONFIG_DIR = PROJECT_ROOT / "configs"
SCHEMA_DIR = PROJECT_ROOT / "schemas"
MAX_LANDMARKS = 100_000
SIGMA_MAX = 1e3  # a noise standard deviation is in (0, SIGMA_MAX], in a scenario and in a filter's model
DEFAULT_NOISE = "low"  # the noise profile of a scenario (and of a filter's model) that names none


class ConfigError(ValueError):
    """A configuration file or value is wrong; the message says which and why."""


@dataclass(frozen=True)
class NoiseProfile:
    """Standard deviations of the process noise (per step) and the sensor noise."""

    sigma_fwd: float = 0.01
    sigma_ang: float = 0.001
    sigma_range: float = 0.01
    sigma_bearing: float = 0.01

    def check(self) -> None:
        """Raise ValueError unless every sigma is a positive finite number (at most SIGMA_MAX)."""
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and 0 < v <= SIGMA_MAX):
                raise ValueError(f"{f.name} must be in (0, {SIGMA_MAX:g}], got {v!r}")


NOISE_PROFILES: MappingProxyType[str, NoiseProfile] = MappingProxyType({
    "low": NoiseProfile(0.01, 0.001, 0.01, 0.01),
    "high": NoiseProfile(0.03, 0.005, 0.1, 0.05),
})


@dataclass(frozen=True)
class WorldConfig:
    kind: str = "random"  # random | grid | demo | csv
    num_landmarks: int = 20
    bound: float = WORLD_BOUND
    min_sep: float = 0.05
    grid_step: float = 4.0
    csv: str | None = None
    occ_map: str | None = None  # image file for the occupancy grid (issue: grids)
    occ_map_size: int = 150
    occ_map_balloon_amt: int = 2
    occ_threshold: int = 200


@dataclass(frozen=True)
class SimConfig:
    world: WorldConfig = field(default_factory=WorldConfig)
    constraints: Constraints = field(default_factory=Constraints)
    sensor: SensorLimits = field(default_factory=SensorLimits)
    noise: NoiseProfile = field(default_factory=lambda: NOISE_PROFILES[DEFAULT_NOISE])
    dt: float = 0.05
    init_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    hide_ids: bool = False
    seed: int = 0


def _build(cls, data: dict[str, Any], section: str):
    names = {f.name: f for f in fields(cls)}
    unknown = set(data) - set(names)
    if unknown:
        raise ConfigError(f"[{section}]: unknown key(s) {', '.join(sorted(unknown))}")
    out = {}
    for k, v in data.items():
        default = getattr(cls(), k)
        if isinstance(default, bool) and not isinstance(v, bool):
            raise ConfigError(f"[{section}] {k}: expected true/false, got {v!r}")
        if isinstance(default, float) and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if isinstance(default, (int, float)) and not isinstance(default, bool) and not isinstance(v, (int, float)):
            raise ConfigError(f"[{section}] {k}: expected a number, got {v!r}")
        out[k] = v
    return cls(**out)


def resolve_path(p: str | Path, base: Path | None = None) -> Path:
    """Find a file: as given, then relative to ``base`` (the file that names it), then under configs/."""
    p = Path(p).expanduser()
    candidates = [p]
    if not p.is_absolute():
        if base is not None:
            candidates.append(base / p)
        candidates += [CONFIG_DIR / p, PROJECT_ROOT / p]
    for c in candidates:
        if c.exists():
            return c.resolve()
    raise ConfigError(f"file not found: {p}{_closest_config(p)}")


def _closest_config(p: Path) -> str:
    """"; did you mean X?" for the built-in file (under configs/) whose path is closest to ``p``, and where
    to see them all."""
    if p.is_absolute() or not CONFIG_DIR.is_dir():
        return ""
    known = [str(f.relative_to(CONFIG_DIR)) for f in CONFIG_DIR.rglob("*") if f.is_file()]
    close = difflib.get_close_matches(str(p), known, n=1, cutoff=0.6) or difflib.get_close_matches(
        p.name, [Path(k).name for k in known], n=1, cutoff=0.6)
    if close:
        match = next(k for k in known if k == close[0] or Path(k).name == close[0])
        return f"; did you mean {match}? (`lmsim configs` lists them)"
    return " (`lmsim configs` lists the built-in ones)"


def load_sim_config(path: str | Path | None = None, noise: str | None = None, seed: int | None = None,
                    hide_ids: bool | None = None) -> SimConfig:
    """Load a scenario TOML (default configs/scenarios/default.toml) and apply command-line overrides.

    Every value is range-checked (the same checks the decoders apply to ``sim/truth/init``): a
    mistake is a :class:`ConfigError` naming the section and the key.
    """
    path = resolve_path(path or "scenarios/default.toml")
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: {e}") from None
    known = {"world", "vehicle", "sensor", "noise", "run", "robots"}  # robots: a fleet's (core.fleet.robot_specs)
    if set(data) - known:
        raise ConfigError(f"{path}: unknown section(s) {', '.join(sorted(set(data) - known))}")
    world = _build(WorldConfig, dict(data.get("world", {})), "world")
    for key in ("csv", "occ_map"):
        if getattr(world, key):
            world = replace(world, **{key: str(resolve_path(getattr(world, key), path.parent))})
    cfg = SimConfig(world=world, constraints=_build(Constraints, dict(data.get("vehicle", {})), "vehicle"),
                    sensor=_build(SensorLimits, dict(data.get("sensor", {})), "sensor"),
                    noise=_noise_section(dict(data.get("noise", {})), noise), **_run_section(dict(data.get("run", {}))))
    if seed is not None:
        cfg = replace(cfg, seed=seed)
    if hide_ids is not None:
        cfg = replace(cfg, hide_ids=hide_ids)
    check_sim_config(cfg, str(path))
    if cfg.world.kind == "csv" and cfg.world.csv:
        check_landmark_rows(cfg.world.csv)
    return cfg


def _noise_section(ndata: dict[str, Any], override: str | None) -> NoiseProfile:
    profile = override or ndata.pop("profile", DEFAULT_NOISE)
    if profile not in NOISE_PROFILES:
        raise ConfigError(f"unknown noise profile {profile!r} (choose from {', '.join(NOISE_PROFILES)})")
    if override:
        ndata = {}
    _build(NoiseProfile, ndata, "noise")  # validates the keys and types
    return replace(NOISE_PROFILES[profile], **{k: float(v) for k, v in ndata.items()})


def _run_section(run: dict[str, Any]) -> dict[str, Any]:
    init_pose = run.pop("init_pose", (0.0, 0.0, 0.0))
    if not isinstance(init_pose, list | tuple) or len(init_pose) != 3 or not all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in init_pose):
        raise ConfigError("[run] init_pose must be [x, y, yaw]")
    out = {"dt": run.pop("dt", 0.05), "init_pose": tuple(float(v) for v in init_pose),
           "hide_ids": run.pop("hide_ids", False), "seed": run.pop("seed", 0)}
    if run:
        raise ConfigError(f"[run]: unknown key(s) {', '.join(sorted(run))}")
    if not isinstance(out["dt"], int | float) or isinstance(out["dt"], bool):
        raise ConfigError(f"[run] dt: expected a number, got {out['dt']!r}")
    if not isinstance(out["hide_ids"], bool) or not isinstance(out["seed"], int) or isinstance(out["seed"], bool):
        raise ConfigError("[run] hide_ids must be true/false and seed an integer")
    out["dt"] = float(out["dt"])
    return out


def check_sim_config(cfg: SimConfig, where: str = "scenario") -> None:
    """Range checks of a whole scenario; raises ConfigError naming the section."""
    w = cfg.world
    problems = []
    if not 1e-6 <= cfg.dt <= 1e3:
        problems.append(f"[run] dt must be in [1e-6, 1000] s, got {cfg.dt}")
    x, y, yaw = cfg.init_pose
    if not (math.isfinite(yaw) and all(math.isfinite(v) and abs(v) <= MAX_COORD for v in (x, y))):
        problems.append(f"[run] init_pose must be finite, within +-{MAX_COORD:g} m, got {list(cfg.init_pose)}")
    if not 0 < w.bound <= MAX_COORD:
        problems.append(f"[world] bound must be in (0, {MAX_COORD:g}] m, got {w.bound}")
    if not 0 <= w.num_landmarks <= MAX_LANDMARKS:
        problems.append(f"[world] num_landmarks must be in [0, {MAX_LANDMARKS}], got {w.num_landmarks}")
    if w.grid_step <= 0 or w.min_sep < 0:
        problems.append("[world] grid_step must be positive and min_sep non-negative")
    if not 2 <= w.occ_map_size <= 4096:
        problems.append(f"[world] occ_map_size must be in [2, 4096], got {w.occ_map_size}")
    for section, obj in (("vehicle", cfg.constraints), ("sensor", cfg.sensor), ("noise", cfg.noise)):
        try:
            obj.check()
        except ValueError as e:
            problems.append(f"[{section}] {e}")
    if problems:
        raise ConfigError(f"{where}: {problems[0]}")


def check_landmark_rows(path: str | Path) -> None:
    """ConfigError naming the file when a landmark CSV has more than MAX_LANDMARKS rows: checked when the
    scenario is loaded (``lmsim sim``, ``lmsim demo``, before any node starts), reading lines only up to
    the limit, instead of a simulator that stalls on the map."""
    n = 0
    try:
        with open(path, "rb") as fh:
            for line in fh:
                s = line.strip()
                if s and not s.startswith(b"#"):
                    n += 1
                    if n > MAX_LANDMARKS + 1:  # + 1: a header row
                        raise ConfigError(f"{path}: more than {MAX_LANDMARKS:,} landmarks (the most a scenario "
                                          f"may have)")
    except OSError as e:
        raise ConfigError(f"{path}: {e.strerror or e}") from None
