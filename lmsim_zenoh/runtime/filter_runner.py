"""Running filters on the ``sim/meas`` stream: the step ordering, recovery and plausibility every filter node needs.

Each step's measurement carries the command the simulator executed, so a step is one (predict, update) pair.
Steps are processed strictly in order: an early one waits in a small reorder buffer; a missing one is asked of
the sim's history; a gap that does not fill is logged and skipped, never mis-paired, and the estimate is marked
lost from then on. :class:`FilterLogic` is the logic of ``lmsim filter`` and of a Python filter of your own
(docs/filters.md): give it a function that builds your filters from ``sim/truth/init``.
"""

from __future__ import annotations

import math
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from lmsim_zenoh.filters.base import Filter
from lmsim_zenoh.runtime.node import LogicBase, Out
from lmsim_zenoh.runtime.retry import Backoff
from lmsim_zenoh.wire import protocol as P
from lmsim_zenoh.wire.plausibility import meas_problem, pose_problem
from lmsim_zenoh.wire.protocol import MAX_AHEAD  # a measurement this far ahead of the next step is held aside

CONTENT_WINDOW = 4096  # steps whose measurement contents are kept to tell a forged repeat from a genuine one

REORDER_WINDOW = 64  # measurements held while waiting for a missing step
REORDER_WAIT_S = 1.0
FETCH_TRIES = 3  # answers without a missing step before it counts as lost (no answer at all: see retry.Backoff)
OPEN_END = 2**62  # the "to" of a history query for whatever the history keeps from a step on
JUMP_MIN = 4  # consecutive far-ahead steps, while nothing else comes, that make a jump (the history did not
# cover what was missed; under load it may deliver only its last few samples): one forged step never does

class FilterRunner:
    """Holds the filters (``(name, filter)`` pairs) and the ordering logic; a logic feeds it decoded messages.

    It follows one run (the ``run`` of the ``sim/truth/init`` it started from) and takes a
    measurement only when it is plausible (:mod:`lmsim_zenoh.wire.plausibility`) and within
    ``MAX_AHEAD`` steps of the next one; every dropped message is counted by reason. Steps are
    processed strictly in order. When steps are missing (a later one is there, the next is not:
    a late start, a restart, a partition), it asks the sim's history for them, ``MAX_FETCH`` at a
    time (:meth:`take_requests`). Steps that neither the live stream nor the history delivered
    within ``REORDER_WAIT_S`` are skipped and the filter is *lost* from then on (every state says
    so), instead of publishing a confident estimate. Only an *answer* counts here (steps, or the
    history's end-of-answer marker): a query nothing answered is asked again with back-off for as
    long as the sim's history is reachable (:mod:`lmsim_zenoh.runtime.retry`), and its steps are
    given up without an answer only once the sim is gone.
    """

    def __init__(self, init: P.TruthInit, filters: list[tuple[str, Filter]]) -> None:
        self.init = init
        self.run = init.run
        self.filters = list(filters)
        self.next_step = 1
        self.pending: dict[int, P.Meas] = {}
        self.ahead: dict[int, P.Meas] = {}  # beyond MAX_AHEAD: kept aside, taken only as a sustained jump
        self.truth_poses: dict[int, np.ndarray] = {}
        self.truth_landmarks: P.TruthLandmarks | None = None
        self.map_ids: frozenset[int] | None = None
        self.need_pose = any(f.needs_truth_pose for _, f in self.filters)
        self.need_map = any(f.needs_truth_landmarks for _, f in self.filters)
        self.t_last_step: float | None = None  # when a step was last processed
        self.gaps = 0
        self.missed = 0  # steps skipped over
        self.lost_at: int | None = None  # first step processed after steps were lost
        self.dropped: Counter[str] = Counter()
        # What each recent step's measurement said: a second one of a step with other contents is forged (the sim
        # repeats a step bit for bit after a restart, a history replays it as published), counted as
        # conflicting_meas in every state's stats. Only the newest CONTENT_WINDOW steps are kept.
        self.contents: dict[int, int] = {}
        self.conflicting = 0
        self.requests: list[P.Fetch] = []  # history queries to send (take_requests)
        self.fetching: set[str] = set()  # keys with a query in flight
        self.unfetchable: tuple[int, int, float] | None = None  # (step, tries, when): the history lacked it
        self.pose_wait_since: float | None = None
        self.fetched = 0  # steps recovered from the history
        # sim/meas queries nothing answered (not even the history's end-of-answer marker): asked again with
        # back-off for as long as the sim is alive; they count as tries only once it is gone.
        self.retry = Backoff()
        # Ask the history for the next steps at once: after a full answer, after an empty one (asked again,
        # open-ended), or when nothing came for REORDER_WAIT_S since the start (see ready()).
        self.more_history = False
        self.t_started: float | None = None

    @property
    def lost(self) -> bool:
        return self.lost_at is not None

    def states(self, step: int, t: float) -> list[tuple[str, P.FilterState]]:
        out = [(name, f.estimate().to_filter_state(step, t, name, self.lost, self.run)) for name, f in self.filters]
        if self.conflicting:  # what this filter process could not refuse: the summary reports it
            out = [(n, replace(st, stats={**(st.stats or {}), "conflicting_meas": self.conflicting}))
                   for n, st in out]
        return out

    def _content_seen(self, m: P.Meas) -> bool:
        """Whether ``m``'s step was had with other contents (and so one of the two is forged); notes its own."""
        digest = hash((m.step, *m.cmd, m.ids.tobytes(), m.ranges.tobytes(), m.bearings.tobytes()))
        before = self.contents.setdefault(m.step, digest)
        while len(self.contents) > CONTENT_WINDOW:  # the first noted go first (steps come mostly in order)
            del self.contents[next(iter(self.contents))]
        return before != digest

    def smoothed(self, step: int, t: float) -> list[tuple[str, P.FilterSmoothed]]:
        """The smoothed trajectories (steps up to ``step``) of the filters that smooth."""
        out = []
        for name, f in self.filters:
            if f.smooths:
                poses = np.asarray(f.smoothed_trajectory(), dtype=float).reshape(-1, 3)[-P.MAX_ITEMS:]
                if len(poses):
                    out.append((name, P.FilterSmoothed(step, t, name, step - len(poses) + 1, poses, self.lost,
                                                       self.run)))
        return out

    def set_landmarks(self, msg: P.TruthLandmarks) -> None:
        self.truth_landmarks = msg
        self.map_ids = frozenset(int(i) for i in msg.ids)
        for _, f in self.filters:
            if f.needs_truth_landmarks:
                f.set_true_landmarks(msg.ids, msg.xy)

    def _other_run(self, run: str | None) -> bool:
        return run is not None and self.run is not None and run != self.run

    def add_meas(self, m: P.Meas) -> tuple[str, str] | None:
        """Queue a measurement; for a dropped one, (reason, message)."""
        if self._other_run(m.run):
            return "other-run", f"dropped sim/meas of run {m.run}: following run {self.run}"
        if m.step < self.next_step or m.step in self.pending:
            if self._content_seen(m):
                self.conflicting += 1
                return "conflicting", (f"dropped sim/meas for step {m.step}: that step came before with other "
                                       f"contents, so one of the two is forged ({self.conflicting} so far)")
            return "duplicate", f"dropped sim/meas for step {m.step}: already processed (next is {self.next_step})"
        why = meas_problem(m, self.init, self.map_ids)
        if why is not None:
            return "implausible", f"dropped sim/meas for step {m.step}: {why}"
        if m.step >= self.next_step + MAX_AHEAD:
            if len(self.ahead) < REORDER_WINDOW:
                self.ahead[m.step] = m
            elif m.step < (top := max(self.ahead)):  # the lowest are kept: a jump goes to the earliest step
                del self.ahead[top]
                self.ahead[m.step] = m
            return "far-ahead", f"held sim/meas for step {m.step} aside: next is {self.next_step}"
        self.pending[m.step] = m
        self._content_seen(m)
        return None

    def add_truth_pose(self, m: P.TruthPose) -> tuple[str, str] | None:
        if self._other_run(m.run):
            return "other-run", f"dropped sim/truth/pose of run {m.run}: following run {self.run}"
        why = pose_problem(m, self.init)
        if why is not None:
            return "implausible", f"dropped sim/truth/pose for step {m.step}: {why}"
        if self.next_step <= m.step < self.next_step + MAX_AHEAD:
            self.truth_poses[m.step] = m.pose
        return None

    def _jump(self, now: float) -> bool:
        """A run of consecutive steps beyond the window while nothing else comes (a filter restarted past
        the end of the history): taken at once, so the rest of the run falls inside the window."""
        stalled = self.t_last_step is None or now - self.t_last_step >= REORDER_WAIT_S
        if self.pending or len(self.ahead) < JUMP_MIN or not stalled:
            return False
        steps = sorted(self.ahead)
        if steps[-1] - steps[0] + 1 != len(steps):
            self.ahead.clear()  # scattered far-ahead steps: not a stream, drop them
            return False
        self.pending, self.ahead = self.ahead, {}
        return True

    def take_requests(self) -> list[P.Fetch]:
        out, self.requests = self.requests, []
        return out

    def on_fetched(self, key: str, res: P.Fetched, now: float) -> None:
        """A history query answered: ``res.count`` of its steps came (as ordinary inputs, before this)."""
        self.fetching.discard(key)
        if key == P.MEAS:
            if not res.answered and res.count:  # cut short (no end marker): the rest is asked for at once
                self.retry.answered()
                self.fetched += res.count
                self.more_history = True
                return
            if not res.answered:
                if self.retry.no_answer(now, res.alive):
                    self.more_history = True  # slow is not dead: ask again once the back-off has passed
                elif self.next_step == res.lo:  # the sim is gone (with its history): the gap is given up now
                    self.unfetchable = (res.lo, FETCH_TRIES, now)
                return
            self.retry.answered()
            self.fetched += res.count
            self.more_history = res.count == res.hi - res.lo + 1  # a full answer: the history may go on
            if self.next_step == res.lo:  # the history did not have the step that was asked for
                tries = self.unfetchable[1] + 1 if self.unfetchable and self.unfetchable[0] == res.lo else 1
                self.unfetchable = (res.lo, tries, now)
                if res.count == 0 and tries < FETCH_TRIES:
                    self.more_history = True  # ask again, for whatever it keeps from there (_ask_history)

    def _ask_history(self, now: float) -> bool:
        """Ask for the missing steps from ``next_step``; False when the history was asked
        ``FETCH_TRIES`` times and had none of them (then the gap is skipped, or the stream jumps)."""
        if P.MEAS in self.fetching or not self.retry.due(now):
            return True
        u = self.unfetchable
        if u is not None and u[0] == self.next_step:
            if u[1] >= FETCH_TRIES:
                return False
            if now - u[2] < REORDER_WAIT_S / FETCH_TRIES:
                return True  # ask again a little later (a history that was not reachable yet)
        first = min(self.pending) if self.pending else min(self.ahead) if self.ahead else math.inf
        if u is not None and u[0] == self.next_step:
            # The history lacked this step: ask up to what came next, and it answers with the first steps it
            # still keeps (a filter started past the start of a short history takes those, not only what
            # Zenoh's cache handed it, and does not wait for a step that is gone when nothing else comes).
            hi = int(min(first - 1, OPEN_END))
        else:
            hi = int(min(first - 1, self.next_step + P.MAX_FETCH - 1))
        self._fetch(P.MEAS, self.next_step, hi)
        if self.need_pose:
            self._fetch(P.TRUTH_POSE, self.next_step, hi)
        return True

    def _fetch(self, key: str, lo: int, hi: int) -> None:
        if key not in self.fetching:
            self.fetching.add(key)
            self.requests.append(P.Fetch(key, lo, hi, self.run))

    def ready(self, now: float, log_gap) -> list[P.Meas]:
        """The measurements that can be processed now, in step order."""
        out = []
        self._note_start(now)
        while self.pending or self.ahead or self.more_history:
            self._take_window()
            m = self.pending.get(self.next_step)
            if m is None:
                if self._skip_gap(now, log_gap):
                    continue
                break
            if self._waiting_for_truth(m, now):
                break
            out.append(self.pending.pop(self.next_step))
            self.next_step += 1
        if out:
            self.t_last_step = now
            self.ahead.clear()  # the stream goes on within the window: what was held aside was no jump
        return out

    def _note_start(self, now: float) -> None:
        if self.t_started is None:
            self.t_started = now
        idle = not (self.pending or self.ahead or self.fetching)
        if idle and self.t_last_step is None and self.unfetchable is None and now - self.t_started >= REORDER_WAIT_S:
            # Nothing came since the start: the run may be over and the history all there is (Zenoh's cache
            # hands a late subscriber its newest samples only, and under load perhaps none).
            self.more_history = True

    def _take_window(self) -> None:
        """The measurements held aside that are within the window now."""
        for k in [k for k in self.ahead if k < self.next_step + MAX_AHEAD]:
            m = self.ahead.pop(k)
            if k >= self.next_step:
                self.pending[k] = m
                self._content_seen(m)  # its contents, as for one queued at once (add_meas)

    def _skip_gap(self, now: float, log_gap) -> bool:
        """The next step is missing: True when the gap is skipped (then go on), False to wait (the history was
        asked, or nothing is there to go on with)."""
        if self._ask_history(now):
            return False
        if not self.pending and not self._jump(now):
            self.more_history = False
            return False
        first = min(self.pending)
        log_gap(f"step gap: expected step {self.next_step}, next received is {first} "
                f"({first - self.next_step} step(s) missing, not in the history either); continuing "
                f"from {first}, the estimate is marked lost")
        self.gaps += 1
        self.missed += first - self.next_step
        self.next_step = first
        self.more_history = True  # what follows may be in the history, not in the window
        if self.lost_at is None:
            self.lost_at = first
        return True

    def _waiting_for_truth(self, m: P.Meas, now: float) -> bool:
        """Whether step ``m`` waits for the true pose or map its mapping filters need."""
        if self.need_pose and m.step not in self.truth_poses:
            # Mapping filters wait for the true pose of this step; the history has it if it was lost.
            self.pose_wait_since = self.pose_wait_since or now
            if now - self.pose_wait_since >= REORDER_WAIT_S:
                self.pose_wait_since = now
                self._fetch(P.TRUTH_POSE, self.next_step, self.next_step + P.MAX_FETCH - 1)
            return True
        self.pose_wait_since = None
        return self.need_map and self.truth_landmarks is None

    def process(self, m: P.Meas) -> None:
        pose = self.truth_poses.pop(m.step, None)
        for _, f in self.filters:
            f.predict(*m.cmd)
            if f.needs_truth_pose and pose is not None:
                f.set_true_pose(pose)
            f.update(m.ids, m.ranges, m.bearings)
        # Truth poses of steps processed are no longer needed (those of the rest of a batch from ready() are).
        for s in [s for s in self.truth_poses if s <= m.step]:
            del self.truth_poses[s]


class FilterLogic(LogicBase):
    """A filter process's logic: waits for ``sim/truth/init``, builds its filters from it, then processes steps
    in order and publishes ``filter/state/<name>`` for each (and ``filter/smoothed/<name>`` after ``steps``).

    ``build(init)`` returns the ``(name, filter)`` pairs: the ``lmsim filter`` node builds registered kinds from
    its options; a Python filter of your own passes its objects (any :class:`~lmsim_zenoh.filters.base.Filter`).
    """

    def __init__(self, build: Callable[[P.TruthInit], list[tuple[str, Filter]]], steps: int | None = None) -> None:
        self.build = build
        self.steps = steps
        self.runner: FilterRunner | None = None
        self.early: deque[tuple[str, Any]] = deque(maxlen=REORDER_WINDOW * 64)  # before init arrives
        self.processed = 0

    def start(self, ctx, now: float) -> list[Out]:
        super().start(ctx, now)
        ctx.log.info("filters waiting for sim/truth/init")
        return []

    def handle(self, key: str, msg: Any, now: float) -> list[Out]:
        if key == P.TRUTH_INIT:
            if self.runner is None:
                return self._start(msg, now)
            if msg.run != self.runner.run:
                self.ctx.warn("other-run-init", f"ignoring sim/truth/init of run {msg.run}: this filter follows run "
                              f"{self.runner.run} (restart it to follow the new run)")
            return []
        if self.runner is None:
            self.early.append((key, msg))
            return []
        self._feed(key, msg)
        return self._drain(now)

    def on_fetched(self, key: str, fetched: P.Fetched, now: float) -> list[Out]:
        if self.runner is None:
            return []
        self.runner.on_fetched(key, fetched, now)
        return self._drain(now)

    def on_missed(self, key: str, n: int, now: float) -> list[Out]:
        # Zenoh lost samples its cache no longer holds (a link closed under back-pressure or a cut): ask the
        # on-disk history for what follows the next step now, as no later sample may come to show the gap (the
        # sim may be done already).
        self.ctx.warn("missed", f"{n} sample(s) of {key} missed on the link: asking the history")
        if self.runner is None:
            return []
        self.runner.more_history = True
        return self._drain(now)

    def tick(self, now: float) -> list[Out]:
        """A gap in steps that did not fill in time is skipped (and logged) here."""
        return self._drain(now) if self.runner is not None else []

    def status(self) -> str:
        r = self.runner
        if r is None:
            return "waiting for sim/truth/init"
        dropped = ", ".join(f"{k} {n}" for k, n in sorted(r.dropped.items()))
        return (f"processed {self.processed} steps (next {r.next_step}), {r.gaps} gap(s)"
                + (f", {r.fetched} step(s) from the history" if r.fetched else "")
                + (f", {r.missed} step(s) missed, LOST since step {r.lost_at}" if r.lost else "")
                + (f", dropped: {dropped}" if dropped else "")
                + (f"; {r.retry.describe(P.MEAS, time.monotonic())}" if r.retry.waiting() else ""))

    def _start(self, init: P.TruthInit, now: float) -> list[Out]:
        self.runner = FilterRunner(init, self.build(init))
        self.ctx.log.info("initialised at pose %s", np.round(init.pose, 3).tolist())
        out = self._publish(0, 0.0)
        for key, msg in self.early:
            self._feed(key, msg)
        self.early.clear()
        return out + self._drain(now)

    def _feed(self, key: str, msg: Any) -> None:
        r = self.runner
        dropped = None
        if key == P.MEAS:
            dropped = r.add_meas(msg)
        elif key == P.TRUTH_LANDMARKS:
            if r._other_run(msg.run):  # another sim's map (a second sim in the namespace): never mixed in
                dropped = "other-run", f"dropped sim/truth/landmarks of run {msg.run}: following run {r.run}"
            else:
                r.set_landmarks(msg)
        elif key == P.TRUTH_POSE:
            dropped = r.add_truth_pose(msg)
        if dropped is not None:
            why, text = dropped
            r.dropped[why] += 1
            if why != "duplicate":  # duplicates are normal after a sim restart or a history replay
                self.ctx.warn(why, text)

    def _publish(self, step: int, t: float) -> list[Out]:
        return [(f"{P.FILTER_STATE}/{name}", st) for name, st in self.runner.states(step, t)]

    def _drain(self, now: float) -> list[Out]:
        out: list[Out] = []
        for m in self.runner.ready(now, lambda s: self.ctx.warn("gap", s)):
            self.runner.process(m)
            out += self._publish(m.step, m.t)
            self.processed += 1
            if m.step == self.steps:  # the run's last step: the smoothers' answer to the whole run
                sm = self.runner.smoothed(m.step, m.t)
                out += [(f"{P.FILTER_SMOOTHED}/{name}", s) for name, s in sm]
                for name, s in sm:
                    self.ctx.log.info("published the smoothed trajectory of %s (steps %d-%d)", name, s.first_step,
                                      s.step)
        return out + [(P.FETCH, f) for f in self.runner.take_requests()]
