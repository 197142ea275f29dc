"""``lmsim planner``: closed-loop goal pursuit (A* + pure pursuit) on a filter's estimate.

The command for step k+1 is computed from the filter's state at step k, so the
loop runs as fast as sim -> filter -> planner allows. Modes: goal (plan to each
``plan/goal``; further goals queue), auto (random reachable goals), local (sees
only local_planner_dist ahead: laps a track), direct (straight to each goal).
With no path the planner logs why, sends zero commands and waits for a goal.

With ``--journal FILE`` (the demo gives one) the planner writes down every goal its core accepts and the
pose it answers each step with, before it publishes the command. Started again on that file in the same run
(a restart after a crash), it replays them through a new planner core, which then holds exactly the
state the dead one had (its path, its queue, the goals it reached, the auto mode's random draws), and
goes on from the last command: the run is the same as an uninterrupted one. Without a journal a restarted
planner starts afresh from the newest state, with the goals of its command line.
"""

from __future__ import annotations

import copy
import hashlib
import math
import os
import secrets
from collections import Counter, OrderedDict, deque
from dataclasses import dataclass, replace

import numpy as np

from lmsim_zenoh.core.geometry import WORLD_BOUND
from lmsim_zenoh.core.motion import Constraints
from lmsim_zenoh.core.options import PAIRS, opt
from lmsim_zenoh.planning.goal_planner import MAX_QUEUED_GOALS, MODES, Planner, PlannerParams
from lmsim_zenoh.planning.occupancy import OccupancyGrid
from lmsim_zenoh.runtime.journal import PlannerJournal, config_digest
from lmsim_zenoh.runtime.node import LogicBase, NodeDef, Out, Port, host_chunk
from lmsim_zenoh.wire import protocol as P

KICKOFF_S = 1.0  # no filter state this long after start: begin from the initial pose
EARLY_MAX = P.DEFAULT_HISTORY  # states kept until the planner is built (a restart's replay: all of them)
RESEND_S = 0.5  # no filter state for the last command this long: send it again (lost in a fault)
# The first command came from a state of a step past 0 and was sent this many times with no answer: that state
# was not the sim's (forged ahead of it), so the run starts again from the initial pose.
FIRST_RESENDS = 3
PER_SENDER = 100  # goals of one sender (the prefix of its tokens) queued at most: no sender fills the queue
FLOOD = "goals of this sender are queued already"
ANSWERS_KEPT = 10_000  # goal tokens remembered (a sender repeating a goal gets the first answer again)


@dataclass(frozen=True)
class PlannerOptions:
    plan_mode: str = opt("goal", "planning mode", choices=MODES)
    filter: str | None = opt(None, "follow filter/state/NAME (default: the first filter seen)", metavar="NAME")
    goal: PAIRS = opt((), "initial goal (repeatable; more arrive on plan/goal)", metavar="X Y", run="goal")
    steps: int = opt(0, "stop after this many commands (0: run until stopped)", run="steps")
    after_goals: str = opt("run", "once the last goal given (--goal) is reached: run on (wait for more goals), or "
                           "stop commanding (a headless run ends there)", choices=("run", "stop"),
                           run="after_goals")
    fast: bool = opt(False, "as fast as the loop goes (default: one command per dt of sim time, in real time)",
                     run="fast")
    seed: int = opt(0, "seed of the auto mode's goal choice", run="seed")
    gains: str | None = opt(None, "pure-pursuit gain set", choices=("loose", "tight"))
    local_planner_dist: float = opt(1.8, "local mode look-ahead window (m)")
    goal_tolerance: float = opt(PlannerParams.goal_tolerance, "a goal is reached when the estimate is this close (m)")
    no_diagonal: bool = opt(False, "4-connected A* instead of 8-connected")
    wait: float = opt(30.0, "seconds to wait for the simulator")
    journal: str | None = opt(None, "record goals and answered poses in FILE; a planner started on an existing "
                              "journal of the same run resumes where it stopped", metavar="FILE",
                              run="planner_journal")

    def check(self) -> None:
        if self.steps < 0:
            raise ValueError("--steps must be >= 0")
        if self.filter is not None and not P.valid_name(self.filter):
            raise ValueError(f"bad --filter {self.filter!r}: use {P.NAME_CHARS}")
        if self.goal_tolerance <= 0:
            raise ValueError("--goal-tolerance must be positive")

    def params(self) -> PlannerParams:
        return PlannerParams(local_planner_dist=self.local_planner_dist, diagonal=not self.no_diagonal,
                             goal_tolerance=self.goal_tolerance, **({"gains": self.gains} if self.gains else {}))

    def digest(self) -> str:
        """What a journal's replay depends on: every option but the run's length, pacing and patience."""
        return config_digest(replace(self, steps=0, fast=False, wait=0.0, journal=None))


class PlannerLogic(LogicBase):
    """The planner's closed loop: state at step k in, command for step k+1 out."""

    def __init__(self, o: PlannerOptions) -> None:
        self.o = o
        self.params = o.params()
        self.init: P.TruthInit | None = None
        self.grid: OccupancyGrid | None = None
        self.planner: Planner | None = None
        self.follow: str | None = o.filter
        # Goals before the planner core exists: the command line's, then those of plan/goal (acked when taken).
        self.pending_goals: list[tuple[P.PlanGoal, bool]] = [(P.PlanGoal(x, y), False) for x, y in o.goal]
        self.last_cmd_step = 0
        self.sent = 0
        self.t_started = 0.0
        self.ready_since: float | None = None
        self.t0: float | None = None  # wall time of the first command (real-time pacing)
        self.held: list[Out] = []  # real time: the next command and path, until their time comes
        self.last_status = ""
        self.last_cmd: P.Cmd | None = None
        self.t_cmd = 0.0  # when the last command went out (or was last re-sent)
        self.t_answer = 0.0  # when a filter state last answered a command
        self.resent = 0
        self.resends_of_cmd = 0  # of the last command
        self.fetching = False  # a history query for the state of the last command is in flight
        self.fetched = 0  # states that came from the followed filter's history (lost live)
        self.first_step: int | None = None  # the step of the state the first command came from
        self.core_before: Planner | None = None  # the planning core before its first command
        self.ignored_states = 0  # states of the followed filter for a step this planner did not command
        # States before the planner could be built, without their maps: a planner restarted with its filter (one
        # process) gets the filter's replay of the whole run before the grid comes, and must answer each step.
        self.early: list[P.FilterState] = []
        self.answered: OrderedDict[str, P.PlanGoalAck] = OrderedDict()  # goal token -> its answer (repeats)
        # In every answer, so a sender can name who answered; a planner restarted on its journal keeps it.
        self.id = hashlib.sha256(os.path.abspath(o.journal).encode()).hexdigest()[:16] if o.journal else \
            secrets.token_hex(8)
        self.senders: deque[str] = deque()  # the sender of each goal queued in the core, in queue order
        self.journal = PlannerJournal(o.journal, o.digest()) if o.journal else None
        self.quiet = False  # replaying the journal: no log lines for what the first planner already said

    def start(self, ctx, now: float) -> list[Out]:
        super().start(ctx, now)
        self.t_started = now
        return []

    def _build(self, now: float) -> list[Out]:
        bound = self.init.bound or WORLD_BOUND
        if self.grid is None and self.o.plan_mode != "direct":
            self.ctx.log.info("no occupancy grid on sim/grid: planning on a blank %g m map", bound)
        params = self.params if self.grid is not None else replace(self.params, bound=bound)
        self.planner = Planner(self.grid, self.init.constraints or Constraints(), self.o.plan_mode,
                               np.random.default_rng(self.o.seed), params)
        out: list[Out] = []
        # A sim without run ids (not ours) cannot tell a restart from a new run: its journal starts afresh.
        run = str(self.init.run) if self.init.run is not None else f"unknown-{secrets.token_hex(8)}"
        replay = self.journal.begin(run) if self.journal is not None else []
        if replay:
            del self.pending_goals[: len(self.o.goal)]  # the command line's goals are in the journal
            out += self._replay(replay, now)
        for g, ack in self.pending_goals:
            out += self._add_goal(g, ack)
        self.pending_goals.clear()
        self.ready_since = now
        early, self.early = self.early, []
        for st in early:  # in order, as if they came now: a restarted planner replays the same steps
            out += self._on_state(st, now)
        return out

    def _replay(self, records: list[tuple], now: float) -> list[Out]:
        """Feed the journal's records to the new planner core as the first planner did, and send the last
        command again (it may not have left before the crash; the sim drops it if it executed it)."""
        self.quiet = True
        for rec in records:
            if rec[0] == "s":
                self._command(rec[1], np.array(rec[2:]), now)
            elif rec[0] == "g":
                self._add_goal(P.PlanGoal(rec[1], rec[2], token=rec[3]), ack=False)
            else:
                self.follow = rec[1]
        self.quiet = False
        self.ctx.log.info("resuming from %s: %d goals and %d steps replayed, %d goals reached; next step %d",
                          self.journal.path, sum(r[0] == "g" for r in records), self.sent,
                          self.planner.goals_reached, self.last_cmd_step + 1 if self.sent else 0)
        self.held = []
        if self.sent and not self.o.fast:  # real-time pacing goes on from now
            self.t0 = now - (self.sent - 1) * self.init.dt
        if self.last_cmd is None or self.finished:
            return []
        self.t_cmd = self.t_answer = now
        return [(P.CMD, self.last_cmd), (P.PLAN_PATH, self._path_msg(self.last_cmd_step - 1))]

    def _add_goal(self, g: P.PlanGoal, ack: bool) -> list[Out]:
        """Hand a goal to the planner core; ``ack``: answer its sender on plan/goal_ack. A token seen before
        is a sender repeating a goal it had no answer to: it gets the first answer again."""
        if g.token is not None and g.token in self.answered:
            return [(P.PLAN_GOAL_ACK, self.answered[g.token])] if ack else []
        ok, reason = self._queue_goal(g)
        if ok and self.journal is not None and not self.quiet:  # a rejected goal changed nothing to replay
            self.journal.goal(g.x, g.y, g.token)
        if not self.quiet and reason.endswith(FLOOD):  # one warning a period for a flood, not one line per goal
            self.ctx.warn("goal-flood", f"goal ({g.x:.2f}, {g.y:.2f}) rejected: {reason}")
        elif not self.quiet:
            (self.ctx.log.info if ok else self.ctx.log.warning)(
                "goal (%.2f, %.2f) %s", g.x, g.y, reason if ok else f"rejected: {reason}")
        answer = P.PlanGoalAck(g.x, g.y, ok, reason, g.id, g.token, self.id, host_chunk(), os.getpid())
        if g.token is not None:
            self.answered[g.token] = answer
            if len(self.answered) > ANSWERS_KEPT:
                self.answered.popitem(last=False)
        return [(P.PLAN_GOAL_ACK, answer)] if ack else []

    def _queue_goal(self, g: P.PlanGoal) -> tuple[bool, str]:
        """The core's verdict, unless the goal's sender (its token's prefix: ``lmsim goal`` and a click session
        use ``<random>-<n>``; goals without a token are one sender) has PER_SENDER goals queued already: a
        flood from one sender (forged, or a script gone wrong) cannot fill the queue and refuse everyone
        else's goals. The queue is first in, first out, so its senders are kept alongside it."""
        q = self.planner.queue
        while len(self.senders) > len(q):
            self.senders.popleft()
        sender = g.token.rpartition("-")[0] if g.token else ""
        if Counter(self.senders)[sender] >= PER_SENDER:
            return False, f"{PER_SENDER} {FLOOD}"
        ok, reason = self.planner.add_goal(g.x, g.y)
        if ok and len(q) > len(self.senders):
            self.senders.append(sender)
        return ok, reason

    def handle(self, key: str, msg, now: float) -> list[Out]:
        if key == P.TRUTH_INIT and self.init is None:
            self.init = msg
            if self.o.plan_mode == "direct":
                return self._build(now)
            else:
                self.ready_since = now  # give the latched grid a moment to arrive
        elif key == P.GRID and self.planner is None and (self.init is None or msg.run in (None, self.init.run)):
            self.grid = OccupancyGrid.from_msg(msg)
            if self.init is not None:
                return self._build(now)
        elif key == P.PLAN_GOAL:
            if self.planner is None:
                self.pending_goals.append((msg, True))
            else:
                return self._add_goal(msg, ack=True)
        elif key.startswith(P.FILTER_STATE + "/"):
            if self.planner is None and (self.follow is None or msg.filter == self.follow):
                if len(self.early) < EARLY_MAX:
                    self.early.append(replace(msg, ids=np.zeros(0, np.int64), landmarks=np.zeros((0, 2)),
                                              landmark_cov=np.zeros((0, 2, 2))))
                return []
            return self._on_state(msg, now)
        return []

    def _on_state(self, msg: P.FilterState, now: float) -> list[Out]:
        if self.follow is None:
            self.follow = msg.filter
            self.ctx.log.info("following filter/state/%s", self.follow)
            if self.journal is not None:
                self.journal.follow(self.follow)
        if msg.filter == self.follow and self.planner is not None and self._answers(msg) and not self.held:
            if self.sent == 0:
                self.first_step = msg.step
            return self._command(msg.step, msg.pose, now)
        return []

    def _answers(self, msg: P.FilterState) -> bool:
        """A state of the followed run for exactly the step last commanded; the first state may be any step (a
        planner that restarts without a journal resumes from the newest state). The sim executes only
        commanded steps, so a state of any other step is forged (or of the past: a filter replaying): it is
        ignored, counted and warned about. Believed, a state ahead of the commanded step would make the
        planner command a step the sim never reaches, and re-send that command for ever."""
        if self.init is not None and msg.run not in (None, self.init.run):
            return False
        if self.sent == 0 or msg.step == self.last_cmd_step:
            return True
        if msg.step > self.last_cmd_step:  # a past step is a filter replaying its history: normal, quiet
            self.ignored_states += 1
            self.ctx.warn("state-ahead", f"filter/state/{msg.filter} for step {msg.step}, past the commanded step "
                          f"{self.last_cmd_step} (forged): ignored ({self.ignored_states} so far)")
        return False

    def tick(self, now: float) -> list[Out]:
        if self.held and now >= self.deadline():
            out, self.held = self.held, []
            self.t_cmd = now
            return out
        if self.last_cmd is not None and not self.held and not self.finished and now - self.t_cmd > RESEND_S:
            # No state for the last command: the command or the state was lost (a sim, filter or router
            # restart). The sim drops a command it already executed, so sending it again is safe.
            self.t_cmd = now
            if self.sent == 1 and self.first_step and self.resends_of_cmd >= FIRST_RESENDS:
                return self._restart_from_init(now)
            self.resent += 1
            self.resends_of_cmd += 1
            self.ctx.warn("resend", f"no filter state for step {self.last_cmd.step} after {RESEND_S:.1f} s: "
                          "sending its command again, and asking the filter's history for the state")
            return [(P.CMD, self.last_cmd), *self._fetch_answer()]
        if self.planner is None and self.init is None and now - self.t_started > self.o.wait:
            return list(self.fail(f"no sim/truth/init after {self.o.wait:.0f} s: is the simulator running?"))
        if self.planner is None and self.init is not None and self.ready_since is not None \
                and now - self.ready_since > KICKOFF_S:
            return self._build(now)  # no grid came: blank map
        if self.planner is not None and self.sent == 0 and not self.held and now - self.ready_since > KICKOFF_S \
                and self.ctx.matched(P.CMD):
            # The filter's step-0 state may have gone out before we subscribed: start from the initial pose.
            return self._command(0, self.init.pose, now)
        return []

    def _fetch_answer(self) -> list[Out]:
        """The state of the commanded step may be what was lost (a link closed under load, a sample Zenoh's
        cache no longer held): the followed filter keeps its states behind ``history/filter/state/<name>``, so
        ask it, once at a time (the sim drops the re-sent command if it executed it, and nothing else would
        bring that state again). It comes back as an ordinary input, and is answered as if it came live."""
        if self.follow is None or self.fetching or self.init is None:
            return []
        self.fetching = True
        step = max(1, self.last_cmd_step)
        return [(P.FETCH, P.Fetch(f"{P.FILTER_STATE}/{self.follow}", step, step, self.init.run))]

    def on_fetched(self, key: str, fetched: P.Fetched, now: float) -> list[Out]:
        self.fetching = False
        if fetched.count and fetched.lo == self.last_cmd_step - 1:  # it came, and the next command went out
            self.fetched += fetched.count
        return []

    def deadline(self) -> float:
        return self.deadline_for(self.sent) if self.held else math.inf

    def _restart_from_init(self, now: float) -> list[Out]:
        """The first state this planner believed (any step is believed first: a planner restarted without its
        journal resumes from the newest) was never answered: the sim is not at that step, so the state was
        forged. Start from the initial pose, as when the filter's step-0 state came before we subscribed."""
        self.ignored_states += 1
        self.ctx.log.warning("the first filter state (step %d) got no answer to %d commands: not the sim's (forged); "
                             "starting from the initial pose", self.first_step, self.resends_of_cmd + 1)
        self.sent, self.last_cmd, self.last_cmd_step, self.first_step = 0, None, 0, None
        self.planner = self.core_before
        if self.planner is not None and self.init is not None:
            return self._command(0, self.init.pose, now)
        return []

    def _command(self, step: int, pose: np.ndarray, now: float) -> list[Out]:
        if self.o.steps and self.sent >= self.o.steps:
            self.finished = True
            return []
        if self.journal is not None and not self.quiet:  # before anyone sees the command
            self.journal.state(step, float(pose[0]), float(pose[1]), float(pose[2]))
        if self.sent == 0:  # the core as before any command: a first state found forged starts again from it
            self.core_before = copy.deepcopy(self.planner)
        fwd, ang, changed = self.planner.step(pose)
        if self._goals_done():  # the run ends at this step: no command for the next one
            self.finished = True
            self.ctx.log.info("step %d: the last goal is reached (%d goals); stopping (--after-goals stop)", step,
                              self.planner.goals_reached)
            return [(P.PLAN_PATH, self._path_msg(step))]
        self.last_cmd = P.Cmd(fwd, ang, step + 1, self.init.run)
        self.resends_of_cmd = 0
        self.t_cmd = self.t_answer = now
        out: list[Out] = [(P.CMD, self.last_cmd)]
        self.last_cmd_step = step + 1
        self.sent += 1
        if changed:
            out.append((P.PLAN_PATH, self._path_msg(step)))
        self._say_status(step)
        if self.o.steps and self.sent >= self.o.steps:
            self.finished = True
        if not self.o.fast:  # real time: step k+1 goes out no earlier than k * dt after the first
            if self.t0 is None:
                self.t0 = now
            if now < self.deadline_for(self.sent) and not self.finished:
                self.held = out
                return []
        return out

    def _say_status(self, step: int) -> None:
        if self.planner.status != self.last_status:
            self.last_status = self.planner.status
            if not self.quiet:
                self.ctx.log.info("step %d: %s", step, self.planner.status)

    def _goals_done(self) -> bool:
        """--after-goals stop: every goal of the command line is reached and none is left queued or pursued."""
        p = self.planner
        return (self.o.after_goals == "stop" and bool(self.o.goal) and self.o.plan_mode in ("goal", "direct")
                and p.goals_reached >= len(self.o.goal) and p.goal is None and not p.queue)

    def _path_msg(self, step: int) -> P.PlanPath:
        return P.PlanPath(step, step * self.init.dt, self.planner.path, self.planner.goal, self.o.plan_mode,
                          self.planner.goals_reached)

    def close(self) -> None:
        if self.journal is not None:
            self.journal.close()

    def deadline_for(self, sent: int) -> float:
        return self.t0 + (sent - 1) * self.init.dt

    def status(self) -> str:
        reached = self.planner.goals_reached if self.planner else 0
        resent = f", {self.resent} re-sent" if self.resent else ""
        ignored = f", {self.ignored_states} states for uncommanded steps ignored" if self.ignored_states else ""
        fetched = f", {self.fetched} state(s) from the filter's history" if self.fetched else ""
        return f"sent {self.sent} commands; goals reached {reached}{resent}{fetched}{ignored}"


NODE = NodeDef(
    command="planner", summary="goal pursuit: A* + pure pursuit, autonomous or local planning",
    options=PlannerOptions,
    # Goals through a ring read between steps: composed with the sim and the filter, a --fast loop is one
    # chain of direct calls for the whole run, which an ordinary input would wait for.
    inputs=lambda o: (Port(P.TRUTH_INIT), Port(P.GRID), Port(f"{P.FILTER_STATE}/{o.filter or '*'}"),
                      Port(P.PLAN_GOAL, observe=True, keep=MAX_QUEUED_GOALS)),
    outputs=lambda o: (Port(P.CMD), Port(P.PLAN_PATH), Port(P.PLAN_GOAL_ACK)),
    make=PlannerLogic)
