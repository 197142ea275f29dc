"""``lmsim goal X Y``: send a goal point to the planner on ``plan/goal`` (the reference's click)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from lmsim_zenoh import protocol as P
from lmsim_zenoh.geometry import MAX_COORD
from lmsim_zenoh.node import LogicBase, NodeDef, Out, Port
from lmsim_zenoh.options import opt

POLL_S = 0.01


@dataclass(frozen=True)
class GoalOptions:
    x: float = opt(0.0, "goal x (m)", positional=True)
    y: float = opt(0.0, "goal y (m)", positional=True)
    timeout: float = opt(5.0, "seconds to wait for a planner")

    def check(self) -> None:
        if not all(math.isfinite(v) and abs(v) <= MAX_COORD for v in (self.x, self.y)):
            raise ValueError(f"the goal must be finite numbers within +-{MAX_COORD:g} m")


class GoalLogic(LogicBase):
    """Publishes one goal as soon as a planner listens, then ends (exit 1 if none listens in time)."""

    def __init__(self, o: GoalOptions) -> None:
        self.o = o
        self.t_end = math.inf
        self.next_poll = 0.0

    def start(self, ctx, now: float) -> list[Out]:
        super().start(ctx, now)
        self.t_end = now + self.o.timeout
        return self.tick(now)

    def handle(self, key: str, msg, now: float) -> list[Out]:
        return []

    def tick(self, now: float) -> list[Out]:
        self.next_poll = now + POLL_S
        if self.ctx.matched(P.PLAN_GOAL):
            self.ctx.log.info("sent goal (%.2f, %.2f) on plan/goal", self.o.x, self.o.y)
            self.finished = True
            return [(P.PLAN_GOAL, P.PlanGoal(self.o.x, self.o.y))]
        if now > self.t_end:
            return list(self.fail(f"no planner is listening on plan/goal (waited {self.o.timeout:.0f} s)"))
        return []

    def deadline(self) -> float:
        return self.next_poll


NODE = NodeDef(command="goal", summary="send a goal point to the planner (plan/goal)", options=GoalOptions,
               inputs=lambda o: (), outputs=lambda o: (Port(P.PLAN_GOAL),), make=GoalLogic)
