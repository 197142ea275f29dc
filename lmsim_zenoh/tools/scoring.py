"""Collects truth and filter states during a run and turns them into TUM files and a summary.

Fed with decoded protocol messages (from any thread); no Zenoh import.

A filter's name comes off the wire, so it is a name, never a path: the recorder takes the states only of the
filters the run expects (``filters``: the run plan's; without a plan, up to MAX_FILTERS valid names), never
of a name an output of the run has (RESERVED, ``<name>_smoothed``), and every file it writes is checked to
resolve directly inside its output directory (:func:`output_path`). The states of any other name are counted
by reason (``ignored_states`` in the summary) and dropped, with one warning per name up to NAMED_IGNORED.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from collections import Counter
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from lmsim_zenoh.core import metrics
from lmsim_zenoh.core.sensing import SensorLimits, range_bearing_many, visible
from lmsim_zenoh.runtime.node import Port
from lmsim_zenoh.wire import protocol as P

PATH_POINTS = 20_000  # a filter's path keeps about this many poses (the plot's)
ERROR_BUCKETS = 4096  # the error plot's resolution (the summary's means are exact over every step)
TRUTH_EXACT = 4096  # newest true poses also kept in float64 (scoring); a filter catching up from further back
# is scored against the float32 copy (errors differ from float64 ones in the 7th digit)
RESERVED = ("truth", "summary")  # names of a run's own outputs, never a filter's (nor any "<name>_smoothed")
NAMED_IGNORED = 10  # ignored filter names warned of one by one; then one warning for all further names
QUIET_S = 1.0  # a stream that brought nothing new this long is asked for the steps beyond its newest too
MAX_FILTERS = 64  # filters a recorder without the run plan's list records (then the others are ignored)
STATS = ("gated", "readmitted", "conflicting_meas")  # counters of a filter's state (its stats) in summary.json

log = logging.getLogger("lmsim.recorder")


def reserved_name(name: str) -> bool:
    """Whether a filter of this name would write over another output of the run: truth.tum, summary.*, or
    another filter's <name>_smoothed.tum (compared case-blind: some file systems are)."""
    n = name.casefold()
    return n in RESERVED or n.endswith("_smoothed")


def output_path(out_dir: str | Path, filename: str) -> Path:
    """``out_dir/filename`` resolved; ValueError unless it lies directly inside the resolved ``out_dir`` (a
    name with a path in it, or a symbolic link out of the directory)."""
    root = Path(out_dir).resolve()
    p = (root / filename).resolve()
    if p.parent != root or p.name != filename:
        raise ValueError(f"output {P.printable(filename)!r} resolves outside {root}: not written")
    return p


_INTS = (int, np.integer)


class StepArray:
    """One row of ``width`` values per step, in a growable numpy array with a mask of the steps present:
    a few bytes a step where a dict of arrays costs hundreds (a 100,000-step run stays small)."""

    def __init__(self, width: int, dtype: type = np.float64, capacity: int = 1024) -> None:
        # np.zeros maps pages lazily: a large capacity costs memory only as the steps come
        self._a = np.zeros((capacity, width), dtype)
        self._has = np.zeros(capacity, bool)
        self._n = 0
        self._top = 0

    def __setitem__(self, step: int, row: Any) -> None:
        if step >= len(self._has):
            cap = max(2 * len(self._has), step + 1)
            a = np.zeros((cap, self._a.shape[1]), self._a.dtype)
            a[: len(self._a)] = self._a
            has = np.zeros(cap, bool)
            has[: len(self._has)] = self._has
            self._a, self._has = a, has
        self._n += not self._has[step]
        self._top = max(self._top, step)
        self._a[step] = row
        self._has[step] = True

    def __getitem__(self, step: int) -> np.ndarray:
        if step not in self:
            raise KeyError(step)
        return self._a[step]

    def __contains__(self, step: object) -> bool:
        return isinstance(step, _INTS) and 0 <= step < len(self._has) and bool(self._has[step])

    def __len__(self) -> int:
        return self._n

    def steps(self) -> np.ndarray:
        return np.flatnonzero(self._has)

    def absent(self, lo: int, hi: int) -> np.ndarray:
        """The steps lo..hi not present."""
        if hi < lo:
            return np.zeros(0, np.int64)
        has = np.zeros(hi - lo + 1, bool)
        top = min(hi + 1, len(self._has))
        if top > lo:
            has[: top - lo] = self._has[lo:top]
        return np.flatnonzero(~has) + lo

    def keys(self) -> list[int]:
        return self.steps().tolist()

    def __iter__(self):
        return iter(self.keys())

    def rows(self, steps: np.ndarray) -> np.ndarray:
        return self._a[np.asarray(steps, dtype=np.int64)].astype(np.float64)

    def top(self) -> int:
        """The highest step present (0 when none)."""
        return self._top


class ExactSum:
    """A sum of floats that is exact (Python integers in units of 2**-1100), so the total does not depend on
    the order the values came in: the summary of a run is the same whatever the arrival order of states."""

    SCALE = 1100

    def __init__(self) -> None:
        self._n = 0

    def add(self, x: float) -> None:
        num, den = float(x).as_integer_ratio()  # den is a power of two
        self._n += num << (self.SCALE - den.bit_length() + 1)

    def value(self) -> float:
        return self._n / (1 << self.SCALE)


class ErrorStats:
    """A filter's per-step errors (position, heading, NEES), reduced as they are scored: exact sums for the
    summary's means, the maximum, and per bucket of ``bucket`` steps the largest values (the plot). Memory
    does not grow with the steps (a few bytes per bucket)."""

    def __init__(self, bucket: int = 1, buckets: int = 1024) -> None:
        self.bucket = bucket
        self.n = 0
        self.n_nees = 0
        self.sq, self.pos, self.yaw, self.nees = ExactSum(), ExactSum(), ExactSum(), ExactSum()
        self.max_pos = -math.inf
        self.peaks = StepArray(3, np.float32, capacity=buckets)  # per bucket: max position, |heading|, NEES

    def add(self, step: int, pos: float, yaw: float, nees: float) -> None:
        self.n += 1
        self.sq.add(pos * pos)
        self.pos.add(pos)
        self.yaw.add(abs(yaw))
        self.max_pos = max(self.max_pos, pos)
        if math.isfinite(nees):
            self.n_nees += 1
            self.nees.add(nees)
        b = step // self.bucket
        new = np.array([pos, abs(yaw), nees if math.isfinite(nees) else np.nan], np.float32)
        self.peaks[b] = np.fmax(self.peaks[b], new) if b in self.peaks else new

    def summary(self) -> dict[str, float | None]:
        n = self.n
        return {"ate_rmse": math.sqrt(self.sq.value() / n) if n else None,
                "mean_pos_err": self.pos.value() / n if n else None,
                "max_pos_err": float(self.max_pos) if n else None,
                "mean_abs_heading_err": self.yaw.value() / n if n else None,
                "mean_nees": self.nees.value() / self.n_nees if self.n_nees else None}

    def series(self) -> tuple[np.ndarray, np.ndarray]:
        """(step at each bucket's middle, rows of the bucket's largest position error, |heading| and NEES)."""
        b = self.peaks.steps()
        return b * self.bucket + (self.bucket - 1) / 2, self.peaks.rows(b).reshape(-1, 3)


@dataclass
class _Track:
    """One filter's record. ``seen``: the steps it sent a state for; ``errors``: its errors against the truth
    as they are scored (:class:`ErrorStats`); ``path``: its pose every ``path_every`` steps, for the plot.
    Without a TUM stream (an in-process recorder) ``poses`` keeps every pose, to write the file at the end."""

    seen: StepArray
    errors: ErrorStats
    path: StepArray
    path_every: int = 1
    poses: StepArray | None = None
    waiting: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # state before its truth
    tum: TumStream | None = None
    last: P.FilterState | None = None
    late: int = 0  # steps whose state came only from a history (missed live, caught up)
    lost_steps: int = 0  # steps whose state was marked lost
    lost_from: int | None = None
    recorded: StepArray | None = None  # the pose kept for each step (a second, different state is counted)
    conflicting: int = 0  # second states for a recorded step with another pose (forged: a real one repeats)
    after: ErrorStats | None = None  # the errors of the steps after the last goal was reached (a run that ran on)
    t_last: float = 0.0  # when its last new state came (monotonic)


class TumStream:
    """A TUM file written as the run goes: one line per step in step order (a step that comes early waits
    for the ones before it; a repeated step is skipped), up to ``max_step``."""

    def __init__(self, path: Path, dt: float, max_step: int) -> None:
        # O_NOFOLLOW: the path was resolved inside the output directory; a link put there since is not followed
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_NOFOLLOW", 0), 0o666)
        self._fh = os.fdopen(fd, "w")
        self._dt, self._max = dt, max_step
        self._next = 1
        self._early: dict[int, np.ndarray] = {}

    def add(self, step: int, pose: np.ndarray) -> None:
        if step < self._next or step > self._max:
            return
        self._early[step] = pose
        while (p := self._early.pop(self._next, None)) is not None:
            self._fh.write(metrics.tum_line(self._next * self._dt, p))
            self._next += 1

    def close(self) -> None:
        """Write what still waits (after a step that never came), in order, and close."""
        for step in sorted(self._early):
            self._fh.write(metrics.tum_line(step * self._dt, self._early[step]))
        self._early.clear()
        self._fh.close()


def _absent(have: StepArray | None, hi: int) -> np.ndarray:
    """The steps 1..hi not in ``have`` (all of them for None)."""
    return np.arange(1, hi + 1) if have is None else have.absent(1, hi)


def laps_around(xy: np.ndarray, centre: tuple[float, float] = (0.0, 0.0)) -> float:
    """Signed turns of the path around ``centre`` (the world's centre: the track course loops around it):
    positive counter-clockwise, negative clockwise."""
    if len(xy) < 2:
        return 0.0
    a = np.unwrap(np.arctan2(xy[:, 1] - centre[1], xy[:, 0] - centre[0]))
    return float((a[-1] - a[0]) / (2 * np.pi))


class Recorder:
    """What a headless run keeps; ``INPUTS`` are the keys it is fed (the demo subscribes to them)."""

    # Live, not from the history: the recorder runs before the nodes it records (the demo starts them).
    INPUTS: tuple[Port, ...] = (Port(P.TRUTH_INIT), Port(P.TRUTH_LANDMARKS), Port(P.GRID),
                                Port(P.TRUTH_POSE, live=True), Port(f"{P.FILTER_STATE}/*", live=True),
                                Port(f"{P.FILTER_SMOOTHED}/*", live=True), Port(P.PLAN_PATH))

    def __init__(self, out_dir: str | Path | None = None, steps: int | None = None,
                 expect_smoothed: tuple[str, ...] = (), filters: tuple[str, ...] | None = None,
                 goals: int = 0) -> None:
        """With ``out_dir`` (and the run's ``steps``), TUM files are written there as the run goes.

        ``expect_smoothed``: filters that should send ``filter/smoothed/<name>`` at the end of the run; the
        summary says ``"smoothed": "missing"`` for one that did not. ``filters``: the filters the run has
        (the run plan's): the states and smoothed trajectories of any other name are ignored and counted;
        None: any name the rules allow, up to MAX_FILTERS. ``goals``: how many goals the run's planner was given;
        the step it reached the last one at ends the goal part of the run (``goals_done_step``): the errors of
        the steps after it are summed apart (``after_goals`` in the summary)."""
        expected = (*(filters or ()), *expect_smoothed)
        bad = [n for n in expected if not P.valid_name(n) or reserved_name(n)]
        if bad:
            raise ValueError(f"filter name(s) {', '.join(map(repr, bad))} cannot be recorded: a name is 1-"
                             f"{P.MAX_NAME} of {P.NAME_CHARS}, and none of {', '.join(RESERVED)} or <x>_smoothed")
        self._lock = threading.Lock()
        self.expected: frozenset[str] | None = frozenset(expected) if filters is not None else None
        self.ignored: Counter[str] = Counter()  # states and smoothed trajectories not recorded, by reason
        self._ignored_names: list[str] = []  # the first NAMED_IGNORED names ignored (each warned of once)
        self._ignored_more = False  # further names were ignored too (one warning for them all)
        self.expect_smoothed = tuple(expect_smoothed)
        self.smoothed: dict[str, P.FilterSmoothed] = {}
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.steps_max = steps
        self.init: P.TruthInit | None = None
        self.landmarks: P.TruthLandmarks | None = None
        self.grid: P.Grid | None = None
        # With TUM files written as the run goes, the truth is kept in float32 (the plot, laps, summary
        # distances) and the newest TRUTH_EXACT steps also in float64, for scoring the states as they come.
        cap = steps + 1 if steps else 1024  # the run's length when known: no copies as the arrays fill
        self.truth = StepArray(3, np.float32 if self.out_dir is not None and steps is not None else np.float64,
                               capacity=cap)
        self._exact = np.zeros((TRUTH_EXACT, 3))  # ring: row step % TRUTH_EXACT
        self._exact_step = np.full(TRUTH_EXACT, -1, np.int64)
        self.truth_tum: TumStream | None = None
        self.collisions = 0
        self.filters: dict[str, _Track] = {}
        self.first_time: float | None = None
        self.last_time: float | None = None
        self.plan_paths = 0
        self.last_goal: tuple[float, float] | None = None
        self.goals_reached = 0
        self.reached_at: list[tuple[int, tuple[float, float] | None]] = []  # (step, goal) per goal reached
        self.goals_total = goals
        self.goals_done_step: int | None = None
        self._handlers = self._handler_table()
        self._written = False  # write() closed the TUM streams
        self._t_truth = 0.0  # when the last new true pose came live (monotonic)
        self._live = True  # the message being taken came live (not from a history)

    def on_message(self, key: str, msg: Any) -> None:
        self._take(key, msg, True)

    def on_fetched(self, key: str, msg: Any) -> None:
        """A message fetched from a history (it does not make its stream look live: see :meth:`lacking`)."""
        self._take(key, msg, False)

    def _take(self, key: str, msg: Any, live: bool) -> None:
        now = time.monotonic()
        spec = P.key_spec(key).key
        handler = self._handlers.get(spec)
        with self._lock:
            if self._written:  # the files are finished: what still arrives (the nodes are stopping) is not kept
                return
            if spec in P.PER_FILTER and not self._admit(msg.filter, key, spec):
                return
            self._live = live
            if handler is not None:
                handler(msg, now)
            self.last_time = now

    def _admit(self, name: str, key: str, spec: str) -> bool:
        """Whether the states (or smoothed trajectory) of filter ``name`` on ``key`` are recorded; if not,
        counted by reason and, the first time for each of the first NAMED_IGNORED names, warned of."""
        known = self.filters if spec == P.FILTER_STATE else self.smoothed
        if name in known and key[len(spec) + 1:] == name:  # (the usual case: a filter already recorded)
            return True
        reason = self._refusal(name, key, spec, known)
        if reason is None:
            return True
        self.ignored[reason] += 1
        shown = P.printable(name, P.MAX_NAME)
        if shown in self._ignored_names:
            return False
        if len(self._ignored_names) < NAMED_IGNORED:
            self._ignored_names.append(shown)
            log.warning("ignoring filter %r on %s (%s): not recorded; summary.json counts it in ignored_states",
                        shown, P.printable(key), reason.replace("_", " "))
        elif not self._ignored_more:
            self._ignored_more = True
            log.warning("ignoring further filter names too, not named one by one (%d named so far); summary.json "
                        "counts them in ignored_states", NAMED_IGNORED)
        return False

    def _refusal(self, name: str, key: str, spec: str, known: dict) -> str | None:
        """Why the states of ``name`` on ``key`` are not recorded (a reason of ``ignored_states``), or None."""
        if key[len(spec) + 1:] != name:  # decoded from the bus this cannot be (protocol.decode)
            return "key_mismatch"
        if not P.valid_name(name):
            return "invalid_name"
        if reserved_name(name):
            return "reserved_name"
        if self.expected is not None and name not in self.expected:
            return "unexpected_filter"
        if self.expected is None and len(known) >= MAX_FILTERS:
            return "too_many_filters"
        if self.out_dir is not None and not self._inside(name):
            return "outside_out"
        return None

    def _inside(self, name: str) -> bool:
        try:
            for f in (f"{name}.tum", f"{name}_smoothed.tum"):
                output_path(self.out_dir, f)
        except ValueError:
            return False
        return True

    def note_ignored(self, reason: str, n: int) -> None:
        """Count ``n`` payloads dropped before they reached the recorder (the bus's malformed filter states)."""
        if n:
            with self._lock:
                self.ignored[reason] += n

    def _handler_table(self) -> dict[str, Any]:
        return {P.TRUTH_POSE: self._on_truth, P.FILTER_STATE: self._on_state, P.PLAN_PATH: self._on_path,
                P.TRUTH_INIT: self._on_init, P.FILTER_SMOOTHED: self._on_smoothed,
                P.TRUTH_LANDMARKS: lambda m, _: self._foreign(m.run, 0) or setattr(self, "landmarks", m),
                P.GRID: lambda m, _: self._foreign(m.run, 0) or setattr(self, "grid", m)}

    def _on_init(self, msg: P.TruthInit, now: float) -> None:
        if self.init is None or msg.run == self.init.run:  # follow one run (a restarted sim resumes it)
            self.init = msg
            self._open_streams()

    def _open_streams(self) -> None:
        """The TUM streams that waited for sim/truth/init (their dt), with every step that came before it.
        (The init can come late: a sim that starts stepping at once, as the composed sim and tour do, puts
        poses before its latched init has reached a subscriber that was waiting for it.)"""
        if self.truth_tum is None and (tum := self._tum("truth")) is not None:
            self.truth_tum = tum
            for s in self.truth.steps().tolist():
                tum.add(s, self.truth_at(s))
        for name, tr in self.filters.items():
            if tr.tum is None and tr.poses is not None and (tum := self._tum(name)) is not None:
                st = tr.poses.steps()
                for s, pose in zip(st.tolist(), tr.poses.rows(st), strict=True):
                    tum.add(s, pose)
                tr.tum, tr.poses = tum, None

    def _foreign(self, run: str | None, step: int) -> bool:
        """A payload of another run, or a step far beyond the newest truth (not to be recorded)."""
        other = run is not None and self.init is not None and self.init.run is not None and run != self.init.run
        return other or step > self.truth.top() + P.MAX_AHEAD  # further beyond the newest truth: forged

    def _tum(self, name: str) -> TumStream | None:
        if self.out_dir is None or self.steps_max is None or self.init is None:
            return None
        self.out_dir.mkdir(parents=True, exist_ok=True)
        return TumStream(output_path(self.out_dir, f"{name}.tum"), self.init.dt, self.steps_max)

    def _on_truth(self, msg: P.TruthPose, now: float) -> None:
        if self._foreign(msg.run, msg.step):
            return
        if self.first_time is None:
            self.first_time = now
        first = msg.step not in self.truth
        if first and self._live:
            self._t_truth = now
        self.truth[msg.step] = msg.pose
        self._exact[msg.step % TRUTH_EXACT] = msg.pose
        self._exact_step[msg.step % TRUTH_EXACT] = msg.step
        if first:
            if self.truth_tum is not None:
                self.truth_tum.add(msg.step, msg.pose)
            for tr in self.filters.values():  # states that came before their truth
                if msg.step in tr.waiting:
                    self._score(tr, msg.step, *tr.waiting.pop(msg.step))
        if msg.collisions is not None:
            self.collisions = max(self.collisions, msg.collisions)

    def _on_state(self, msg: P.FilterState, now: float) -> None:
        if self._foreign(msg.run, msg.step):
            return
        tr = self.filters.get(msg.filter)
        if tr is None:
            tr = self.filters[msg.filter] = self._track(msg.filter)
        if msg.step > 0 and msg.step not in tr.seen:
            self._first_state(tr, msg, now)
        elif msg.step > 0 and not np.array_equal(tr.recorded[msg.step], msg.pose):
            # The first state of a step is kept (deterministic); a filter that repeats a step (a restart)
            # repeats it bit for bit, so a different one is forged under the filter's name, or the kept one was.
            tr.conflicting += 1
            if tr.conflicting == 1 or tr.conflicting % 1000 == 0:
                log.warning("filter/state/%s: %d state(s) for a step already recorded with another pose (forged "
                            "under its name?); the first state of each step is kept; summary.json counts them in "
                            "conflicting_states", msg.filter, tr.conflicting)
        if tr.last is None or msg.step >= tr.last.step:
            tr.last = msg

    def _first_state(self, tr: _Track, msg: P.FilterState, now: float) -> None:
        """A filter's first state for a step: counted (late, lost), kept (path, poses, TUM) and scored, now or
        when the step's truth comes."""
        if not self._live:
            tr.late += 1
        if msg.lost:
            tr.lost_steps += 1
            tr.lost_from = msg.step if tr.lost_from is None else min(tr.lost_from, msg.step)
        tr.seen[msg.step] = ()
        if self._live:
            tr.t_last = now
        tr.recorded[msg.step] = msg.pose
        if msg.step % tr.path_every == 0:
            tr.path[msg.step // tr.path_every] = msg.pose
        if tr.poses is not None:
            tr.poses[msg.step] = msg.pose
        if tr.tum is not None:
            tr.tum.add(msg.step, msg.pose)
        if msg.step in self.truth:
            self._score(tr, msg.step, msg.pose, msg.pose_cov)
        else:
            tr.waiting[msg.step] = (msg.pose, msg.pose_cov)

    def _track(self, name: str) -> _Track:
        tum = self._tum(name)
        n = self.steps_max
        cap = n + 1 if n else 1024
        every = max(1, -(-n // PATH_POINTS)) if n else 1
        bucket = max(1, -(-n // ERROR_BUCKETS)) if n else 1
        return _Track(StepArray(0, np.uint8, capacity=cap), ErrorStats(bucket, cap // bucket + 1),
                      StepArray(3, np.float32, capacity=cap // every + 1), every,
                      None if tum is not None else StepArray(3, capacity=cap), tum=tum,
                      recorded=StepArray(3, capacity=cap))

    def path_of(self, name: str) -> np.ndarray:
        """A filter's path for the plot: its pose every ``path_every`` steps, and its last one."""
        tr = self.filters[name]
        rows = tr.path.rows(tr.path.steps()).reshape(-1, 3)
        return np.vstack([rows, tr.last.pose]) if tr.last is not None and tr.last.step > 0 else rows

    def _on_smoothed(self, msg: P.FilterSmoothed, now: float) -> None:
        if self._foreign(msg.run, msg.step):
            return
        old = self.smoothed.get(msg.filter)
        if old is None or msg.step >= old.step:  # a restarted filter's second answer replaces the first
            self.smoothed[msg.filter] = msg

    def smoothed_missing(self) -> list[str]:
        """The expected smoothed trajectories not received yet."""
        with self._lock:
            return [n for n in self.expect_smoothed if n not in self.smoothed]

    def _smoothed_steps(self, msg: P.FilterSmoothed, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """(steps, poses) of a smoothed trajectory within 1..``steps``."""
        st = np.arange(msg.first_step, msg.step + 1)
        keep = st <= steps
        return st[keep], msg.poses[keep]

    def _smoothed_summary(self, name: str, steps: int) -> dict[str, Any]:
        msg = self.smoothed.get(name)
        if msg is None:
            return {"smoothed": "missing", "smoothed_ate_rmse": None, "smoothed_steps": 0}
        st, poses = self._smoothed_steps(msg, steps)
        has = np.array([int(s) in self.truth for s in st], dtype=bool)
        m: dict[str, Any] = {"smoothed": "received", "smoothed_steps": int(has.sum()), "smoothed_ate_rmse": None,
                             "smoothed_lost": msg.lost}
        if has.any():
            pos, _ = metrics.pose_errors(self.truth.rows(st[has]), poses[has])
            m["smoothed_ate_rmse"] = float(np.sqrt(np.mean(pos**2)))
        return m

    def _score(self, tr: _Track, step: int, pose: np.ndarray, cov: np.ndarray) -> None:
        if self.steps_max is None or step <= self.steps_max:
            errors = tr.errors
            if self.goals_done_step is not None and step > self.goals_done_step:
                if tr.after is None:
                    tr.after = ErrorStats(tr.errors.bucket, 16)
                errors = tr.after
            errors.add(step, *metrics.step_errors(self.truth_at(step), pose, cov))

    def truth_at(self, step: int) -> np.ndarray:
        """The true pose of ``step`` as the sim sent it (float64) while it is recent, else as kept."""
        i = step % TRUTH_EXACT
        return self._exact[i].copy() if self._exact_step[i] == step else self.truth[step].astype(np.float64)

    def _on_path(self, msg: P.PlanPath, now: float) -> None:
        self.plan_paths += 1
        if msg.goals_reached is not None and msg.goals_reached > self.goals_reached:
            self.goals_reached = msg.goals_reached
            self.reached_at.append((msg.step, self.last_goal))  # before a queued next goal replaces it
            if self.goals_total and self.goals_reached >= self.goals_total and self.goals_done_step is None:
                self.goals_done_step = msg.step
        if msg.goal is not None and msg.mode != "local":  # a local target is not a user's goal
            self.last_goal = msg.goal

    def lacking(self, now: float, quiet_s: float = QUIET_S) -> dict[str, np.ndarray]:
        """The steps 1..``steps`` of each per-step key the run needs and the recorder has not received, by key
        (``sim/truth/pose``, ``filter/state/<name>`` of each filter of the run, ``filter/smoothed/<name>``): the
        holes below the newest step received, and the steps beyond it too once that stream has been quiet for
        ``quiet_s`` (a filter merely behind is not asked for what it has not computed yet). What a consumer
        asks the histories for (:class:`~lmsim_zenoh.runtime.catchup.CatchUp`)."""
        n = self.steps_max
        if n is None:
            return {}
        out: dict[str, np.ndarray] = {}
        with self._lock:
            if self._written or self.init is None or not (self.truth or self.filters):
                return {}  # the run has not begun: nothing to ask for yet
            top = min(self.truth.top(), n)
            quiet = now - self._t_truth >= quiet_s
            if (miss := _absent(self.truth, n if quiet else top)).size:
                out[P.TRUTH_POSE] = miss
            names = sorted(self.expected - set(self.expect_smoothed) if self.expected is not None else self.filters)
            for name in names:
                tr = self.filters.get(name)
                mine = min(tr.seen.top(), n) if tr is not None else 0
                far = top if tr is None or now - tr.t_last >= quiet_s else mine
                if (miss := _absent(tr.seen if tr is not None else None, max(mine, far))).size:
                    out[f"{P.FILTER_STATE}/{name}"] = miss
            if top >= n and quiet:
                for name in self.expect_smoothed:
                    if name not in self.smoothed:
                        out[f"{P.FILTER_SMOOTHED}/{name}"] = np.array([n])
        return out

    def quiet(self, now: float, quiet_s: float = QUIET_S) -> bool:
        """Whether neither the truth nor any filter brought a new step for ``quiet_s``."""
        with self._lock:
            return now - max([self._t_truth, *(t.t_last for t in self.filters.values())]) >= quiet_s

    def received(self) -> int:
        """True poses and filter states received so far (the run's progress, holes filled from a history too)."""
        with self._lock:
            return len(self.truth) + sum(len(t.seen) for t in self.filters.values()) + len(self.smoothed)

    def progress(self) -> tuple[int, dict[str, int]]:
        """Highest truth step and each filter's highest step."""
        with self._lock:
            return (self.truth.top(),
                    {n: (t.last.step if t.last else 0) for n, t in self.filters.items()})

    def complete(self, steps: int, expected_filters: int = 0) -> bool:
        top, fs = self.progress()
        return top >= steps and len(fs) >= expected_filters and all(s >= steps for s in fs.values())

    def true_landmarks_seen(self) -> int | None:
        """How many true landmarks the vehicle detected (the sim's own visibility test on the true path)."""
        if self.landmarks is None or self.init is None or not self.truth:
            return None
        lim = self.init.sensor or SensorLimits()
        seen = np.zeros(len(self.landmarks.ids), bool)
        steps = self.truth.steps()
        chunk = max(1, (1 << 16) // max(1, seen.size))  # 65,536 pairs a block: well under 1 MB per temporary
        for k in range(0, len(steps), chunk):
            r, b = range_bearing_many(self.truth.rows(steps[k:k + chunk]), self.landmarks.xy)
            seen |= visible(r, b, lim).any(axis=0)
        return int(seen.sum())

    def rate(self, steps: int | None = None) -> tuple[int, float, float | None]:
        """(true poses in steps 1..steps, seconds from the first to the last one seen, steps/s): the run's rate,
        without the nodes' start-up (the one steps/s figure of summary.json and the demo's progress line)."""
        with self._lock:
            ts = self.truth.steps()
            n = int(((ts >= 1) & (ts <= (steps if steps is not None else ts.max(initial=0)))).sum())
            wall = (self.last_time - self.first_time) if self.first_time and self.last_time else 0.0
        return n, wall, (n / wall if wall > 0 else None)

    def _filter_summary(self, name: str, tr: _Track, n_truth: int, steps: int) -> dict[str, Any]:
        """One filter's summary.json entry (the caller holds the lock)."""
        e = tr.errors
        m: dict[str, Any] = {"steps": e.n, **e.summary(),
                             "late_steps": tr.late,
                             "missing_steps": n_truth - e.n - (tr.after.n if tr.after is not None else 0),
                             "lost": tr.lost_from is not None, "lost_steps": tr.lost_steps,
                             "lost_from_step": tr.lost_from,
                             # forgery under the filter's name is detected, not prevented (docs/security.md)
                             "conflicting_states": tr.conflicting,
                             # states of steps the sim never executed (forged ahead of it, within MAX_AHEAD)
                             "states_without_truth": len(tr.waiting)}
        last = tr.last
        m["landmarks_seen"] = int(len(last.ids)) if last is not None else 0
        m["landmark_rmse"] = None
        if last is not None and self.landmarks is not None and len(last.ids):
            m["landmark_rmse"] = metrics.landmark_rmse(self.landmarks.ids, self.landmarks.xy, last.ids,
                                                       last.landmarks, by_id=last.id_source == "truth")
        if last is not None and last.stats:  # the filter's own counters, as its last state gives them
            m.update({k: last.stats[k] for k in STATS if k in last.stats})
        if tr.after is not None:  # the run went on after its last goal: that part apart
            m["after_goals"] = {"steps": tr.after.n, **tr.after.summary()}
        if name in self.smoothed or name in self.expect_smoothed:
            m.update(self._smoothed_summary(name, steps))
        return m

    def summary(self, steps: int, seed: int | None, extra: dict | None = None) -> dict:
        n, wall, rate = self.rate(steps)
        with self._lock:
            n_truth = n
            out: dict[str, Any] = {"steps": n_truth, "seed": seed, "wall_s": round(wall, 4),
                                   "steps_per_s": round(rate, 1) if rate is not None else None,
                                   "filters": {}}
            for name, tr in sorted(self.filters.items()):
                out["filters"][name] = self._filter_summary(name, tr, n_truth, steps)
            for name in self.expect_smoothed:  # a smoother that never sent a state either
                out["filters"].setdefault(name, self._smoothed_summary(name, steps))
        out["true_landmarks"] = int(len(self.landmarks.ids)) if self.landmarks is not None else None
        out.update(self._source())
        out["true_landmarks_seen"] = self.true_landmarks_seen()
        if self.grid is not None:
            out["collisions"] = self.collisions
        with self._lock:
            if self.plan_paths:  # laps and goals describe a planner's run; a tour's laps would mean nothing
                out.update(self._plan_summary(steps))
        with self._lock:
            out["ignored_states"] = dict(sorted(self.ignored.items()))  # by reason; {} for a clean run
            if self._ignored_names:
                out["ignored_filters"] = list(self._ignored_names) + (["..."] if self._ignored_more else [])
        if extra:
            out.update(extra)
        return out

    def _source(self) -> dict[str, Any]:
        """A recorded run's summary entries: where it comes from and the noise it announced."""
        init = self.init
        if init is None or init.source is None:
            return {}
        out: dict[str, Any] = {"source": dict(init.source)}
        if init.noise is not None:
            out["noise"] = {f.name: getattr(init.noise, f.name) for f in fields(init.noise)}
        return out

    def _plan_summary(self, steps: int) -> dict[str, Any]:
        """Laps and goals (under the lock)."""
        out: dict[str, Any] = {}
        ts = self.truth.steps()
        truth = self.truth.rows(ts[ts <= steps]).reshape(-1, 3)
        if self.init is not None and len(truth):
            truth = np.vstack([self.init.pose, truth])
        out["laps"] = round(laps_around(truth[:, :2]), 3) if len(truth) else 0.0
        out["goals_reached"] = self.goals_reached
        if self.goals_total:
            out["goals_given"] = self.goals_total
            out["goals_done_step"] = self.goals_done_step
        out["last_goal"] = list(self.last_goal) if self.last_goal else None
        out["final_goal_dist"] = (round(float(np.hypot(*(truth[-1, :2] - self.last_goal))), 4)
                                  if self.last_goal and len(truth) else None)
        # The true distance to each goal at the step the planner declared it reached.
        out["reached_goal_dists"] = [
            round(float(np.hypot(*(self.truth[s][:2] - np.asarray(g)))), 4)
            for s, g in self.reached_at if g is not None and s in self.truth]
        return out

    def write(self, out_dir: str | Path, steps: int, seed: int | None, extra: dict | None = None) -> dict:
        """Finish truth.tum and <filter>.tum in ``out_dir`` (written as the run went when the recorder was
        made with that directory, else now), write summary.json; returns the summary."""
        d = Path(out_dir)
        d.mkdir(parents=True, exist_ok=True)
        dt = self.init.dt if self.init else 0.05
        with self._lock:
            streamed = self.out_dir is not None and self.out_dir.resolve() == d.resolve()
            self._written = streamed  # a stream closed here must not be written to again
            if streamed:
                for stream in [self.truth_tum, *(tr.tum for tr in self.filters.values())]:
                    if stream is not None:
                        stream.close()
            if not streamed or self.truth_tum is None:
                ts = self.truth.steps()
                ts = ts[(ts >= 1) & (ts <= steps)]
                rows = np.array([self.truth_at(s) for s in ts.tolist()]).reshape(-1, 3)  # float64 while recent
                metrics.write_tum(output_path(d, "truth.tum"), ts * dt, rows)
            for name, tr in self.filters.items():
                if (not streamed or tr.tum is None) and tr.poses is not None:  # the same text as a stream
                    st = tr.poses.steps()
                    st = st[(st >= 1) & (st <= steps)]
                    metrics.write_tum(output_path(d, f"{name}.tum"), st * dt, tr.poses.rows(st))
            for name, msg in self.smoothed.items():
                st, poses = self._smoothed_steps(msg, steps)
                metrics.write_tum(output_path(d, f"{name}_smoothed.tum"), st * dt, poses)
        summary = self.summary(steps, seed, extra)
        output_path(d, "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        return summary
