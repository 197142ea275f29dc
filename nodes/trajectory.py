"""``lmsim trajectory``: the nearest-neighbour landmark tour, one ``sim/cmd`` per step.

The tour is one run of the simulator: its k-th command is for the run's step k (a pure function of the
map, the initial pose and the seed), so a tour restarted with its simulator sends its commands from
step 1 again; the simulator drops those it has executed (it replays them from its journal) and the run
goes on as if nothing happened. A tour restarted alone, while its simulator kept the run's later steps,
sees their measurements (live, or from the history): when the sim executed this tour's own command at
such a step, the tour goes on from the next one. When the sim executed another command there (forged
commands, or another command source), the tour goes on from there as well, warned and counted, since the
sim drops every command up to that step; and when the sim then does not answer with the tour's own
commands (the measurement itself was forged), it goes back to the last step the sim answered. A forged
command or measurement costs a stall or the forged steps, never the run.

Real time: one command every dt. ``--fast``: as fast as the pipeline takes them,
keeping at most ``--window`` commands ahead of the last ``sim/meas`` seen and at most
``--lead`` steps ahead of the slowest of the ``--follow`` filters (flow control, no sleeps), so
nothing is lost however slow the simulator or those filters are (only named filters pace the
tour: no other publisher of ``filter/state`` can hold it). A filter whose state has not advanced for
``FOLLOW_S`` (cut off, killed) stops pacing the run, so it cannot stall it; when it advances
again (catching up from the history), or joins late, it paces from where it is: the tour never
lets it fall further behind than it was then, and goes on at half its pace until it is within the
lead again. Silence is not taken at its word: a followed filter silent for ``ASK_S`` while commands are
ahead of it is asked, through its history (``history/filter/state/<name>``), how far it is (its states may
be what was lost, on a link closed under load, not its progress): the answer's newest step paces the tour
from there, and a live filter that does not answer (too busy) keeps pacing it; only a filter whose history
answers and has not advanced, or is unreachable (killed, cut off), stops pacing after ``FOLLOW_S``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from lmsim_zenoh.core.fleet import TOUR_STREAM, robot_stream
from lmsim_zenoh.core.motion import Constraints
from lmsim_zenoh.core.options import comma_list, opt
from lmsim_zenoh.core.tour import Tour, TourConfig
from lmsim_zenoh.runtime.node import LogicBase, NodeDef, Out, Port, check_robot, robot_option
from lmsim_zenoh.runtime.pacing import FOLLOW_S, Follower, FollowPacing
from lmsim_zenoh.runtime.retry import Backoff
from lmsim_zenoh.wire import protocol as P

DRAIN_S = 10.0  # after the last command: wait this long at most for its measurement
STALL_WARN_S = 5.0
RESEND_S = 0.5  # no new sim/meas for this long: send the unanswered commands again (lost in a fault)
MAX_RUNS_AHEAD = 8  # runs whose newest measurement beyond the tour is kept (one is this tour's)
ASK_S = 0.5  # a followed filter silent this long, with commands ahead of it, is asked its history how far it is


@dataclass(frozen=True)
class TrajectoryOptions:
    steps: int = opt(1000, "number of commands (num_iterations)", run="steps")
    seed: int = opt(0, "seed of the noisy landmark copy", run="seed")
    fast: bool = opt(False, "as fast as the pipeline allows instead of 1/dt in real time", run="fast")
    window: int = opt(8, "--fast: commands allowed ahead of the last sim/meas received")
    follow: str = opt("", "--fast: filters (state names, comma-separated) that pace the tour, e.g. ekf_slam,naive "
                      "(default: none, the sim alone paces it)")
    lead: int = opt(1000, "--fast: steps allowed ahead of the slowest --follow filter")
    landmark_noise: float = opt(0.2, "uniform +- noise on the map copy (m)")
    visitation_threshold: float = opt(3.0, "distance that counts as visited (m)")
    wait: float = opt(30.0, "seconds to wait for the simulator")
    robot: int = opt(0, "the fleet robot this tour drives: its keys robot/<id>/..., its start pose and its own "
                     "stream of the seed (0: today's keys and tour)")

    def check(self) -> None:
        if self.steps < 0 or self.window < 1 or self.lead < 1:
            raise ValueError("--steps must be >= 0, --window >= 1 and --lead >= 1")
        check_robot(self.robot)
        if not all(P.valid_name(n) for n in self.followed()):
            raise ValueError(f"--follow {self.follow!r}: filter names are letters, digits, '_', '-', '.'")

    def followed(self) -> list[str]:
        return comma_list(self.follow)


class TrajectoryLogic(LogicBase):
    """Builds the tour from the latched init and map, then sends its commands (paced or flow-controlled)."""

    def __init__(self, o: TrajectoryOptions) -> None:
        self.o = o
        self.init: P.TruthInit | None = None
        self.landmarks: P.TruthLandmarks | None = None
        self.last_meas = 0
        self.commands = None  # iterator over the tour, once built
        self.sent = 0
        self.t0 = self.t_started = self.t_progress = self.t_resend = 0.0
        self.t_done: float | None = None
        self.unanswered: dict[int, P.Cmd] = {}  # sent, no sim/meas for that step yet
        self.resent = 0
        self.follow = frozenset(o.followed()) if o.fast else frozenset()  # the filters that pace the tour
        self.pacing: FollowPacing | None = None  # --fast: the --follow filters seen (made at start, with the log)
        self.ahead_meas: dict[str | None, P.Meas] = {}  # by run: the newest measurement of a step beyond the tour's
        self._probe = None  # a second copy of the tour, checking what the sim executed ahead of this one
        self._probe_step = 0
        self._probe_cmd: tuple[float, float] | None = None
        self.caught_up = 0  # times the tour skipped to where the sim already was
        self.foreign = 0  # steps the sim executed with another command than this tour's (forged, another source)
        self.jumped_from: int | None = None  # the last step answered before such a skip, until the sim answers
        self.asking: set[str] = set()  # followed filters whose history is being asked how far they are
        # Per followed filter, the back-off of those queries when they go unanswered: capped below FOLLOW_S, so a
        # live filter too busy to answer is asked again (and kept pacing) before its silence would end it.
        self.asks: dict[str, Backoff] = {}
        self.from_history = 0  # times a followed filter's history said it was further on than its states showed

    def start(self, ctx, now: float) -> list[Out]:
        super().start(ctx, now)
        self.t_started = now
        self.pacing = FollowPacing(self.o.lead, ctx.log)
        return []

    @property
    def followers(self) -> dict[str, Follower]:
        return self.pacing.followers if self.pacing is not None else {}

    def handle(self, key: str, msg, now: float) -> list[Out]:
        if key == P.TRUTH_INIT:
            if self.init is not None and msg.run != self.init.run:
                self.ctx.warn("other-run-init", f"ignoring sim/truth/init of run {P.printable(msg.run)}: a second "
                              f"simulator in this namespace? this tour follows run {self.init.run}")
            if self.init is None or msg.run == self.init.run:  # one run: another's init is forged or stale
                self.init = msg
                if self.landmarks is not None and self.landmarks.run not in (None, msg.run):
                    self.landmarks = None  # another sim's map came first: wait for this run's
        elif key == P.TRUTH_LANDMARKS:
            if self.init is None or msg.run in (None, self.init.run):
                self.landmarks = msg
        elif key == P.MEAS and self.init is None:
            self._ahead(msg)  # the history of a sim that ran on, before its init: kept by run
        elif key == P.MEAS and msg.run == self.init.run:
            self._measured(msg, now)
        elif key.startswith(P.FILTER_STATE + "/") and self.init is not None and msg.run in (None, self.init.run) \
                and msg.filter in self.follow:
            self._followed_state(key, msg, now)
        return self._pump(now)

    def _measured(self, msg: P.Meas, now: float) -> None:
        """A measurement of this run: of a step this tour commanded, it moves the window (see _ahead for the
        others)."""
        if self.last_meas < msg.step <= self.sent:
            sent = self.unanswered.get(msg.step)
            if sent is not None and (sent.fwd, sent.ang) == tuple(msg.cmd):
                self.jumped_from = None  # the sim executed this tour's command: no going back
            elif sent is not None:
                self.foreign += 1
                self.ctx.warn("not-ours", f"sim/meas for step {msg.step} executed another command than this tour's "
                              f"(another command source, or forged; {self.foreign} step(s) so far)")
            self.last_meas, self.t_progress = msg.step, now
            for s in [s for s in self.unanswered if s <= msg.step]:
                del self.unanswered[s]
        elif msg.step > self.sent:
            self._ahead(msg)

    def _followed_state(self, key: str, msg: P.FilterState, now: float) -> None:
        """A state of a --follow filter of this run paces the tour, unless it is past the commands sent."""
        if msg.step <= self.sent:
            self._follow(msg.filter, msg.step, now)
        else:  # no filter is past the commands sent: believed, it would end the pacing for good
            self.ctx.warn("state-ahead", f"{key} at step {msg.step}, past the {self.sent} commands this tour "
                          "sent (forged, or a run this tour has not caught up with): not paced by it")

    def _ahead(self, msg: P.Meas) -> None:
        """A measurement of a step this tour has not sent: the sim ran on while this tour was restarted (or it
        is forged). The newest is kept for :meth:`_catch_up`."""
        old = self.ahead_meas.get(msg.run)
        if msg.step <= self.o.steps and (old is None or msg.step > old.step) and \
                (old is not None or len(self.ahead_meas) < MAX_RUNS_AHEAD):
            self.ahead_meas[msg.run] = msg

    def _catch_up(self, now: float) -> bool:
        """When the sim executed this tour's own command at the newest step ahead of the tour, go on from the
        next one (the tour's commands are a pure function of the step) instead of sending the executed ones
        again, which the sim drops; a forged or another source's measurement (another command) is ignored.
        Tried when the tour is built and when its commands go unanswered, so the check runs once per stall."""
        msg = self.ahead_meas.get(self.init.run)
        self.ahead_meas.clear()
        if msg is None or self.commands is None or msg.step <= self.sent:
            return False
        if self._executed_here(msg):
            self.ctx.log.info("the sim is at step %d already: the tour goes on from step %d", msg.step, msg.step + 1)
        else:  # the sim drops every command up to msg.step: waiting for it would wedge the tour for good
            self.foreign += 1
            self.jumped_from = self.last_meas
            self.ctx.warn("not-ours", f"sim/meas for step {msg.step} (ahead of this tour's {self.sent}) executed "
                          "another command than this tour's (another command source, or forged): the tour goes on "
                          f"from step {msg.step + 1}, and back from step {self.last_meas + 1} if the sim does not "
                          f"answer ({self.foreign} time(s))")
        self.commands, self._probe = self._probe, None
        self.sent = self.last_meas = msg.step
        self.unanswered.clear()
        self.t_progress = now
        if not self.o.fast:
            self.t0 = now - msg.step * self.init.dt  # the next command is due now
        self.caught_up += 1
        return True

    def _jump_back(self, now: float) -> bool:
        """After going on from a measurement of another command's step that the sim never answered since (a
        forged measurement far ahead of the sim), go back to the last step the sim answered and send from
        there: a forged measurement costs the run a stall, never the run."""
        if self.jumped_from is None:
            return False
        step, self.jumped_from = self.jumped_from, None
        self.ctx.warn("jump-back", f"no sim/meas after going on from step {self.sent}: back to step {step + 1}")
        self.commands, self._probe = iter(self._new_tour()), None
        for _ in range(step):
            next(self.commands)
        self.sent = self.last_meas = step
        self.unanswered.clear()
        self.t_progress = now
        if not self.o.fast:
            self.t0 = now - step * self.init.dt
        return True

    def _executed_here(self, msg: P.Meas) -> bool:
        """Whether the command the sim executed at ``msg.step`` is this tour's for that step (a second copy of
        the tour, advanced as far as asked: a later check goes on from where the last one stopped)."""
        if self._probe is None or msg.step <= self._probe_step:
            self._probe, self._probe_step, self._probe_cmd = iter(self._new_tour()), 0, None
        while self._probe_step < msg.step:
            self._probe_cmd = next(self._probe)
            self._probe_step += 1
        return self._probe_cmd is not None and tuple(self._probe_cmd) == tuple(msg.cmd)

    def _follow(self, name: str, step: int, now: float) -> None:
        self.pacing.follow(name, step, self.sent, now)

    def _paced(self, step: int, now: float) -> bool:
        return self.pacing.paced(step, now)

    def tick(self, now: float) -> list[Out]:
        return self._pump(now) + self._resend(now) + self._ask_progress(now)

    def _ask_progress(self, now: float) -> list[Out]:
        """Ask the history of each followed filter silent for ASK_S (see the module docstring) for its newest
        state: one step, the one the tour has (its answer's end marker says the newest the filter keeps)."""
        out: list[Out] = []
        for name, f in self.followers.items():
            ask = self.asks.setdefault(name, Backoff(max_s=FOLLOW_S / 2))
            if name in self.asking or not f.pacing or self.sent <= f.step or now - f.t < ASK_S or not ask.due(now):
                continue
            self.asking.add(name)
            step = max(1, f.step)
            out.append((P.FETCH, P.Fetch(f"{P.FILTER_STATE}/{name}", step, step, self.init.run)))
        return out

    def on_fetched(self, key: str, fetched: P.Fetched, now: float) -> list[Out]:
        name = key[len(P.FILTER_STATE) + 1:]
        self.asking.discard(name)
        f, ask = self.followers.get(name), self.asks.get(name)
        if f is None or ask is None:
            return []
        if fetched.answered:
            ask.answered()
            if fetched.last is not None and f.step < fetched.last <= self.sent:  # further on than its states said
                self.from_history += 1
                self._follow(name, fetched.last, now)
        elif ask.no_answer(now, fetched.alive) and fetched.alive and f.pacing:
            # Reachable but not answering (too busy): slow is not dead, it keeps pacing. Unreachable (killed, cut
            # off): its silence ends its pacing after FOLLOW_S as before, not holding the run up meanwhile.
            f.t = now
        return self._pump(now)

    def _resend(self, now: float) -> list[Out]:
        """Commands lost in flight (a sim restart, a router restart) are sent again, not waited for; unless the
        sim is further on already (this tour was restarted alone): then the tour goes on from there."""
        if not self.unanswered or now - self.t_progress < RESEND_S or now - self.t_resend < RESEND_S:
            return []
        if self._catch_up(now) or self._jump_back(now):
            return self._pump(now)
        self.t_resend = now
        self.resent += len(self.unanswered)
        self.ctx.warn("resend", f"no sim/meas for {now - self.t_progress:.1f} s: sending {len(self.unanswered)} "
                      f"command(s) from step {min(self.unanswered)} again")
        return [(P.CMD, c) for _, c in sorted(self.unanswered.items())]

    def deadline(self) -> float:
        if self.commands is not None and not self.o.fast and self.sent < self.o.steps:
            return self.t0 + self.sent * self.init.dt
        return math.inf

    def _new_tour(self) -> Tour:
        o, init = self.o, self.init
        return Tour(self.landmarks.xy, init.pose, init.constraints or Constraints(),
                    TourConfig(o.landmark_noise, o.visitation_threshold, o.steps),
                    # robot k >= 1 of a fleet: its own stream, as core.fleet.robot_tours draws it
                    robot_stream(o.seed, o.robot, TOUR_STREAM) if o.robot else np.random.default_rng(o.seed))

    def _build(self, now: float) -> None:
        o, init, lms = self.o, self.init, self.landmarks
        self.commands = iter(self._new_tour())
        self.t0, self.t_progress = now, now
        self.ctx.log.info("tour over %d landmarks, %d steps, %s", len(lms.ids), o.steps,
                          "fast" if o.fast else f"real time at {1 / init.dt:.0f} Hz")
        self._catch_up(now)  # the sim may be further on already (its history came before the map)

    def _waiting(self, now: float) -> str | None:
        """Why the tour cannot start yet (None: it can)."""
        if self.init is None or self.landmarks is None:
            return f"no simulator: sim/truth/init and sim/truth/landmarks not received in {self.o.wait:.0f} s"
        if not self.ctx.matched(P.CMD):
            return f"no subscriber on sim/cmd after {self.o.wait:.0f} s"
        return None

    def _pump(self, now: float) -> list[Out]:
        o = self.o
        if self.commands is None:
            why = self._waiting(now)
            if why is not None:
                return list(self.fail(why)) if now - self.t_started > o.wait else []
            self._build(now)
        out = self._next_commands(now)
        if self.sent >= o.steps:
            self.t_done = self.t_done or now
            # Let the last measurements arrive before leaving, so the pipeline drains.
            if not self.finished and (self.last_meas >= o.steps or now - self.t_progress > DRAIN_S):
                wall = now - self.t0
                self.ctx.log.info("sent %d commands in %.2f s (%.0f steps/s)", o.steps, wall,
                                  o.steps / max(wall, 1e-9))
                self.finished = True
        return out

    def _next_commands(self, now: float) -> list[Out]:
        """The commands due now: within the window ahead of the last measurement (fast) or by the clock."""
        o = self.o
        out: list[Out] = []
        while self.sent < o.steps:
            k = self.sent + 1
            if o.fast and (k - self.last_meas > o.window or self._paced(k, now)):
                if now - self.t_progress > STALL_WARN_S:
                    self.ctx.warn("stall", f"no sim/meas for {STALL_WARN_S:.0f} s (last step {self.last_meas}); "
                                  "still waiting")
                break
            if not o.fast and now < self.t0 + (k - 1) * self.init.dt:
                break
            fwd, ang = next(self.commands)
            cmd = P.Cmd(fwd, ang, k, self.init.run)
            self.unanswered[cmd.step] = cmd
            out.append((P.CMD, cmd))
            self.sent = k
        return out

    def status(self) -> str:
        return (f"sent {self.sent}/{self.o.steps} commands, last sim/meas step {self.last_meas}"
                + (f", {self.resent} re-sent" if self.resent else "")
                + (f", caught up with the sim {self.caught_up} time(s)" if self.caught_up else "")
                + (f", {self.foreign} step(s) executed with another command" if self.foreign else "")
                + (f", filter progress read from a history {self.from_history} time(s)" if self.from_history else "")
                + "".join(f"; {ask.describe(f'{P.FILTER_STATE}/{n}', time.monotonic())}"
                          for n, ask in sorted(self.asks.items()) if ask.waiting()))


NODE = NodeDef(
    command="trajectory", summary="publish the nearest-neighbour landmark tour on sim/cmd",
    options=TrajectoryOptions,
    inputs=lambda o: (Port(P.TRUTH_INIT), Port(P.TRUTH_LANDMARKS), Port(P.MEAS))
    # Only the filters' progress matters: a short ring (states are large; a long one of them is many MB), of
    # which only the newest state per filter is decoded.
    + tuple(Port(f"{P.FILTER_STATE}/{n}", observe=True, keep=1024, newest=True)
            for n in (o.followed() if o.fast else ())),
    outputs=lambda o: (Port(P.CMD),),
    make=TrajectoryLogic, robot=robot_option)
