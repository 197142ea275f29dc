"""Wire protocol v1: one message dataclass and one decoder per key.

Payloads are msgpack maps carrying ``"v": 1``. The JSON Schemas in ``schemas/``
are the contract for filters written in other languages; this module is the
Python side of it. Every decoder validates types, lengths and finiteness and
raises :class:`DecodeError` with a reason, so a node can drop bad input with
its state untouched.

Keys are relative (``sim/meas``); :func:`namespaced` puts them under a namespace.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, fields
from types import MappingProxyType
from typing import Any, ClassVar

import msgpack
import numpy as np

from lmsim_zenoh.core.config import NoiseProfile
from lmsim_zenoh.core.geometry import MAX_COORD
from lmsim_zenoh.core.motion import Constraints
from lmsim_zenoh.core.sensing import SensorLimits

VERSION = 1
MAX_ITEMS = 100_000  # longest array any payload may carry (landmarks, detections, path points)
MAX_GRID_CELLS = 4096 * 4096
MAX_DT = 1e3  # seconds per step
MIN_DT = 1e-6
DEFAULT_HISTORY = 100_000  # steps of each per-step key a publisher keeps (on disk) for late joiners and recovery
MEMORY_CACHE = 4096  # of which the newest are also in Zenoh's in-memory cache (sample-miss recovery)
MAX_FETCH = 1000  # steps per history query
MAX_AHEAD = 1024  # steps: a step about this far beyond the newest one a node knows is forged or a jump, held
# aside by a filter (lmsim_zenoh.runtime.filter_runner) and not recorded by the scoring (lmsim_zenoh.tools.scoring)

# Relative keys of the protocol.
CMD = "sim/cmd"
MEAS = "sim/meas"
TRUTH_POSE = "sim/truth/pose"
TRUTH_LANDMARKS = "sim/truth/landmarks"
TRUTH_INIT = "sim/truth/init"
GRID = "sim/grid"
FILTER_STATE = "filter/state"  # + "/<name>"
FILTER_SMOOTHED = "filter/smoothed"  # + "/<name>": a smoother's trajectory at the end of the run
PLAN_GOAL = "plan/goal"
PLAN_GOAL_ACK = "plan/goal_ack"
PLAN_PATH = "plan/path"
NODES = "lmsim/nodes"  # liveliness tokens: lmsim/nodes/<name>/<host>/<pid>
HISTORY = "history"  # queryable history/<key> of a publisher with full history: replies are the key's payloads
FETCH = "lmsim/fetch"  # not on the wire: a logic output asking for steps of a key from its history (Fetch)


class DecodeError(ValueError):
    """A payload does not follow the protocol; ``str(e)`` is the reason."""


def namespaced(namespace: str, key: str) -> str:
    ns = namespace.strip("/")
    return f"{ns}/{key}" if ns else key


# --------------------------------------------------------------------------- validation helpers

def _unpack(payload: bytes) -> dict:
    try:
        d = msgpack.unpackb(payload, raw=False, strict_map_key=True, max_bin_len=MAX_GRID_CELLS * 2,
                            max_array_len=MAX_ITEMS * 4, max_map_len=64, max_str_len=1 << 16)
    except Exception as e:  # msgpack raises many types; all mean "not a valid payload"
        raise DecodeError(f"not msgpack: {type(e).__name__}: {e}"[:200]) from None
    if not isinstance(d, dict):
        raise DecodeError(f"payload is a {type(d).__name__}, expected a map")
    v = d.get("v")
    if v != VERSION:
        raise DecodeError(f"unsupported protocol version {v!r} (expected {VERSION})")
    return d


def _req(d: dict, k: str) -> Any:
    if k not in d:
        raise DecodeError(f"missing field {k!r}")
    return d[k]


def _int(d: dict, k: str, lo: int | None = 0, default: Any = ...) -> int:
    if default is not ... and k not in d:
        return default
    x = _req(d, k)
    if isinstance(x, bool) or not isinstance(x, int):
        raise DecodeError(f"{k!r} must be an integer, got {type(x).__name__}")
    if lo is not None and x < lo:
        raise DecodeError(f"{k!r} must be >= {lo}, got {x}")
    return x


def _num(d: dict, k: str, default: Any = ...) -> float:
    if default is not ... and k not in d:
        return default
    return _finite(_req(d, k), k)


def _finite(x: Any, what: str) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise DecodeError(f"{what!r} must be a number, got {type(x).__name__}")
    x = float(x)
    if not math.isfinite(x):
        raise DecodeError(f"{what!r} must be finite, got {x}")
    return x


def _str(d: dict, k: str) -> str:
    x = _req(d, k)
    if not isinstance(x, str) or not x:
        raise DecodeError(f"{k!r} must be a non-empty string")
    return x


def _array(x: Any, what: str) -> None:
    if not isinstance(x, (list, tuple)):
        raise DecodeError(f"{what!r} must be an array, got {type(x).__name__}")
    if len(x) > MAX_ITEMS:
        raise DecodeError(f"{what!r} has {len(x)} items (max {MAX_ITEMS})")


# Element types are checked as a set (C-speed ``map``), so validating a large state stays cheap;
# bool is its own type here, so True/False are rejected where numbers are expected.
_NUMBERS = frozenset((int, float))
_SEQUENCES = frozenset((list, tuple))
_HEX = frozenset("0123456789abcdef")


def _all_finite(x: list) -> bool:
    """Whether every number of a list of ints and floats is finite. A NaN or an infinity makes the sum
    non-finite, so the sum alone clears the usual case in one C loop; only a sum that overflowed (or is
    NaN) looks at each value."""
    try:
        if math.isfinite(sum(x)):
            return True
    except OverflowError:  # an int sum beyond float range is still finite
        pass
    return all(math.isfinite(v) for v in x)


def _floats(x: Any, what: str, n: int | None = None) -> np.ndarray:
    """A flat list of finite numbers (optionally of length n)."""
    _array(x, what)
    if n is not None and len(x) != n:
        raise DecodeError(f"{what!r} must have {n} items, got {len(x)}")
    if not set(map(type, x)) <= _NUMBERS:
        raise DecodeError(f"{what!r} must contain only numbers")
    if not _all_finite(x):
        raise DecodeError(f"{what!r} contains a non-finite value")
    return np.array(x, dtype=float)


def _ints(x: Any, what: str, lo: int = -1) -> np.ndarray:
    _array(x, what)
    if not set(map(type, x)) <= {int}:
        raise DecodeError(f"{what!r} must contain only integers")
    if x and (min(x) < lo or max(x) >= 2**53):
        raise DecodeError(f"{what!r} has an id out of range [{lo}, 2^53)")
    return np.array(x, dtype=np.int64)


def _rows(x: Any, what: str, width: int) -> np.ndarray:
    """A list of fixed-width rows of finite numbers -> (n, width) array."""
    _array(x, what)
    if not x:
        return np.zeros((0, width))
    if not set(map(type, x)) <= _SEQUENCES or set(map(len, x)) != {width}:
        raise DecodeError(f"{what!r} must be a list of {width}-element arrays")
    flat = list(itertools.chain.from_iterable(x))
    if not set(map(type, flat)) <= _NUMBERS:
        raise DecodeError(f"{what!r} must contain only numbers")
    if not _all_finite(flat):
        raise DecodeError(f"{what!r} contains a non-finite value")
    return np.array(flat, dtype=float).reshape(-1, width)


def _pose(x: Any, what: str = "pose", bounded: bool = False) -> np.ndarray:
    p = _floats(x, what, 3)
    if not -math.pi - 1e-9 <= x[2] <= math.pi + 1e-9:
        raise DecodeError(f"{what!r} yaw {x[2]} outside [-pi, pi]")
    if bounded and max(abs(x[0]), abs(x[1])) > MAX_COORD:
        raise DecodeError(f"{what!r} position {p[:2].tolist()} beyond +-{MAX_COORD:g} m")
    return p


def _same_len(**arrays: np.ndarray) -> None:
    lens = {k: len(v) for k, v in arrays.items()}
    if len(set(lens.values())) > 1:
        raise DecodeError("length mismatch: " + ", ".join(f"{k}={n}" for k, n in lens.items()))


def _run(d: dict) -> str | None:
    """The optional run id: the simulator's random id of one run, stamped on its per-step payloads."""
    r = d.get("run")
    if r is None:
        return None
    if not isinstance(r, str) or not 1 <= len(r) <= 32 or not set(r) <= _HEX:
        raise DecodeError("'run' must be 1-32 lowercase hex digits")
    return r


def _robots(d: dict) -> np.ndarray | None:
    """sim/meas's optional ``robots``: rows [id, range, bearing], the id an integer in [0, 2^53), the range >= 0."""
    x = d.get("robots")
    if x is None:
        return None
    rows = _rows(x, "robots", 3)
    if rows.size and (not {type(r[0]) for r in x} <= {int} or rows[:, 0].min() < 0 or rows[:, 0].max() >= 2**53):
        raise DecodeError("'robots' ids must be integers in [0, 2^53)")
    if rows.size and rows[:, 1].min() < 0:
        raise DecodeError("'robots' ranges must be >= 0")
    return rows


MAX_STATS = 16  # counters a filter state may carry in its optional "stats"


def _stats(d: dict) -> dict[str, int] | None:
    """A filter state's optional ``stats``: up to MAX_STATS counters, named as filters are, in [0, 2^53)."""
    s = d.get("stats")
    if s is None:
        return None
    if not isinstance(s, dict) or len(s) > MAX_STATS:
        raise DecodeError(f"'stats' must be a map of at most {MAX_STATS} counters")
    for k, v in s.items():
        if not isinstance(k, str) or not valid_name(k) or type(v) is not int or not 0 <= v < 2**53:
            raise DecodeError("'stats' must map names to integers in [0, 2^53)")
    return dict(s)


MAX_SOURCE_ITEMS = 16  # entries of sim/truth/init's source map
MAX_SOURCE_TEXT = 256  # characters of one of its string values


def _source(d: dict) -> dict[str, str | float] | None:
    """sim/truth/init's optional ``source``: at most MAX_SOURCE_ITEMS names (the name rule) to short strings or
    finite numbers."""
    s = d.get("source")
    if s is None:
        return None
    if not isinstance(s, dict) or len(s) > MAX_SOURCE_ITEMS:
        raise DecodeError(f"'source' must be a map of at most {MAX_SOURCE_ITEMS} entries")
    out: dict[str, str | float] = {}
    for k, v in s.items():
        if not valid_name(k):
            raise DecodeError(f"'source': names are 1-{MAX_NAME} of {NAME_CHARS}")
        if isinstance(v, str) and len(v) <= MAX_SOURCE_TEXT:
            out[k] = v
        elif isinstance(v, int) and not isinstance(v, bool) and abs(v) < 2**53:
            out[k] = v  # a count or an id stays an integer
        elif isinstance(v, int | float) and not isinstance(v, bool):
            out[k] = _finite(v, f"source.{k}")
        else:
            raise DecodeError(f"'source.{printable(str(k))}' must be a number or at most {MAX_SOURCE_TEXT} characters")
    return out


def _with_run(d: dict, run: str | None) -> dict:
    if run is not None:
        d["run"] = run
    return d


def _pack(d: dict) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


def _fl(a) -> list:
    return np.asarray(a, dtype=float).tolist()


MAX_NAME = 64  # characters of a node, filter or namespace chunk name (a file name is <name>_smoothed.tum)
NAME_CHARS = "letters, digits, '_', '-' and '.'"
_NAME_SET = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-.")


def valid_name(name: str) -> bool:
    """The one name rule, for a node, filter or namespace chunk name: 1-``MAX_NAME`` of NAME_CHARS, not only
    dots. So a name is one key chunk with no wildcard or special character, and never a path: no '/', no
    '..', nothing a terminal or a file system reads as anything but the name itself."""
    return (isinstance(name, str) and 0 < len(name) <= MAX_NAME and set(name) <= _NAME_SET
            and name.strip(".") != "")


def _name(d: dict, k: str) -> str:
    x = _req(d, k)
    if not valid_name(x):  # the reason never quotes the value: it is logged
        raise DecodeError(f"{k!r} must be 1-{MAX_NAME} of {NAME_CHARS}, not only dots")
    return x


MAX_PRINTED = 200  # characters of an untrusted key, name or reason in a log line


def printable(text: object, limit: int | None = MAX_PRINTED) -> str:
    """Untrusted text (a key, a name, a reason from the wire) as it may appear in a log line: every character
    that is not printable (newline, carriage return, tab, ESC and so every ANSI/OSC sequence, the C1 controls,
    Unicode format characters such as bidi overrides, line and paragraph separators) is written as its escape
    (``\\n``, ``\\x1b``, ``\\u202e``), and a text longer than ``limit`` characters is cut, saying how much was."""
    s = text if isinstance(text, str) else str(text)
    cut = ""
    if limit is not None and len(s) > limit:
        s, cut = s[:limit], f"...(+{len(s) - limit} chars)"
    if not s.isprintable():
        s = "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in s)
    return s + cut


# --------------------------------------------------------------------------- messages

@dataclass(frozen=True)
class Cmd:
    """``sim/cmd``: commanded motion for one step (metres, radians).

    ``step`` (optional): the step this command makes (the sim executes step k+1 only, holds a few
    early ones and drops stale ones); ``run`` (optional): the run it is meant for (the sim drops
    commands for another run).
    """

    fwd: float
    ang: float
    step: int | None = None
    run: str | None = None

    def to_wire(self) -> dict:
        d = {"v": VERSION, "fwd": float(self.fwd), "ang": float(self.ang)}
        if self.step is not None:
            d["step"] = int(self.step)
        return _with_run(d, self.run)

    @classmethod
    def from_wire(cls, d: dict) -> Cmd:
        return cls(_num(d, "fwd"), _num(d, "ang"), _int(d, "step", default=None), _run(d))


@dataclass(frozen=True)
class Meas:
    """``sim/meas``: executed (clipped, noise-free) command and detections at one step.

    ``run`` (optional): the id of the simulator's run (see :class:`TruthInit`).
    ``robots`` (optional, a fleet's robots, :mod:`lmsim_zenoh.core.fleet`): the other robots sighted at this
    step, (k, 3) rows of (robot id, range, bearing), the id an integer >= 0; ``None`` (not on the wire) when
    the source sights no robots, so a single robot's payload is what it always was.
    """

    step: int
    t: float
    cmd: tuple[float, float]
    ids: np.ndarray
    ranges: np.ndarray
    bearings: np.ndarray
    run: str | None = None
    robots: np.ndarray | None = None

    def to_wire(self) -> dict:
        d = _with_run({"v": VERSION, "step": int(self.step), "t": float(self.t), "cmd": _fl(self.cmd),
                       "ids": np.asarray(self.ids, dtype=np.int64).tolist(), "ranges": _fl(self.ranges),
                       "bearings": _fl(self.bearings)}, self.run)
        if self.robots is not None:  # after run: a payload without sightings keeps today's bytes
            rows = np.asarray(self.robots, dtype=float).reshape(-1, 3)
            d["robots"] = [[int(i), float(r), float(b)] for i, r, b in rows.tolist()]
        return d

    @classmethod
    def from_wire(cls, d: dict) -> Meas:
        cmd, ids, ranges, bearings = d.get("cmd"), d.get("ids"), d.get("ranges"), d.get("bearings")
        # The usual payload in one pass over all its numbers (a step has a handful: the per-field checks'
        # calls were most of the decode); anything unusual takes the field-by-field path for its message.
        if (type(cmd) is list and type(ids) is list and type(ranges) is list and type(bearings) is list
                and len(cmd) == 2 and len(ids) == len(ranges) == len(bearings) <= MAX_ITEMS):
            nums = cmd + ranges + bearings
            if (set(map(type, nums)) <= _NUMBERS and _all_finite(nums) and set(map(type, ids)) <= {int}
                    and (not ids or (min(ids) >= -1 and max(ids) < 2**53 and min(ranges) >= 0))):
                return cls(_int(d, "step"), _num(d, "t"), (float(cmd[0]), float(cmd[1])),
                           np.array(ids, dtype=np.int64), np.array(ranges, dtype=float),
                           np.array(bearings, dtype=float), _run(d), _robots(d))
        return cls._checked(d)

    @classmethod
    def _checked(cls, d: dict) -> Meas:
        cmd = _floats(_req(d, "cmd"), "cmd", 2)
        ids = _ints(_req(d, "ids"), "ids")
        ranges = _floats(_req(d, "ranges"), "ranges")
        bearings = _floats(_req(d, "bearings"), "bearings")
        _same_len(ids=ids, ranges=ranges, bearings=bearings)
        if ranges.size and ranges.min() < 0:
            raise DecodeError("'ranges' must be >= 0")
        return cls(_int(d, "step"), _num(d, "t"), (float(cmd[0]), float(cmd[1])), ids, ranges, bearings, _run(d),
                   _robots(d))


@dataclass(frozen=True)
class TruthPose:
    """``sim/truth/pose``: the true pose after a step.

    ``collisions`` (optional): steps so far whose true pose lay in an occupied cell.
    ``run`` (optional): the id of the simulator's run.
    """

    step: int
    t: float
    pose: np.ndarray
    collisions: int | None = None
    run: str | None = None

    def to_wire(self) -> dict:
        d = {"v": VERSION, "step": int(self.step), "t": float(self.t), "pose": _fl(self.pose)}
        if self.collisions is not None:
            d["collisions"] = int(self.collisions)
        return _with_run(d, self.run)

    @classmethod
    def from_wire(cls, d: dict) -> TruthPose:
        return cls(_int(d, "step"), _num(d, "t"), _pose(_req(d, "pose"), bounded=True),
                   _int(d, "collisions", default=None), _run(d))


@dataclass(frozen=True)
class TruthLandmarks:
    """``sim/truth/landmarks`` (latched): the true map. ``run`` (optional): the run it belongs to (a second sim
    in the namespace publishes another map)."""

    ids: np.ndarray
    xy: np.ndarray
    run: str | None = None

    def to_wire(self) -> dict:
        return _with_run({"v": VERSION, "ids": np.asarray(self.ids, dtype=np.int64).tolist(), "xy": _fl(self.xy)},
                         self.run)

    @classmethod
    def from_wire(cls, d: dict) -> TruthLandmarks:
        ids = _ints(_req(d, "ids"), "ids", lo=0)
        xy = _rows(_req(d, "xy"), "xy", 2)
        _same_len(ids=ids, xy=xy)
        if len(set(ids.tolist())) != len(ids):
            raise DecodeError("'ids' must be unique")
        return cls(ids, xy, _run(d))


@dataclass(frozen=True)
class TruthInit:
    """``sim/truth/init`` (latched): initial pose, step length and, optionally, the sim's models.

    ``noise``, ``constraints`` and ``sensor`` are the simulator's own typed structures
    (:class:`~lmsim_zenoh.core.config.NoiseProfile`, :class:`~lmsim_zenoh.core.motion.Constraints`,
    :class:`~lmsim_zenoh.core.sensing.SensorLimits`); on the wire each is a map of its fields. They are
    optional so that a filter can default to the simulator's models when they are there. Every
    value is range-checked like a scenario file (positive dt and sigmas, finite bounded pose).
    ``run`` (optional): a random id of this run, stamped on every per-step payload of the sim, so
    that filters and the planner follow one run and drop payloads of another. ``source`` (optional):
    where a run that is not simulated comes from, a small flat map of names to strings and numbers
    (a dataset source's dataset, robot, original start time and how its noise was found). ``started`` (optional): when
    the sim started (Unix time, s): of two sims in one namespace, the later one gives way.
    """

    pose: np.ndarray
    dt: float
    noise: NoiseProfile | None = None
    constraints: Constraints | None = None
    sensor: SensorLimits | None = None
    hide_ids: bool = False
    bound: float | None = None
    run: str | None = None
    source: dict[str, str | float] | None = None
    started: float | None = None

    _GROUPS: ClassVar[dict[str, type]] = {"noise": NoiseProfile, "constraints": Constraints, "sensor": SensorLimits}
    # Fields added to a group after v1: optional on the wire (absent: the default), sent only when not the default,
    # so a payload of the simulated vehicle is what it always was.
    _ADDED: ClassVar[dict[str, float]] = {"d_min": 0.0}

    def to_wire(self) -> dict:
        d: dict[str, Any] = {"v": VERSION, "pose": _fl(self.pose), "dt": float(self.dt),
                             "hide_ids": bool(self.hide_ids)}
        for g in self._GROUPS:
            val = getattr(self, g)
            if val is not None:
                d[g] = {f.name: float(getattr(val, f.name)) for f in fields(val)
                        if self._ADDED.get(f.name, math.nan) != getattr(val, f.name)}
        if self.bound is not None:
            d["bound"] = float(self.bound)
        if self.source is not None:
            d["source"] = dict(self.source)
        if self.started is not None:
            d["started"] = float(self.started)
        return _with_run(d, self.run)

    @classmethod
    def from_wire(cls, d: dict) -> TruthInit:
        groups: dict[str, Any] = {}
        for g, typ in cls._GROUPS.items():
            if g not in d:
                groups[g] = None
                continue
            sub = d[g]
            if not isinstance(sub, dict):
                raise DecodeError(f"{g!r} must be a map")
            val = typ(**{f.name: _num(sub, f.name, default=cls._ADDED.get(f.name, ...)) for f in fields(typ)})
            try:
                val.check()
            except ValueError as e:
                raise DecodeError(f"{g}: {e}") from None
            groups[g] = val
        hide = d.get("hide_ids", False)
        if not isinstance(hide, bool):
            raise DecodeError("'hide_ids' must be a boolean")
        dt = _num(d, "dt")
        if not MIN_DT <= dt <= MAX_DT:
            raise DecodeError(f"'dt' must be in [{MIN_DT:g}, {MAX_DT:g}] s, got {dt}")
        bound = _num(d, "bound", default=None)
        if bound is not None and not 0 < bound <= MAX_COORD:
            raise DecodeError(f"'bound' must be in (0, {MAX_COORD:g}], got {bound}")
        return cls(_pose(_req(d, "pose"), bounded=True), dt, groups["noise"], groups["constraints"],
                   groups["sensor"], hide, bound, _run(d), _source(d),
                   _num(d, "started", default=None))


@dataclass(frozen=True)
class FilterState:
    """``filter/state/<name>``: a filter's estimate after processing one step.

    ``landmark_cov`` holds each landmark's 2x2 marginal covariance, row-major.
    ``id_source`` (optional, default "truth") says whether ``ids`` are the
    simulator's landmark ids or ids the filter assigned itself ("filter", when
    it associates hidden-id detections on its own).
    ``lost`` (optional, default false): the filter missed steps it could not recover (the history
    did not cover them), so this estimate is not the filter's answer to the whole run; from the
    first lost step on every state says so. ``run`` (optional): the run the filter follows.
    ``stats`` (optional): the filter's counters of the run so far, by name (``gated``, ``readmitted``: the
    readings its outlier gate dropped and re-admitted, :mod:`lmsim_zenoh.filters.gating`).
    """

    step: int
    t: float
    filter: str
    pose: np.ndarray
    pose_cov: np.ndarray  # 3x3
    ids: np.ndarray
    landmarks: np.ndarray  # n x 2
    landmark_cov: np.ndarray  # n x 2 x 2
    id_source: str = "truth"
    lost: bool = False
    run: str | None = None
    stats: dict[str, int] | None = None

    def to_wire(self) -> dict:
        d = {"v": VERSION, "step": int(self.step), "t": float(self.t), "filter": self.filter,
             "pose": _fl(self.pose), "pose_cov": _fl(np.asarray(self.pose_cov).reshape(9)),
             "ids": np.asarray(self.ids, dtype=np.int64).tolist(),
             "landmarks": _fl(np.asarray(self.landmarks).reshape(-1, 2)),
             "landmark_cov": _fl(np.asarray(self.landmark_cov).reshape(-1, 4))}
        if self.id_source != "truth":
            d["id_source"] = self.id_source
        if self.lost:
            d["lost"] = True
        if self.stats:
            d["stats"] = {str(k): int(v) for k, v in self.stats.items()}
        return _with_run(d, self.run)

    @classmethod
    def from_wire(cls, d: dict) -> FilterState:
        ids = _ints(_req(d, "ids"), "ids", lo=0)
        lms = _rows(_req(d, "landmarks"), "landmarks", 2)
        lcov = _rows(_req(d, "landmark_cov"), "landmark_cov", 4)
        _same_len(ids=ids, landmarks=lms, landmark_cov=lcov)
        src = d.get("id_source", "truth")
        if src not in ("truth", "filter"):
            raise DecodeError("'id_source' must be 'truth' or 'filter'")
        lost = d.get("lost", False)
        if not isinstance(lost, bool):
            raise DecodeError("'lost' must be a boolean")
        return cls(_int(d, "step"), _num(d, "t"), _name(d, "filter"), _pose(_req(d, "pose"), bounded=True),
                   _floats(_req(d, "pose_cov"), "pose_cov", 9).reshape(3, 3), ids, lms,
                   lcov.reshape(-1, 2, 2), src, lost, _run(d), _stats(d))


@dataclass(frozen=True)
class FilterSmoothed:
    """``filter/smoothed/<name>``: a smoother's trajectory of steps ``first_step`` .. ``step``, one pose each.

    Published by a filter that smooths (graph SLAM) once it has processed the run's last step (and
    again should it process it again after a restart): the poses of all steps given all the data.
    A run longer than ``MAX_ITEMS`` steps sends its last ``MAX_ITEMS``. ``lost`` and ``run`` as on
    :class:`FilterState`.
    """

    step: int
    t: float
    filter: str
    first_step: int
    poses: np.ndarray  # (step - first_step + 1) x 3
    lost: bool = False
    run: str | None = None

    def to_wire(self) -> dict:
        d = {"v": VERSION, "step": int(self.step), "t": float(self.t), "filter": self.filter,
             "first_step": int(self.first_step), "poses": _fl(np.asarray(self.poses).reshape(-1, 3))}
        if self.lost:
            d["lost"] = True
        return _with_run(d, self.run)

    @classmethod
    def from_wire(cls, d: dict) -> FilterSmoothed:
        step, first = _int(d, "step", lo=1), _int(d, "first_step", lo=1)
        poses = _rows(_req(d, "poses"), "poses", 3)
        if len(poses) != step - first + 1:
            raise DecodeError(f"'poses' has {len(poses)} rows for steps {first}..{step}")
        if np.abs(poses[:, 2]).max() > math.pi + 1e-9:
            raise DecodeError("'poses' has a yaw outside [-pi, pi]")
        if np.abs(poses[:, :2]).max() > MAX_COORD:
            raise DecodeError(f"'poses' has a position beyond +-{MAX_COORD:g} m")
        lost = d.get("lost", False)
        if not isinstance(lost, bool):
            raise DecodeError("'lost' must be a boolean")
        return cls(step, _num(d, "t"), _name(d, "filter"), first, poses, lost, _run(d))


@dataclass(frozen=True)
class Grid:
    """``sim/grid`` (latched): occupancy grid of the square world [-bound, bound]^2.

    ``raw`` and ``inflated`` are row-major uint8 arrays (1 = occupied) of
    ``rows x cols`` cells; row 0 is the top of the map (largest y). Cell (r, c)
    has its centre at x = origin[0] + (c + 0.5) * resolution,
    y = origin[1] + (rows - r - 0.5) * resolution, with origin the world's
    lower-left corner. ``image_png`` is the colour map image for display. ``run`` (optional): the run it
    belongs to.
    """

    rows: int
    cols: int
    resolution: float
    origin: tuple[float, float]
    raw: np.ndarray  # rows x cols bool
    inflated: np.ndarray  # rows x cols bool
    image_png: bytes = b""
    run: str | None = None

    def to_wire(self) -> dict:
        return _with_run({"v": VERSION, "rows": int(self.rows), "cols": int(self.cols),
                          "resolution": float(self.resolution), "origin": _fl(self.origin),
                          "raw": np.ascontiguousarray(self.raw, dtype=np.uint8).tobytes(),
                          "inflated": np.ascontiguousarray(self.inflated, dtype=np.uint8).tobytes(),
                          "image_png": bytes(self.image_png)}, self.run)

    @classmethod
    def from_wire(cls, d: dict) -> Grid:
        rows, cols = _int(d, "rows", lo=1), _int(d, "cols", lo=1)
        if rows * cols > MAX_GRID_CELLS:
            raise DecodeError(f"grid of {rows}x{cols} cells is too large")
        res = _num(d, "resolution")
        if res <= 0:
            raise DecodeError("'resolution' must be positive")
        origin = _floats(_req(d, "origin"), "origin", 2)
        cells = []
        for k in ("raw", "inflated"):
            b = _req(d, k)
            if not isinstance(b, bytes) or len(b) != rows * cols:
                raise DecodeError(f"{k!r} must be {rows * cols} bytes")
            cells.append(np.frombuffer(b, dtype=np.uint8).reshape(rows, cols) != 0)
        png = d.get("image_png", b"")
        if not isinstance(png, bytes):
            raise DecodeError("'image_png' must be bytes")
        return cls(rows, cols, res, (float(origin[0]), float(origin[1])), cells[0], cells[1], png, _run(d))


@dataclass(frozen=True)
class PlanGoal:
    """``plan/goal``: a goal point for the planner (the reference's clicked point).

    ``id`` (optional): the sender's goal number. ``token`` (optional): a word the planner echoes in its
    ``plan/goal_ack``, so the sender knows which of its goals was taken or rejected.
    """

    x: float
    y: float
    id: int | None = None
    token: str | None = None

    def to_wire(self) -> dict:
        return _with_goal_refs({"v": VERSION, "x": float(self.x), "y": float(self.y)}, self.id, self.token)

    @classmethod
    def from_wire(cls, d: dict) -> PlanGoal:
        x, y = _num(d, "x"), _num(d, "y")
        if max(abs(x), abs(y)) > MAX_COORD:
            raise DecodeError(f"goal ({x:g}, {y:g}) beyond +-{MAX_COORD:g} m")
        return cls(x, y, _int(d, "id", default=None), _token(d))


MAX_TOKEN = 64  # characters of a goal's token
MAX_REASON = 300  # characters of a planner's answer


def _token(d: dict, field: str = "token") -> str | None:
    if field not in d:
        return None
    t = d[field]
    if not isinstance(t, str) or len(t) > MAX_TOKEN or not valid_name(t):
        raise DecodeError(f"'{field}' must be 1-{MAX_TOKEN} of {NAME_CHARS}")
    return t


def _with_goal_refs(d: dict, goal_id: int | None, token: str | None) -> dict:
    """``d`` with a goal's optional ``id`` and ``token`` (plan/goal and its answer carry both)."""
    if goal_id is not None:
        d["id"] = int(goal_id)
    if token is not None:
        d["token"] = token
    return d


@dataclass(frozen=True)
class PlanGoalAck:
    """``plan/goal_ack``: a planner's answer to one ``plan/goal``, once its planning core had it: taken
    (``accepted``; ``reason`` "accepted", or "queued" behind the current goal) or rejected (``reason`` why).
    ``x``, ``y``, ``id`` and ``token`` are the goal's. ``planner`` (optional): the answering planner's id, a
    random word per planner process: a sender that gets two answers to one token from different planners
    (one forged) believes neither. ``host`` and ``pid`` (optional): the answering process, as its node token
    ``lmsim/nodes/<name>/<host>/<pid>`` names it, so a sender waits for the answer of each planner it sees
    alive, not only for the first answer (a forger answers at once, a planner on a busy machine later)."""

    x: float
    y: float
    accepted: bool
    reason: str
    id: int | None = None
    token: str | None = None
    planner: str | None = None
    host: str | None = None
    pid: int | None = None

    def to_wire(self) -> dict:
        d = _with_goal_refs({"v": VERSION, "x": float(self.x), "y": float(self.y), "accepted": bool(self.accepted),
                             "reason": self.reason[:MAX_REASON]}, self.id, self.token)
        if self.planner is not None:
            d["planner"] = self.planner
        if self.host is not None and self.pid is not None:
            d["host"], d["pid"] = self.host, int(self.pid)
        return d

    @classmethod
    def from_wire(cls, d: dict) -> PlanGoalAck:
        ok = _req(d, "accepted")
        if not isinstance(ok, bool):
            raise DecodeError("'accepted' must be true or false")
        reason = _str(d, "reason")
        if len(reason) > MAX_REASON:
            raise DecodeError(f"'reason' longer than {MAX_REASON} characters")
        return cls(_num(d, "x"), _num(d, "y"), ok, reason, _int(d, "id", default=None), _token(d),
                   _token(d, "planner"), _token(d, "host"), _int(d, "pid", default=None))


@dataclass(frozen=True)
class PlanPath:
    """``plan/path``: the planner's current path in world coordinates, and its goal.

    ``goals_reached`` (optional): how many goals the planner has reached so far.
    """

    step: int
    t: float
    path: np.ndarray  # n x 2
    goal: tuple[float, float] | None = None
    mode: str = ""
    goals_reached: int | None = None

    def to_wire(self) -> dict:
        d = {"v": VERSION, "step": int(self.step), "t": float(self.t),
             "path": _fl(np.asarray(self.path).reshape(-1, 2))}
        if self.goal is not None:
            d["goal"] = _fl(self.goal)
        if self.mode:
            d["mode"] = self.mode
        if self.goals_reached is not None:
            d["goals_reached"] = int(self.goals_reached)
        return d

    @classmethod
    def from_wire(cls, d: dict) -> PlanPath:
        g = tuple(_floats(d["goal"], "goal", 2).tolist()) if "goal" in d else None
        mode = d.get("mode", "")
        if not isinstance(mode, str):
            raise DecodeError("'mode' must be a string")
        return cls(_int(d, "step"), _num(d, "t"), _rows(_req(d, "path"), "path", 2), g, mode,
                   _int(d, "goals_reached", default=None))


@dataclass(frozen=True)
class Codec:
    key: str
    cls: type

    def decode(self, payload: bytes):
        d = _unpack(payload)
        try:
            return self.cls.from_wire(d)
        except DecodeError:
            raise
        except (TypeError, ValueError, OverflowError) as e:
            raise DecodeError(f"{type(e).__name__}: {e}"[:200]) from None


@dataclass(frozen=True)
class KeySpec:
    """One key of the protocol: its message class, whether it is latched, its history, its schema file.

    ``history``: "" none; "full" the publisher caches every sample (up to its history size) and
    subscribers fetch what they missed (late joiners, restarts, partitions); "last" only the newest
    sample is cached (a restarted follower resumes from it). ``stored``: the publisher also keeps every step
    on disk and serves ``history/<key>`` (a "full" key always does), so a consumer that missed steps of a key
    with only its newest sample cached (a filter's states) fetches them as a filter fetches ``sim/meas``.
    """

    key: str
    cls: type
    latched: bool = False
    history: str = ""
    stored: bool = False

    @property
    def schema(self) -> str:
        """The JSON Schema's file name in schemas/."""
        return self.key.replace("/", "_") + ".json"


# The protocol's keys, in one place: codecs, latched-ness and schema files all come from here.
KEYS: MappingProxyType[str, KeySpec] = MappingProxyType({k.key: k for k in (
    KeySpec(CMD, Cmd), KeySpec(MEAS, Meas, history="full"), KeySpec(TRUTH_POSE, TruthPose, history="full"),
    KeySpec(TRUTH_LANDMARKS, TruthLandmarks, latched=True), KeySpec(TRUTH_INIT, TruthInit, latched=True),
    KeySpec(GRID, Grid, latched=True), KeySpec(FILTER_STATE, FilterState, history="last", stored=True),
    KeySpec(FILTER_SMOOTHED, FilterSmoothed, history="last", stored=True), KeySpec(PLAN_GOAL, PlanGoal),
    KeySpec(PLAN_GOAL_ACK, PlanGoalAck), KeySpec(PLAN_PATH, PlanPath))})
CODECS: MappingProxyType[str, Codec] = MappingProxyType({k: Codec(k, spec.cls) for k, spec in KEYS.items()})
LATCHED: tuple[str, ...] = tuple(k for k, spec in KEYS.items() if spec.latched)


PER_FILTER = (FILTER_STATE, FILTER_SMOOTHED)  # keys with a "/<name>" chunk per filter

# A fleet's robots (lmsim_zenoh.core.fleet): robot k >= 1 has its own copy of each of these keys under
# robot/<k>/ (robot 0 keeps today's keys, so a single robot is a fleet of one). sim/truth/init is per robot
# because it carries the robot's start pose, noise, constraints and sensor; the map, the grid and the node
# tokens are the world's, shared. The one table of which keys are per robot (RobotKeys maps them).
ROBOT = "robot"
MAX_ROBOT = 1023  # the highest robot id (lmsim_zenoh.core.fleet.MAX_ROBOTS robots)
PER_ROBOT = (CMD, MEAS, TRUTH_POSE, TRUTH_INIT, FILTER_STATE, FILTER_SMOOTHED, PLAN_GOAL, PLAN_GOAL_ACK, PLAN_PATH)


def is_per_robot(rel_key: str) -> bool:
    """Whether a relative key (or key pattern such as ``filter/state/*``) is one of a robot's own keys."""
    return any(rel_key == k or rel_key.startswith(k + "/") for k in PER_ROBOT)


def robot_key(rel_key: str, robot: int) -> str:
    """The key of ``rel_key`` for fleet robot ``robot``: ``robot/<id>/<key>`` for a per-robot key and id >= 1,
    else the key itself (robot 0's keys and the shared ones)."""
    return f"{ROBOT}/{robot}/{rel_key}" if robot and is_per_robot(rel_key) else rel_key


def split_robot(rel_key: str) -> tuple[int, str]:
    """``(robot id, key)`` of a relative key: ``robot/3/sim/meas`` is (3, ``sim/meas``), any other key (0, itself).
    A ``robot/...`` key that is not a robot's per-robot key is returned whole (it matches no codec)."""
    if not rel_key.startswith(ROBOT + "/"):
        return 0, rel_key
    _, rid, rest = (rel_key.split("/", 2) + ["", ""])[:3]
    if rid.isdigit() and rid == str(int(rid)) and 1 <= int(rid) <= MAX_ROBOT and is_per_robot(rest):
        return int(rid), rest
    return 0, rel_key


def key_spec(rel_key: str) -> KeySpec:
    """The spec of a relative key; ``filter/state/<name>`` is the filter-state key (so for filter/smoothed);
    a robot's key ``robot/<id>/<key>`` is ``<key>``'s."""
    rel_key = split_robot(rel_key)[1]
    for k in PER_FILTER:
        if rel_key.startswith(k + "/"):
            return KEYS[k]
    try:
        return KEYS[rel_key]
    except KeyError:
        raise KeyError(f"no codec for key {rel_key!r}") from None


def is_latched(rel_key: str) -> bool:
    rel_key = split_robot(rel_key)[1]
    return rel_key in KEYS and KEYS[rel_key].latched


def history_of(rel_key: str) -> str:
    """The history kind of a relative key or key pattern ("" for wildcards over several keys)."""
    rel_key = split_robot(rel_key)[1]
    for k in PER_FILTER:
        if rel_key.startswith(k + "/"):
            return KEYS[k].history
    return KEYS[rel_key].history if rel_key in KEYS else ""


def stored(rel_key: str) -> bool:
    """Whether a publisher of this key keeps every step on disk behind ``history/<key>`` (a wildcard: False)."""
    rel_key = split_robot(rel_key)[1]
    for k in PER_FILTER:
        if rel_key.startswith(k + "/") and "*" not in rel_key:
            return KEYS[k].stored or KEYS[k].history == "full"
    spec = KEYS.get(rel_key)
    return spec is not None and (spec.stored or spec.history == "full")


def codec_for(rel_key: str) -> Codec:
    """The codec of a relative key; ``filter/state/<name>`` uses the filter-state codec."""
    return CODECS[key_spec(rel_key).key]




def encode(msg) -> bytes:
    return _pack(msg.to_wire())


@dataclass(frozen=True)
class Fetch:
    """Steps ``lo``..``hi`` (inclusive) of per-step ``key``, asked of its publisher's history.

    On the wire: a query on ``history/<key>`` whose payload is ``{"v": 1, "from": lo, "to": hi}``;
    the replies are the kept payloads of those steps (the first ``MAX_FETCH`` kept ones), each as
    published on ``key``: a query from a step the history no longer keeps gets its first kept steps.
    A logic returns ``(FETCH, Fetch(...))``; the replies come back to it as ordinary inputs of
    ``key``, then its ``on_fetched(key, Fetched(...), now)``. ``run`` (not on the wire): replies of another run
    (a second sim in the namespace, a filter following it) are ignored.
    """

    key: str
    lo: int
    hi: int
    run: str | None = None

    def query_payload(self) -> bytes:
        return _pack({"v": VERSION, "from": int(self.lo), "to": int(self.hi)})


@dataclass(frozen=True)
class Fetched:
    """The end of a :class:`Fetch`: how many of its steps arrived; ``none``, the ranges of its steps the
    history said it does not keep (they will never come from it); ``answered``, whether the history ended its
    answer (its end-of-answer marker came; False: unreachable, too slow, or cut short: ``count`` says what came
    all the same); ``alive``, whether a history of the key was reachable then (its producer's queryable declared
    and routed); ``last``, the newest step a history said it keeps (its producer's progress; None: not said)."""

    lo: int
    hi: int
    count: int
    none: tuple[tuple[int, int], ...] = ()
    answered: bool = True
    alive: bool = True
    last: int | None = None


MAX_NONE_RANGES = 64  # ranges in one end-of-answer marker (a history has a handful: before it, and its holes)


def history_end_payload(none: list[tuple[int, int]], last: int | None) -> bytes:
    """The end-of-answer marker of a history query, sent as an *error* reply (an old consumer skips errors):
    ``{"v": 1, "none": [[a, b], ...], "last": L}``, the asked-for steps it does not keep and its newest step
    (0: none yet)."""
    return _pack({"v": VERSION, "none": [[int(a), int(b)] for a, b in none[:MAX_NONE_RANGES]],
                  "last": int(last or 0)})


def decode_history_end(payload: bytes) -> tuple[list[tuple[int, int]], int] | None:
    """``(none ranges, last)`` of an end-of-answer marker, or None when the error reply is anything else (the
    queryable refusing a malformed query says why in plain text)."""
    try:
        d = msgpack.unpackb(payload, raw=False, strict_map_key=True, max_array_len=MAX_NONE_RANGES * 2)
    except Exception:  # any text that is not msgpack: not a marker
        return None
    if not isinstance(d, dict) or d.get("v") != VERSION or not isinstance(d.get("none"), list):
        return None
    last = d.get("last", 0)
    out = []
    for r in d["none"][:MAX_NONE_RANGES]:
        if (isinstance(r, list) and len(r) == 2 and all(type(x) is int for x in r) and 1 <= r[0] <= r[1]):
            out.append((r[0], r[1]))
        else:
            return None
    return (out, last) if type(last) is int and last >= 0 else None


def decode_history_query(payload: bytes | None) -> tuple[int, int]:
    """``(lo, hi)`` of a history query (the reply holds its first ``MAX_FETCH`` kept steps); DecodeError if
    malformed."""
    if not payload:
        raise DecodeError("a history query needs a payload {v, from, to}")
    try:
        d = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises several types on garbage
        raise DecodeError(f"not msgpack: {e}") from None
    if not isinstance(d, dict) or d.get("v") != VERSION:
        raise DecodeError("a history query is a map with v = 1")
    lo, hi = d.get("from"), d.get("to")
    if not (type(lo) is int and type(hi) is int) or lo < 1 or hi < lo:
        raise DecodeError("from and to must be integers with 1 <= from <= to")
    return lo, hi


def decode(rel_key: str, payload: bytes):
    """The message of a payload on relative key ``rel_key``; DecodeError if malformed. A per-filter key's
    last chunk must be the payload's ``filter`` (which the decoder checked by the name rule): a state put on
    filter/state/naive that names another filter is forged, not a state of either."""
    spec = key_spec(rel_key)
    msg = CODECS[spec.key].decode(payload)
    rel_key = split_robot(rel_key)[1]
    if spec.key in PER_FILTER and rel_key[len(spec.key) + 1:] != msg.filter:
        raise DecodeError(f"'filter' is not the key's last chunk (a {spec.key}/<name> payload names its own key)")
    return msg


def to_json_compatible(obj: Any) -> Any:
    """A wire dict made JSON-ready (bytes -> base64 strings), for ``lmsim echo`` and schema checks."""
    import base64

    if isinstance(obj, dict):
        return {k: to_json_compatible(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_json_compatible(v) for v in obj]
    if isinstance(obj, bytes):
        return base64.b64encode(obj).decode("ascii")
    return obj

