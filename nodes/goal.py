"""``lmsim goal X Y``: send a goal point to the planner on ``plan/goal`` (the reference's click)."""

from __future__ import annotations

import argparse
import logging
import math

from lmsim_zenoh import protocol as P
from lmsim_zenoh.bus import Bus, UsageError, bus_config_from_args

log = logging.getLogger("lmsim.goal")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("x", type=float, help="goal x (m)")
    p.add_argument("y", type=float, help="goal y (m)")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for a planner; default %(default)s")


def run(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.x) and math.isfinite(args.y)):
        raise UsageError("the goal must be finite numbers")
    with Bus(bus_config_from_args(args), "goal", log) as bus:
        pub = bus.publisher(P.PLAN_GOAL)
        if not pub.wait_matched(args.timeout):
            log.error("no planner is listening on %s (waited %.0f s)", pub.key, args.timeout)
            return 1
        pub.put(P.PlanGoal(args.x, args.y))
        log.info("sent goal (%.2f, %.2f) on %s", args.x, args.y, pub.key)
    return 0
