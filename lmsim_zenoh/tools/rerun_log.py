"""Rerun logging of a simulation: truth, each filter's estimate, errors and node events.

Pure logic, no Zenoh: :class:`SimViewer` takes decoded protocol messages and logs
them to a ``rr.RecordingStream``. ``push`` is cheap and thread-safe (Zenoh
callbacks call it); ``drain`` runs on the main thread and processes everything
queued since the last call:

* every truth pose and every filter state is logged (poses, trajectory segments,
  error series); the heavy frame (the pose's covariance ellipse, estimated
  landmarks with their ellipses, measurement rays) for the steps that are
  multiples of ``every`` (10 by default: 2 frames/s at 20 steps/s), whatever the
  batches, so a headless recording draws them as regularly as a live one;
* the rows of each entity are held and sent together, as one ``send_columns``
  per entity every ``batch_s`` seconds (or BATCH_ROWS rows): a recording has a
  few chunks per entity and second instead of one per entity and step (a chunk
  carries its schema: ~1.5 KB), and the viewer keeps up at thousands of steps/s;
* what does not change is logged once, ``static=True``: the y-flip, the true
  map, the grid and every entity's colours and radii.

Entity tree (the world is y-up: ``world`` carries a static y-flip)::

    world/grid                   occupancy map image, in metres, beneath everything (static)
    world/landmarks/true         true landmarks labelled by id (static)
    world/truth/{pose,path}      true pose (arrow) and trajectory (one segment per step)
    world/meas/rays              detections of the current step, from the true pose
    world/filters/<f>/{pose,path,cov,landmarks,landmark_cov}
    world/plan/{path,goal}
    errors/{position,heading,nees,landmarks}/<f>
    stats/{steps_per_s,skipped_frames}
    log                          node joined/left, decode errors, step gaps
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from lmsim_zenoh.core import metrics
from lmsim_zenoh.core.geometry import VIEW_SCALE_XY, WORLD_BOUND
from lmsim_zenoh.tools.report import PALETTE, ellipse_strips, grid_rgb
from lmsim_zenoh.wire import protocol as P

log = logging.getLogger("lmsim.viewer")

TRUTH_COLOR = (60, 220, 60)
TRUE_LANDMARK_COLOR = (250, 250, 250)
RAY_COLOR = (255, 230, 80, 160)
PLAN_COLOR = (0, 255, 255)
QUEUE_MAX = 100_000  # samples held per stream before the oldest are dropped (counted as skipped)
EVERY = 10  # the heavy frame is drawn for the steps that are multiples of this
BATCH_S = 1.0  # seconds between two send_columns of an entity (what a live view lags behind at most)
BATCH_ROWS = 20_000  # rows held over all entities before they are sent whatever the time
MAX_ELLIPSES = 5_000  # landmark ellipses drawn per frame at most
ARROW_LEN = 0.6
TRUTH_KEEP = 20_000  # truth poses kept for matching filter states to the truth of the same step
TIMELINES = ("step", "sim_time")
WORLD_VIEW = "World (truth and estimates)"  # the 2D view; its origin is the root (see VIEW_SCALE_XY)
METRICS = ("position", "heading", "nees", "landmarks")
MAX_TRACKS = 32  # filters drawn at most (each has its entities, colour and blueprint entry): the states of
# further names (anyone on the bus can put filter/state/<name>) are counted in ``untracked``, not drawn


def _heading_vectors(poses: np.ndarray, length: float = ARROW_LEN) -> np.ndarray:
    return length * np.column_stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])])


def _segments(prev: np.ndarray | None, xy: np.ndarray) -> np.ndarray:
    """One 2-point strip per step: from the previous position to this one."""
    starts = np.vstack([xy[:1] if prev is None else prev[None, :2], xy[:-1]])
    return np.stack([starts, xy], axis=1)


@dataclass
class ViewerOptions:
    n_sigma: float = 2.0  # covariance ellipses at this many standard deviations
    every: int = EVERY  # heavy frames (ellipses, estimated landmarks, rays) on the steps that are multiples of this
    batch_s: float = BATCH_S  # per-entity rows sent together at most this often (0: at every drain)


def _cat(parts: list[np.ndarray], shape: tuple[int, ...]) -> np.ndarray:
    return np.concatenate(parts) if parts else np.zeros((0, *shape))


class _Batch:
    """The rows of one entity waiting for their ``send_columns``: blocks of rows, each block a tuple of arrays
    (one per component, first axis the rows), or, ``variable``, each block one row of ``len(block[0])``
    instances (a frame's landmarks, ellipses or rays)."""

    def __init__(self, build: Callable[[list[tuple]], rr.ComponentColumnList], variable: bool = False) -> None:
        self.build = build
        self.variable = variable
        self.steps: list[np.ndarray] = []
        self.ts: list[np.ndarray] = []
        self.blocks: list[tuple] = []
        self.rows = 0

    def add(self, steps: np.ndarray, ts: np.ndarray, *block) -> None:
        self.steps.append(np.asarray(steps, dtype=np.int64).reshape(-1))
        self.ts.append(np.asarray(ts, dtype=float).reshape(-1))
        self.blocks.append(block)
        self.rows += len(self.steps[-1])

    def send(self, rec: rr.RecordingStream, path: str) -> None:
        if not self.rows:
            return
        steps, ts, blocks = self.steps, self.ts, self.blocks
        self.steps, self.ts, self.blocks, self.rows = [], [], [], 0  # sent or not: a bad row is not tried again
        idx = [rr.TimeColumn("step", sequence=np.concatenate(steps)),
               rr.TimeColumn("sim_time", duration=np.concatenate(ts))]
        cols = self.build(blocks)
        if self.variable:
            cols = cols.partition([len(b[0]) for b in blocks])
        rec.send_columns(path, idx, cols)


def _arrows(blocks: list[tuple]) -> rr.ComponentColumnList:
    return rr.Arrows2D.columns(origins=_cat([b[0] for b in blocks], (2,)), vectors=_cat([b[1] for b in blocks], (2,)))


def _strips(blocks: list[tuple]) -> rr.ComponentColumnList:
    """One strip per row (trajectory segments, pose ellipses) or, variable, a row's strips (landmark ellipses)."""
    return rr.LineStrips2D.columns(strips=list(_cat([b[0] for b in blocks], (2, 2))))


def _labelled_strips(blocks: list[tuple]) -> rr.ComponentColumnList:
    return rr.LineStrips2D.columns(strips=list(_cat([b[0] for b in blocks], (2, 2))),
                                   labels=[x for b in blocks for x in b[1]])


def _points(blocks: list[tuple]) -> rr.ComponentColumnList:
    return rr.Points2D.columns(positions=_cat([b[0] for b in blocks], (2,)), labels=[x for b in blocks for x in b[1]])


def _scalars(blocks: list[tuple]) -> rr.ComponentColumnList:
    return rr.Scalars.columns(scalars=_cat([b[0] for b in blocks], ()))


@dataclass
class DrainStats:
    truth: int = 0
    states: int = 0
    frames: int = 0
    skipped: int = 0


@dataclass
class _Track:
    """One filter's display state."""

    name: str
    color: tuple[int, int, int]
    last_step: int | None = None
    last_xy: np.ndarray | None = None
    pending: list[P.FilterState] = field(default_factory=list)  # states waiting for their step's truth
    poses: int = 0


class SimViewer:
    """Logs decoded protocol messages to a Rerun recording. See the module docstring."""

    def __init__(self, rec: rr.RecordingStream, options: ViewerOptions | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.rec = rec
        self.opt = options or ViewerOptions()
        self._clock = clock
        self._truth_q: deque[P.TruthPose] = deque(maxlen=QUEUE_MAX)
        self._meas_q: deque[P.Meas] = deque(maxlen=QUEUE_MAX)
        self._state_q: deque[P.FilterState] = deque(maxlen=QUEUE_MAX)
        self._misc_q: deque[Any] = deque(maxlen=1000)
        self._path_goal: tuple[float, float] | None = None  # the goal of the last plan/path
        self._events: deque[tuple[str, str]] = deque(maxlen=1000)
        self._overflow_lock = threading.Lock()
        self.overflowed = 0  # samples dropped because a queue was full
        # Main-thread state.
        self.tracks: dict[str, _Track] = {}
        self.truth: dict[int, np.ndarray] = {}
        self.truth_top: int | None = None
        self._truth_last_xy: np.ndarray | None = None
        self._pending_meas: deque[P.Meas] = deque(maxlen=64)  # every-th measurements still waiting for their true pose
        self._batches: dict[str, _Batch] = {}  # entity -> its rows not sent yet
        self._sent_at: float | None = None
        self.bound: float = WORLD_BOUND
        self.landmarks: P.TruthLandmarks | None = None
        self.grid: P.Grid | None = None
        self.frames = 0
        self.skipped = 0
        self.late = 0  # true poses and states drawn after newer ones (caught up from a history)
        self.truth_poses = 0
        self._rate_t: float | None = None
        self._rate_step = 0
        self._decode_seen: dict[str, int] = {}
        self.untracked = 0  # states of filters beyond MAX_TRACKS, not drawn
        self._time: tuple[int, float] = (0, 0.0)  # latest (step, sim_time) for events and stats
        self._misc_handlers = self._misc_handler_table()

    # ------------------------------------------------------------------ any thread
    def push(self, key: str, msg: Any) -> None:
        """Queue a decoded message (cheap: called on Zenoh threads)."""
        if key.startswith(P.FILTER_STATE + "/"):
            if key[len(P.FILTER_STATE) + 1:] != msg.filter:  # (the bus's decoder drops such a state already)
                return
            q: deque = self._state_q
        elif key == P.TRUTH_POSE:
            q = self._truth_q
        elif key == P.MEAS:
            q = self._meas_q
        else:
            q, msg = self._misc_q, (key, msg)
        if len(q) == q.maxlen:
            with self._overflow_lock:
                self.overflowed += 1
        q.append(msg)

    def event(self, text: str, level: str = "INFO") -> None:
        """A line for the log view (node joined/left, ...); thread-safe."""
        self._events.append((level, text))

    # ------------------------------------------------------------------ main thread
    def start(self) -> None:
        """Static setup: the y-up world and the series styles that don't depend on filters."""
        r = self.rec
        r.log("world", rr.Transform3D(scale=[*VIEW_SCALE_XY, 1.0]), static=True)
        r.log("world/truth/pose", rr.Arrows2D.from_fields(colors=[TRUTH_COLOR], radii=[0.06]), static=True)
        r.log("world/truth/path", rr.LineStrips2D.from_fields(colors=[TRUTH_COLOR], radii=[0.03]),
              static=True)
        r.log("world/meas/rays", rr.LineStrips2D.from_fields(colors=[RAY_COLOR], radii=[0.015], show_labels=False),
              static=True)
        r.log("stats/steps_per_s", rr.SeriesLines(colors=[(200, 200, 200)], names=["steps/s"]), static=True)
        r.log("stats/skipped_frames", rr.SeriesLines(colors=[(255, 140, 0)], names=["skipped frames"]),
              static=True)

    def blueprint(self) -> rrb.Blueprint:
        """The 2D world, the error plots and the log view."""
        accumulate = rrb.VisibleTimeRanges([
            rrb.VisibleTimeRange(tl, start=rrb.TimeRangeBoundary.infinite(),
                                 end=rrb.TimeRangeBoundary.cursor_relative()) for tl in TIMELINES])
        paths = ["world/truth/path", *(f"world/filters/{n}/path" for n in self.tracks)]
        b = self.bound + 1.0
        world = rrb.Spatial2DView(name=WORLD_VIEW, origin="/", contents=["/world/**"],
                                  visual_bounds=rrb.VisualBounds2D(x_range=[-b, b], y_range=[-b, b]),
                                  overrides={p: accumulate for p in paths})
        plots = rrb.Grid(
            rrb.TimeSeriesView(name="Position error (m)", origin="/errors/position"),
            rrb.TimeSeriesView(name="Heading error (rad)", origin="/errors/heading"),
            rrb.TimeSeriesView(name="NEES (3-DOF)", origin="/errors/nees"),
            rrb.TimeSeriesView(name="Landmarks in state", origin="/errors/landmarks"),
            rrb.TimeSeriesView(name="Pipeline", origin="/stats"),
            rrb.TextLogView(name="Node events", origin="/log"),
            grid_columns=2)
        return rrb.Blueprint(rrb.Horizontal(world, plots, column_shares=[3, 2]), collapse_panels=True)

    def report_decode_errors(self, counts: Mapping[str, int]) -> None:
        """Turn the bus's per-key decode-error counters into log lines (only what is new)."""
        for k, n in counts.items():
            prev = self._decode_seen.get(k, 0)
            if n > prev:
                self.event(f"dropped {n - prev} malformed payload(s) on {P.printable(k)} ({n} so far)", "WARN")
                self._decode_seen[k] = n

    def drain(self) -> DrainStats:
        """Process everything queued; returns what this batch logged."""
        st = DrainStats()
        misc = _pop_all(self._misc_q)
        truth = _pop_all(self._truth_q)
        meas = _pop_all(self._meas_q)
        states = _pop_all(self._state_q)
        for key, msg in misc:
            handler = self._misc_handlers.get(key)
            if handler is not None:
                self._guard(handler, msg)
        if truth:
            st.truth = len(truth)
            self._guard(self._on_truth, truth)
        self._guard(self._on_meas, meas)
        self._draw_states(states, st)
        for tr in self.tracks.values():
            if tr.pending:
                self._guard(self._match_errors, tr)
        self._guard(self._on_rate)
        now = self._clock()
        if self._sent_at is None:
            self._sent_at = now
        if (now - self._sent_at >= self.opt.batch_s
                or sum(b.rows for b in self._batches.values()) >= BATCH_ROWS):
            self.send_batches()
            self._sent_at = now
        with self._overflow_lock:
            dropped, self.overflowed = self.overflowed, 0
        if dropped:
            st.skipped += dropped
            self.event(f"viewer fell behind: dropped {dropped} queued sample(s)", "WARN")
        self.skipped += st.skipped
        self.frames += st.frames
        self._flush_events()
        return st

    def send_batches(self) -> None:
        """Send every entity's rows held so far (at the end of a recording: :meth:`close`)."""
        for path, b in self._batches.items():
            self._guard(b.send, self.rec, path)

    def close(self) -> None:
        """Log what is still queued and held; the recording is then complete."""
        self.drain()
        self.send_batches()

    def _rows(self, path: str, build: Callable[[list[tuple]], rr.ComponentColumnList],
              variable: bool = False) -> _Batch:
        b = self._batches.get(path)
        if b is None:
            b = self._batches[path] = _Batch(build, variable)
        return b

    def _draw_states(self, states: list[P.FilterState], st: DrainStats) -> None:
        """The batch's filter states, per filter; past MAX_TRACKS filters, further ones are counted, not drawn."""
        by_filter: dict[str, list[P.FilterState]] = {}
        for s in states:
            by_filter.setdefault(s.filter, []).append(s)
        for name, batch in by_filter.items():
            st.states += len(batch)
            if name not in self.tracks and len(self.tracks) >= MAX_TRACKS:
                if not self.untracked:
                    self.event(f"more than {MAX_TRACKS} filters: the states of {name!r} and any further filter "
                               "are not drawn", "WARN")
                self.untracked += len(batch)
                continue
            self._guard(self._on_states, name, batch, st)

    # ------------------------------------------------------------------ handlers
    def _guard(self, fn: Callable[..., None], *a: Any) -> None:
        try:
            fn(*a)
        except Exception as e:  # one bad message must never stop the viewer
            log.exception("viewer: %s failed", fn.__name__)
            self.event(f"viewer error in {fn.__name__}: {type(e).__name__}: {e}"[:300], "ERROR")

    def _set_time(self, step: int, t: float) -> None:
        self.rec.set_time("step", sequence=int(step))
        self.rec.set_time("sim_time", duration=float(t))

    def _misc_handler_table(self) -> dict[str, Callable[[Any], None]]:
        return {P.TRUTH_INIT: self._on_init, P.TRUTH_LANDMARKS: self._on_landmarks, P.GRID: self._on_grid,
                P.PLAN_PATH: self._on_plan_path, P.PLAN_GOAL: self._on_plan_goal, P.PLAN_GOAL_ACK: self._on_goal_ack}

    def _on_init(self, msg: P.TruthInit) -> None:
        if msg.bound is not None and msg.bound != self.bound:
            self.bound = msg.bound
            self.send_blueprint()

    def _on_landmarks(self, msg: P.TruthLandmarks) -> None:
        self.landmarks = msg
        self.rec.log("world/landmarks/true", rr.Points2D(
            msg.xy, labels=[str(int(i)) for i in msg.ids], colors=[TRUE_LANDMARK_COLOR], radii=[0.12],
            show_labels=True), static=True)
        self.event(f"true map: {len(msg.ids)} landmarks")

    def _on_grid(self, msg: P.Grid) -> None:
        self.grid = msg
        self._log_grid(msg)

    def _on_plan_path(self, msg: P.PlanPath) -> None:
        self._set_time(msg.step, msg.t)
        self.rec.log("world/plan/path", rr.LineStrips2D([msg.path] if len(msg.path) >= 2 else [],
                                                        colors=[PLAN_COLOR], radii=[0.04]))
        self._path_goal = msg.goal
        if msg.goal is not None:
            self._log_goal(msg.goal, "goal")

    def _on_plan_goal(self, msg: P.PlanGoal) -> None:
        self._set_time(*self._time)
        self._log_goal((msg.x, msg.y), "goal" if msg.id is None else f"goal {msg.id}")

    def _on_goal_ack(self, msg: P.PlanGoalAck) -> None:
        """The planner's answer: a line in the log; a rejected goal's marker gives way to the goal the planner
        pursues (the last plan/path's), or to none."""
        at = f"({msg.x:.2f}, {msg.y:.2f})"
        if msg.accepted:
            self.event(f"the planner took goal {at}: {msg.reason}")
            return
        self.event(f"the planner rejected goal {at}: {msg.reason}", "WARN")
        self._set_time(*self._time)
        if self._path_goal is not None:
            self._log_goal(self._path_goal, "goal")
        else:
            self.rec.log("world/plan/goal", rr.Clear(recursive=False))

    def _log_goal(self, xy, label: str) -> None:
        """The goal marker (one at a time: the goal sent last, or the one the planner pursues)."""
        self.rec.log("world/plan/goal", rr.Points2D([xy], colors=[PLAN_COLOR], radii=[0.2], labels=[label]))

    def _log_grid(self, g: P.Grid) -> None:
        img = grid_rgb(g)
        h, w = img.shape[:2]
        sx, sy = g.cols * g.resolution / w, g.rows * g.resolution / h
        top = g.origin[1] + g.rows * g.resolution
        self.rec.log("world/grid", rr.Transform3D(translation=[g.origin[0], top, 0.0], scale=[sx, -sy, 1.0]),
                     static=True)
        self.rec.log("world/grid", rr.Image(img, draw_order=-100.0), static=True)
        self.event(f"occupancy grid {g.rows}x{g.cols} at {g.resolution:g} m/cell")

    def _on_truth(self, batch: list[P.TruthPose]) -> None:
        batch.sort(key=lambda m: m.step)
        if self.truth_top is not None and batch[0].step < self.truth_top and batch[0].step != 1:
            late = [m for m in batch if m.step < self.truth_top]
            self._late_truth(late)
            batch = batch[len(late):]
            if not batch:
                return
        if self.truth_top is not None:
            first = batch[0].step
            if first > self.truth_top + 1:
                self.event(f"step gap in sim/truth/pose: {self.truth_top} -> {first} "
                           f"({first - self.truth_top - 1} missing)", "WARN")
            elif first <= self.truth_top - 1 and first == 1:
                self.event(f"sim/truth/pose restarted at step 1 (was {self.truth_top})", "WARN")
        _warn_inner_gaps(self, "sim/truth/pose", [m.step for m in batch])
        steps = np.array([m.step for m in batch], dtype=np.int64)
        ts = np.array([m.t for m in batch], dtype=float)
        poses = np.array([m.pose for m in batch], dtype=float).reshape(-1, 3)
        self._rows("world/truth/pose", _arrows).add(steps, ts, poses[:, :2], _heading_vectors(poses))
        self._rows("world/truth/path", _strips).add(steps, ts, _segments(self._truth_last_xy, poses[:, :2]))
        self._truth_last_xy = poses[-1, :2].copy()
        for m in batch:
            self.truth[m.step] = m.pose
        self.truth_poses += len(batch)
        self.truth_top = int(steps[-1])
        self._time = (int(steps[-1]), float(ts[-1]))
        if len(self.truth) > TRUTH_KEEP:
            for s in sorted(self.truth)[: len(self.truth) - TRUTH_KEEP]:
                del self.truth[s]

    def _late_truth(self, batch: list[P.TruthPose]) -> None:
        """True poses of steps before the newest drawn: a hole caught up from the history (``--rrd`` of a viewer
        whose subscription missed them). Drawn at their own steps, as their own stretch of path, leaving the
        newest pose and path where they are."""
        steps = np.array([m.step for m in batch], dtype=np.int64)
        ts = np.array([m.t for m in batch], dtype=float)
        poses = np.array([m.pose for m in batch], dtype=float).reshape(-1, 3)
        self._rows("world/truth/pose", _arrows).add(steps, ts, poses[:, :2], _heading_vectors(poses))
        self._rows("world/truth/path", _strips).add(steps, ts, _segments(None, poses[:, :2]))
        for m in batch:
            self.truth[m.step] = m.pose
        self.truth_poses += len(batch)
        self.late += len(batch)

    def _on_meas(self, batch: list[P.Meas]) -> None:
        """The rays of the every-th steps, from their true pose (which may come in a later batch)."""
        batch.sort(key=lambda m: m.step)
        top = self.truth_top if self.truth_top is not None else -1
        waiting: list[P.Meas] = []
        rays = self._rows("world/meas/rays", _labelled_strips, variable=True)
        for m in [*_pop_all(self._pending_meas), *(m for m in batch if m.step % self.opt.every == 0)]:
            pose = self.truth.get(m.step)
            if pose is None:
                if m.step > top - 1000:  # its true pose has not arrived yet: draw it next time
                    waiting.append(m)
                continue
            heading = pose[2] + m.bearings
            ends = pose[:2] + m.ranges[:, None] * np.column_stack([np.cos(heading), np.sin(heading)])
            strips = np.stack([np.broadcast_to(pose[:2], ends.shape), ends], axis=1)
            rays.add([m.step], [m.t], strips, [str(int(i)) if i >= 0 else "?" for i in m.ids])
        self._pending_meas.extend(waiting)

    def _track(self, name: str) -> _Track:
        tr = self.tracks.get(name)
        if tr is None:
            color = PALETTE[len(self.tracks) % len(PALETTE)]
            tr = self.tracks[name] = _Track(name, color)
            r, base = self.rec, f"world/filters/{name}"
            r.log(f"{base}/pose", rr.Arrows2D.from_fields(colors=[color], radii=[0.06]), static=True)
            r.log(f"{base}/path", rr.LineStrips2D.from_fields(colors=[color], radii=[0.03]), static=True)
            r.log(f"{base}/cov", rr.LineStrips2D.from_fields(colors=[color], radii=[0.02]), static=True)
            r.log(f"{base}/landmarks", rr.Points2D.from_fields(colors=[color], radii=[0.09], show_labels=False),
                  static=True)
            r.log(f"{base}/landmark_cov", rr.LineStrips2D.from_fields(colors=[color], radii=[0.015]), static=True)
            for metric in METRICS:
                r.log(f"errors/{metric}/{name}", rr.SeriesLines(colors=[color], names=[name]), static=True)
            self.event(f"new filter {name!r}")
            self.send_blueprint()
        return tr

    def _on_states(self, name: str, batch: list[P.FilterState], st: DrainStats) -> None:
        tr = self._track(name)
        batch.sort(key=lambda m: m.step)
        if tr.last_step is not None and batch[0].step < tr.last_step:  # caught up from the history: see _late_truth
            late = [m for m in batch if m.step < tr.last_step]
            self._late_states(tr, late, st)
            batch = batch[len(late):]
            if not batch:
                return
        if tr.last_step is not None and batch[0].step > tr.last_step + 1:
            self.event(f"step gap in filter/state/{name}: {tr.last_step} -> {batch[0].step} "
                       f"({batch[0].step - tr.last_step - 1} missing)", "WARN")
        _warn_inner_gaps(self, f"filter/state/{name}", [m.step for m in batch])
        steps = np.array([m.step for m in batch], dtype=np.int64)
        ts = np.array([m.t for m in batch], dtype=float)
        poses = np.array([m.pose for m in batch], dtype=float).reshape(-1, 3)
        base = f"world/filters/{name}"
        self._rows(f"{base}/pose", _arrows).add(steps, ts, poses[:, :2], _heading_vectors(poses))
        self._rows(f"{base}/path", _strips).add(steps, ts, _segments(tr.last_xy, poses[:, :2]))
        self._rows(f"errors/landmarks/{name}", _scalars).add(steps, ts, np.array([len(m.ids) for m in batch], float))
        tr.last_xy = poses[-1, :2].copy()
        tr.last_step = int(steps[-1])
        tr.poses += len(batch)
        tr.pending.extend(batch)
        for m in batch:
            if m.step % self.opt.every == 0:
                self._frame(tr, m)
                st.frames += 1

    def _late_states(self, tr: _Track, batch: list[P.FilterState], st: DrainStats) -> None:
        steps = np.array([m.step for m in batch], dtype=np.int64)
        ts = np.array([m.t for m in batch], dtype=float)
        poses = np.array([m.pose for m in batch], dtype=float).reshape(-1, 3)
        base = f"world/filters/{tr.name}"
        self._rows(f"{base}/pose", _arrows).add(steps, ts, poses[:, :2], _heading_vectors(poses))
        self._rows(f"{base}/path", _strips).add(steps, ts, _segments(None, poses[:, :2]))
        self._rows(f"errors/landmarks/{tr.name}", _scalars).add(steps, ts, np.array([len(m.ids) for m in batch], float))
        tr.poses += len(batch)
        tr.pending.extend(batch)
        self.late += len(batch)
        for m in batch:
            if m.step % self.opt.every == 0:
                self._frame(tr, m)
                st.frames += 1

    def _match_errors(self, tr: _Track) -> None:
        """Error series for the pending states whose true pose is known (same step)."""
        ready = [m for m in tr.pending if m.step in self.truth]
        top = self.truth_top if self.truth_top is not None else -1
        # Keep waiting only for steps the truth has not reached yet; older ones have no truth (missed).
        tr.pending = [m for m in tr.pending if m.step not in self.truth and m.step > top - 1000]
        if not ready:
            return
        est = np.array([m.pose for m in ready], dtype=float).reshape(-1, 3)
        truth = np.array([self.truth[m.step] for m in ready], dtype=float).reshape(-1, 3)
        cov = np.array([m.pose_cov for m in ready], dtype=float).reshape(-1, 3, 3)
        pos, yaw = metrics.pose_errors(truth, est)
        nees = metrics.nees(truth, est, cov)
        steps = np.array([m.step for m in ready], dtype=np.int64)
        ts = np.array([m.t for m in ready], dtype=float)
        self._rows(f"errors/position/{tr.name}", _scalars).add(steps, ts, pos)
        self._rows(f"errors/heading/{tr.name}", _scalars).add(steps, ts, yaw)
        ok = np.isfinite(nees)
        if ok.any():
            self._rows(f"errors/nees/{tr.name}", _scalars).add(steps[ok], ts[ok], nees[ok])

    def _frame(self, tr: _Track, m: P.FilterState) -> None:
        """The heavy part, for the every-th steps: the pose's ellipse, estimated landmarks and their ellipses."""
        base, n = f"world/filters/{tr.name}", self.opt.n_sigma
        step, t = [m.step], [m.t]
        self._rows(f"{base}/cov", _strips).add(step, t, ellipse_strips(m.pose[None, :2], m.pose_cov[None, :2, :2], n))
        k = min(len(m.ids), MAX_ELLIPSES)
        self._rows(f"{base}/landmarks", _points, variable=True).add(
            step, t, np.asarray(m.landmarks, float).reshape(-1, 2), [str(int(i)) for i in m.ids])
        self._rows(f"{base}/landmark_cov", _strips, variable=True).add(
            step, t, ellipse_strips(m.landmarks[:k], m.landmark_cov[:k], n))

    def _on_rate(self) -> None:
        now = self._clock()
        top = self.truth_top
        if top is None:
            return
        if self._rate_t is None:
            self._rate_t, self._rate_step = now, top
            return
        dt = now - self._rate_t
        if dt < 0.5:
            return
        rate = max(0, top - self._rate_step) / dt
        step, t = self._time
        self._rows("stats/steps_per_s", _scalars).add([step], [t], np.array([rate]))
        self._rows("stats/skipped_frames", _scalars).add([step], [t], np.array([float(self.skipped)]))
        self._rate_t, self._rate_step = now, top

    def _flush_events(self) -> None:
        events = _pop_all(self._events)
        if not events:
            return
        step, t = self._time
        self._set_time(step, t)
        for level, text in events:
            self.rec.log("log", rr.TextLog(text, level=level))

    def send_blueprint(self) -> None:
        self.rec.send_blueprint(self.blueprint(), make_active=True, make_default=True)

    def summary(self) -> str:
        per = ", ".join(f"{n}={t.poses}" for n, t in self.tracks.items()) or "none"
        return (f"logged {self.truth_poses} true poses, filter states {per}; {self.frames} frames drawn (every "
                f"{self.opt.every} steps), {self.skipped} samples skipped")


def _pop_all(q: deque) -> list:
    out = []
    try:
        while True:
            out.append(q.popleft())
    except IndexError:
        return out


def _warn_inner_gaps(v: SimViewer, key: str, steps: list[int]) -> None:
    for a, b in zip(steps, steps[1:], strict=False):
        if b > a + 1:
            v.event(f"step gap in {key}: {a} -> {b} ({b - a - 1} missing)", "WARN")
