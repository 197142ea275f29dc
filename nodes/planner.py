"""``lmsim planner``: closed-loop goal pursuit (A* + pure pursuit) on a filter's estimate.

The command for step k+1 is computed from the filter's state at step k, so the
loop runs as fast as sim -> filter -> planner allows. Modes: goal (plan to each
``plan/goal``; further goals queue), auto (random reachable goals), local (sees
only local_planner_dist ahead: laps a track), direct (straight to each goal).
With no path the planner logs why, sends zero commands and waits for a goal.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time

import numpy as np

from lmsim_zenoh import protocol as P
from lmsim_zenoh.bus import Bus, UsageError, bus_config_from_args
from lmsim_zenoh.motion import Constraints
from lmsim_zenoh.planning.occupancy import OccupancyGrid
from lmsim_zenoh.planning.planner import MODES, Planner, PlannerParams

log = logging.getLogger("lmsim.planner")
KICKOFF_S = 1.0  # no filter state this long after start: begin from the initial pose


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--plan-mode", choices=MODES, default="goal", help="planning mode; default %(default)s")
    p.add_argument("--filter", default=None, metavar="NAME",
                   help="follow filter/state/NAME (default: the first filter seen)")
    p.add_argument("--goal", nargs=2, type=float, action="append", default=[], metavar=("X", "Y"),
                   help="initial goal (repeatable; more arrive on plan/goal)")
    p.add_argument("--steps", type=int, default=0, help="stop after this many commands (0: run until stopped)")
    p.add_argument("--fast", action="store_true",
                   help="as fast as the loop goes (default: one command per dt of sim time, in real time)")
    p.add_argument("--seed", type=int, default=0, help="seed of the auto mode's goal choice")
    p.add_argument("--gains", choices=("loose", "tight"), default=None, help="pure-pursuit gain set")
    p.add_argument("--local-planner-dist", type=float, default=1.8, help="local mode look-ahead window (m)")
    p.add_argument("--goal-tolerance", type=float, default=PlannerParams.goal_tolerance,
                   help="a goal is reached when the estimate is this close (m); default %(default)s")
    p.add_argument("--no-diagonal", action="store_true", help="4-connected A* instead of 8-connected")
    p.add_argument("--wait", type=float, default=30.0, help="seconds to wait for the simulator; default %(default)s")


def run(args: argparse.Namespace) -> int:
    if args.steps < 0:
        raise UsageError("--steps must be >= 0")
    if args.filter is not None and any(c in args.filter for c in "/*$?#"):
        raise UsageError(f"bad --filter {args.filter!r}")
    if args.goal_tolerance <= 0:
        raise UsageError("--goal-tolerance must be positive")
    params = PlannerParams(local_planner_dist=args.local_planner_dist, diagonal=not args.no_diagonal,
                           goal_tolerance=args.goal_tolerance,
                           **({"gains": args.gains} if args.gains else {}))
    with Bus(bus_config_from_args(args), "planner", log) as bus:
        pub_cmd = bus.publisher(P.CMD)
        pub_path = bus.publisher(P.PLAN_PATH)
        loop = _Loop(args, params, bus, pub_cmd, pub_path)
        lock = threading.Lock()  # one message at a time: the callbacks run on one Zenoh thread per key

        def on_message(key: str, msg) -> None:
            with lock:
                if not loop.finished:
                    loop.handle(key, msg)  # a filter state is answered here: no hand-off on the loop

        for key in (P.TRUTH_INIT, P.GRID):
            bus.subscribe(key, on_message, latched=True)
        bus.subscribe(f"{P.FILTER_STATE}/{args.filter or '*'}", on_message)
        bus.subscribe(P.PLAN_GOAL, on_message)
        bus.announce()
        t_start = time.monotonic()
        while True:
            time.sleep(0.05)
            with lock:
                if loop.finished:
                    break
                if loop.planner is None and loop.init is None and time.monotonic() - t_start > args.wait:
                    log.error("no sim/truth/init after %.0f s: is the simulator running?", args.wait)
                    return 1
                loop.maybe_kickoff()
        log.info("sent %d commands; goals reached %d; %s", loop.sent, loop.planner.goals_reached if loop.planner
                 else 0, bus.error_summary())
    return 0


class _Loop:
    """The planner's closed loop: state at step k in, command for step k+1 out."""

    def __init__(self, args, params, bus: Bus, pub_cmd, pub_path) -> None:
        self.args, self.params, self.bus = args, params, bus
        self.pub_cmd, self.pub_path = pub_cmd, pub_path
        self.init: P.TruthInit | None = None
        self.grid: OccupancyGrid | None = None
        self.planner: Planner | None = None
        self.follow: str | None = args.filter
        self.pending_goals: list[tuple[float, float]] = [tuple(g) for g in args.goal]
        self.last_cmd_step = 0
        self.sent = 0
        self.ready_since: float | None = None
        self.t0: float | None = None  # wall time of the first command (real-time pacing)
        self.finished = False
        self.last_status = ""

    def _build(self) -> None:
        c = self.init.constraints or {}
        bound = self.init.bound or 10.0
        if self.grid is None and self.args.plan_mode != "direct":
            log.info("no occupancy grid on sim/grid: planning on a blank %g m map", bound)
        params = self.params if self.grid is not None else PlannerParams(
            **{**self.params.__dict__, "bound": bound})
        self.planner = Planner(self.grid, Constraints(**c) if c else Constraints(), self.args.plan_mode,
                               np.random.default_rng(self.args.seed), params)
        for g in self.pending_goals:
            self._add_goal(*g)
        self.pending_goals.clear()
        self.ready_since = time.monotonic()

    def _add_goal(self, x: float, y: float) -> None:
        ok, reason = self.planner.add_goal(x, y)
        (log.info if ok else log.warning)("goal (%.2f, %.2f) %s", x, y, reason if ok else f"rejected: {reason}")

    def handle(self, key: str, msg) -> None:
        if key == P.TRUTH_INIT and self.init is None:
            self.init = msg
            if self.args.plan_mode == "direct":
                self._build()
            else:
                self.ready_since = time.monotonic()  # give the latched grid a moment to arrive
        elif key == P.GRID and self.planner is None:
            self.grid = OccupancyGrid.from_msg(msg)
            if self.init is not None:
                self._build()
        elif key == P.PLAN_GOAL:
            if self.planner is None:
                self.pending_goals.append((msg.x, msg.y))
            else:
                self._add_goal(msg.x, msg.y)
        elif key.startswith(P.FILTER_STATE + "/"):
            if self.follow is None:
                self.follow = msg.filter
                log.info("following filter/state/%s", self.follow)
            if msg.filter == self.follow and self.planner is not None and msg.step >= self.last_cmd_step:
                self._command(msg.step, msg.pose)

    def maybe_kickoff(self) -> None:
        now = time.monotonic()
        if self.planner is None and self.init is not None and self.ready_since is not None \
                and now - self.ready_since > KICKOFF_S:
            self._build()  # no grid came: blank map
        if self.planner is not None and self.sent == 0 and now - self.ready_since > KICKOFF_S:
            # The filter's step-0 state may have gone out before we subscribed: start from the initial pose.
            if self.pub_cmd.matched():
                self._command(0, self.init.pose)

    def _command(self, step: int, pose: np.ndarray) -> None:
        if self.args.steps and self.sent >= self.args.steps:
            self.finished = True
            return
        fwd, ang, changed = self.planner.step(pose)
        if not self.args.fast:  # real time: step k+1 goes out no earlier than k * dt after the first
            if self.t0 is None:
                self.t0 = time.monotonic()
            delay = self.t0 + self.sent * self.init.dt - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        self.pub_cmd.put(P.Cmd(fwd, ang, step + 1))
        self.last_cmd_step = step + 1
        self.sent += 1
        if changed:
            goal = self.planner.goal
            self.pub_path.put(P.PlanPath(step, step * self.init.dt, self.planner.path, goal, self.args.plan_mode,
                                         self.planner.goals_reached))
        if self.planner.status != self.last_status:
            self.last_status = self.planner.status
            log.info("step %d: %s", step, self.planner.status)
        if self.args.steps and self.sent >= self.args.steps:
            self.finished = True
