"""Sweep files: which runs a batch makes (every combination of their lists), and the runs themselves.

A sweep file (TOML)::

    description = "what the sweep compares"      # printed and written at the top of results.md
    launch = ["ekf_demo.toml"]                   # launch files (as given, next to this file, or in configs/)
    scenarios = ["scenarios/grid.toml"]          # optional: instead of each launch file's own scenario
    noise = ["low", "high"]                      # optional: noise profiles (default: the scenario's)
    seeds = "0-9"                                # "0-9", "0-4,10,20-22", an integer or a list of integers
    steps = 1000                                 # an integer or a list
    goal = [[3.0, -7.0]]                         # optional: --goal for the launch files with a planner
    summary_png = false                          # also keep each run's summary.png (default false)
    dataset = "mrclam:/data/MRCLAM_Dataset6"     # optional: recorded datasets (KIND:DIR, one or a list) drive
    robot = [1, 2, 3, 4, 5]                      #   the runs instead of the sim; their robots (default 1); steps
                                                 #   default to each whole log (lmsim batch --dataset sets it too)

    [set]                                        # optional: options of the launch files' nodes, for every run
    filter = { type = "ekf_slam,ukf_slam,naive" } #   NODE (a node name or a command) = { OPTION = VALUE }

A node option under ``[set]`` applies to the launch files that have such a node; one that no launch file
takes is an error. A scenario that does not exist is not: that run fails (and is reported), the others go
on. No Zenoh and no Dask here.
"""

from __future__ import annotations

import itertools
import json
import math
import re
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from lmsim_zenoh.core import options as O
from lmsim_zenoh.core.config import CONFIG_DIR, NOISE_PROFILES, PROJECT_ROOT, ConfigError, resolve_path
from lmsim_zenoh.launch.launchfile import RunRequest, apply_overrides, load_launch

KEYS = ("description", "launch", "scenarios", "noise", "seeds", "steps", "goal", "summary_png", "set", "dataset",
        "robot")
MAX_RUNS = 100_000  # a sweep beyond this is a typo in a seed range


@dataclass(frozen=True)
class RunSpec:
    """One run of a batch: plain values, so it travels to a Dask worker on another machine as it is."""

    run_id: str
    launch: str  # as the worker finds it: a configs/-relative name, or an absolute path
    scenario: str | None
    noise: str | None
    seed: int
    steps: int | None  # None: a dataset's whole log
    goal: O.PAIRS = ()
    overrides: O.WORDS = ()
    summary_png: bool = False
    scenario_name: str = ""  # the scenario's short name, also when it is the launch file's (for the tables)
    dataset: str | None = None  # KIND:DIR of a recorded dataset that drives the run instead of the sim
    robot: int | None = None

    def request(self) -> RunRequest:
        return RunRequest(self.launch, True, self.steps, self.seed, self.noise, self.scenario, self.goal,
                          overrides=self.overrides, dataset=self.dataset, robot=self.robot)

    def condition(self) -> tuple[str, str, str, int | None]:
        """What the seeds of one comparison share: launch file, scenario, noise, steps."""
        return (label(self.launch), self.scenario_name, self.noise or "", self.steps)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["goal"] = [list(g) for g in self.goal]
        d["overrides"] = list(self.overrides)
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> RunSpec:
        return cls(**{**d, "goal": tuple(tuple(g) for g in d.get("goal", ())),
                      "overrides": tuple(d.get("overrides", ()))})


@dataclass(frozen=True)
class Sweep:
    path: Path
    description: str
    runs: tuple[RunSpec, ...]
    dims: dict[str, list[Any]] = field(default_factory=dict)  # the sweep's lists, for the report


def label(name: str | None) -> str:
    """A launch file's or scenario's short name: its file stem."""
    return Path(name).stem if name else ""


def parse_seeds(v: Any, where: str) -> list[int]:
    """``3``, ``[0, 1, 5]`` or ``"0-9,20"`` -> the seeds, in order, without repeats."""
    if isinstance(v, bool):
        raise ConfigError(f"{where}: seeds must be integers or ranges like \"0-9\"")
    if isinstance(v, int):
        items: list[int] = [v]
    elif isinstance(v, list) and all(isinstance(s, int) and not isinstance(s, bool) for s in v):
        items = list(v)
    elif isinstance(v, str):
        items = []
        for part in v.split(","):
            m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
            if m is None:
                raise ConfigError(f"{where}: bad seed range {part.strip()!r} (expected e.g. \"0-9\" or \"0-4,10\")")
            a, b = int(m[1]), int(m[2] or m[1])
            if b < a:
                raise ConfigError(f"{where}: seed range {part.strip()!r} runs backwards")
            if b - a >= MAX_RUNS:
                raise ConfigError(f"{where}: seed range {part.strip()!r} is too long")
            items += range(a, b + 1)
    else:
        raise ConfigError(f"{where}: seeds must be an integer, a list of integers or a string like \"0-9\"")
    if any(s < 0 or s >= 2**63 for s in items):
        raise ConfigError(f"{where}: seeds must be in [0, 2^63)")
    return list(dict.fromkeys(items))


def _list(data: dict, key: str, where: str, kind: type, default: list) -> list:
    v = data.get(key, default)
    items = v if isinstance(v, list) else [v]
    if not items:
        raise ConfigError(f"{where}: {key} is empty")
    for x in items:
        if not isinstance(x, kind) or isinstance(x, bool):
            raise ConfigError(f"{where}: {key} must be {kind.__name__}s (or one {kind.__name__}), got {x!r}")
    return items


def portable(p: Path) -> str:
    """How a worker finds a file: relative to configs/ or the project when it is one of ours (the worker has
    its own copy), else by its absolute path (a shared filesystem)."""
    for root in (CONFIG_DIR, PROJECT_ROOT):
        if p.is_relative_to(root):
            return str(p.relative_to(root))
    return str(p)


def _toml_word(v: Any) -> str:
    """A TOML value as the word ``lmsim demo --set NODE.OPTION=WORD`` takes."""
    if isinstance(v, str):
        return v
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, list):
        return "[" + ", ".join(json.dumps(x) if isinstance(x, str) else _toml_word(x) for x in v) + "]"
    raise ConfigError(f"unsupported value {v!r}")


def _overrides(data: dict, where: str) -> list[tuple[str, str]]:
    """``[set]`` -> [(node, "NODE.OPTION=VALUE")]."""
    table = data.get("set", {})
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: set must be a table of NODE = {{ OPTION = VALUE }}")
    out = []
    for node, opts in table.items():
        if not isinstance(opts, dict) or not opts:
            raise ConfigError(f"{where}: set.{node} must be a table of OPTION = VALUE")
        for option, value in opts.items():
            try:
                out.append((node, f"{node}.{option}={_toml_word(value)}"))
            except ConfigError as e:
                raise ConfigError(f"{where}: set.{node}.{option}: {e}") from None
    return out


def _goal(data: dict, where: str) -> O.PAIRS:
    v = data.get("goal", [])
    if not isinstance(v, list) or not all(isinstance(g, list) and len(g) == 2 and
                                          all(isinstance(c, int | float) and not isinstance(c, bool) for c in g)
                                          for g in v):
        raise ConfigError(f"{where}: goal must be a list of [x, y] pairs")
    return tuple((float(x), float(y)) for x, y in v)


def load_sweep(path: str | Path, dataset: str | None = None) -> Sweep:
    """Read and check a sweep file and plan its runs (a mistake is a ConfigError naming the file). ``dataset``
    (``lmsim batch --dataset``): the one dataset of every run, over the file's ``dataset``."""
    p = resolve_path(path)
    where = str(p)
    data = _read(p, where)
    launches = _list(data, "launch", where, str, [])
    scenarios: list[str | None] = [s or None for s in _list(data, "scenarios", where, str, [""])]
    noises = _noises(data, where)
    recorded = _recorded(data, dataset, where)
    steps: list[int | None] = [None] if recorded[0][0] and "steps" not in data else _list(data, "steps", where, int,
                                                                                           [1000])
    if any(s is not None and s < 1 for s in steps):
        raise ConfigError(f"{where}: steps must be >= 1")
    seeds = parse_seeds(data["seeds"], where)
    goal = _goal(data, where)
    png = _typed(data, "summary_png", False, bool, "true or false", where)
    description = _typed(data, "description", "", str, "a string", where)
    per_launch = _per_launch(launches, _overrides(data, where), goal, p.parent, where)
    scen = [portable(resolve_path(s, p.parent)) if s and _exists(s, p.parent) else s for s in scenarios]
    n = len(per_launch) * len(scen) * len(noises) * len(steps) * len(seeds) * len(recorded)
    if n > MAX_RUNS:
        raise ConfigError(f"{where}: {n} runs; at most {MAX_RUNS}")
    runs, ids = [], set()
    for (launch, g, words, own), sc, (ds, robot), noise, st, seed in itertools.product(per_launch, scen, recorded,
                                                                                       noises, steps, seeds):
        name = _dataset_label(ds) if ds else label(sc) if sc else own
        parts = (name, f"r{robot}") if ds else (name,)
        rid = _unique(_run_id(launch, "-".join(parts), noise, st, seed), ids)
        runs.append(RunSpec(rid, launch, sc, noise, seed, st, g, words, png, name, ds, robot))
    dims = {"launch": [label(x) for x, *_ in per_launch],
            "scenario": list(dict.fromkeys(label(s) if s else own for s in scen for *_, own in per_launch))
            if not recorded[0][0] else list(dict.fromkeys(_dataset_label(d) for d, _ in recorded)),
            "noise": noises, "steps": steps, "seeds": seeds}
    return Sweep(p, description, tuple(runs), dims)


def _read(p: Path, where: str) -> dict[str, Any]:
    """The sweep file's table, with only known keys and the required ones."""
    try:
        data = tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"{where}: {e}") from None
    unknown = sorted(set(data) - set(KEYS))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)} (keys: {', '.join(KEYS)})")
    if "launch" not in data or "seeds" not in data:
        raise ConfigError(f"{where}: a sweep needs launch and seeds")
    return data


def _noises(data: dict, where: str) -> list[str | None]:
    noises: list[str | None] = [n or None for n in _list(data, "noise", where, str, [""])]
    for n in noises:
        if n is not None and n not in NOISE_PROFILES and n != "calibrate":
            raise ConfigError(f"{where}: noise {n!r} is not one of {', '.join(NOISE_PROFILES)} (or calibrate, with a "
                              "dataset)")
    return noises


def _recorded(data: dict, dataset: str | None, where: str) -> list[tuple[str | None, int | None]]:
    """The (dataset, robot) pairs of the runs: [(None, None)] for simulated runs."""
    sets: list[str | None] = [d or None for d in ([dataset] if dataset else _list(data, "dataset", where, str, [""]))]
    if "robot" in data and sets == [None]:
        raise ConfigError(f"{where}: robot needs a dataset: dataset = \"KIND:DIR\" or lmsim batch --dataset KIND:DIR")
    for d in sets:
        if d is not None and not re.fullmatch(r"[A-Za-z0-9_]+:.+", d):
            raise ConfigError(f"{where}: dataset {d!r}: expected KIND:DIR, e.g. mrclam:/data/MRCLAM_Dataset6")
    if sets == [None]:
        if "noise" in data and "calibrate" in _list(data, "noise", where, str, [""]):
            raise ConfigError(f"{where}: noise calibrate needs a dataset")
        return [(None, None)]
    robots = _list(data, "robot", where, int, [1])
    if any(r < 1 for r in robots):
        raise ConfigError(f"{where}: robots are subjects >= 1")
    return [(d, r) for d in sets for r in robots]


def _dataset_label(source: str) -> str:
    """A dataset's short name: its directory's."""
    return Path(source.partition(":")[2].rstrip("/")).name or source


def _typed(data: dict, key: str, default: Any, kind: type, what: str, where: str) -> Any:
    v = data.get(key, default)
    if not isinstance(v, kind):
        raise ConfigError(f"{where}: {key} must be {what}")
    return v


def _per_launch(launches: list[str], overrides: list[tuple[str, str]], goal: O.PAIRS, base: Path,
                where: str) -> list[tuple[str, O.PAIRS, O.WORDS, str]]:
    """Per launch file: (how a worker finds it, its goal, its --set words, its own scenario's name). Every
    ``[set]`` node must be in one of them, and its options valid there."""
    per_launch: list[tuple[str, O.PAIRS, O.WORDS, str]] = []
    taken: set[str] = set()
    for name in launches:
        lp = resolve_path(name, base)
        launch = load_launch(lp)  # its nodes are checked by their own declarations
        here = {n.name for n in launch.nodes} | {n.command for n in launch.nodes}
        words = tuple(w for node, w in overrides if node in here)
        taken |= {node for node, _ in overrides if node in here}
        try:
            apply_overrides(launch, words)  # a bad option or value is the sweep's mistake, not each run's
        except O.OptionError as e:
            raise ConfigError(f"{where}: {lp.name}: {e}") from None
        has_planner = any(n.command == "planner" for n in launch.nodes)
        per_launch.append((portable(lp), goal if has_planner else (), words, label(launch.scenario)))
    for node, _ in overrides:
        if node not in taken:
            raise ConfigError(f"{where}: set.{node}: no launch file of this sweep has a node named or running "
                              f"{node!r}")
    return per_launch


def _exists(name: str, base: Path) -> bool:
    try:
        resolve_path(name, base)
    except ConfigError:
        return False
    return True


def _run_id(launch: str, scenario: str, noise: str | None, steps: int | None, seed: int) -> str:
    parts = [label(launch), scenario or "noscenario", *([noise] if noise else []), f"n{steps or 'all'}", f"s{seed}"]
    return re.sub(r"[^A-Za-z0-9_.-]", "_", "-".join(parts))


def _unique(rid: str, ids: set[str]) -> str:
    """Two launch files or scenarios with the same stem in different folders still get their own ids."""
    out, k = rid, 2
    while out in ids:
        out, k = f"{rid}-{k}", k + 1
    ids.add(out)
    return out
