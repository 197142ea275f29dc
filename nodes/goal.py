"""``lmsim goal X Y``: send a goal point to the planner on ``plan/goal`` (the reference's click), and
say what the planner made of it.

Each goal carries a token; the planner answers it on ``plan/goal_ack`` once its planning core had the
goal (taken, or rejected and why). :class:`GoalLogic` is also the goal publisher of click-to-goal
(nodes/click_goal.py), which feeds it one goal per click instead of one from the command line.
"""

from __future__ import annotations

import math
import secrets
from dataclasses import dataclass, field, replace

from lmsim_zenoh.core.geometry import MAX_COORD
from lmsim_zenoh.core.options import opt
from lmsim_zenoh.runtime.node import LogicBase, NodeDef, Out, Port
from lmsim_zenoh.wire import protocol as P

POLL_S = 0.01
RESEND_S = 0.5  # no answer this long after a goal went out: send it again (then after twice as long, ...)
SETTLE_S = 0.3  # after a goal's first answer: further answers this long are compared with it (a forged one)
MAX_PLANNERS = 64  # planner processes kept from node tokens (anyone may declare them)


@dataclass(frozen=True)
class GoalOptions:
    x: float = opt(0.0, "goal x (m)", positional=True)
    y: float = opt(0.0, "goal y (m)", positional=True)
    timeout: float = opt(5.0, "seconds to wait for a planner to take the goal")

    def check(self) -> None:
        if not all(math.isfinite(v) and abs(v) <= MAX_COORD for v in (self.x, self.y)):
            raise ValueError(f"the goal must be finite numbers within +-{MAX_COORD:g} m")


@dataclass
class _Pending:
    goal: P.PlanGoal
    give_up: float
    sent: bool = False
    resend_at: float = math.inf
    wait: float = RESEND_S
    answers: list[P.PlanGoalAck] = field(default_factory=list)
    settle_at: float = math.inf


class GoalLogic(LogicBase):
    """Publishes each queued goal once something listens on plan/goal, then waits for a planner's
    plan/goal_ack with the goal's token. ``once`` (the command line): the goal of the options; the node
    ends with exit status 0 when a planner took it, else 1 with one line: the planner's reason for
    rejecting it, no one listening, or no planner answering within the timeout (what listened was not a
    planner: a viewer or a recorder). Else goals come from :meth:`send` and each outcome is logged.

    A goal without an answer goes out again with the same token after 0.5 s, then 1 s, 2 s, ... until the
    timeout: what matched plan/goal first may not have been the planner (Zenoh peers on one machine link
    up one by one, and a router does not relay between them). lmsim's planner takes a token once and
    answers a repeat with its first answer; a planner of your own that does not answer sees the goal up to
    four times in the default 5 s.

    The outcome waits SETTLE_S after the first answer, and further for the answer of every planner process
    alive (a node token ``lmsim/nodes/planner*/<host>/<pid>``; lmsim's planner names its process in its
    answer) until the timeout: on an open bus a forger answers at once, while the planner of a busy machine
    answers later, and its answer must still be compared with the forged one."""

    def __init__(self, o: GoalOptions, once: bool = True) -> None:
        self.o = o
        self.once = once
        self.pending: list[_Pending] = []
        self.sent: list[P.PlanGoal] = []
        self.dropped: list[P.PlanGoal] = []
        self.answers: list[P.PlanGoalAck] = []
        self.resent = 0
        self.next_poll = math.inf
        self._prefix = secrets.token_hex(4)  # tokens <prefix>-<n>: this sender's, unlike any other's
        self._n = 0
        self.planners: set[tuple[str, str]] = set()  # (host, pid) of each planner process with a node token

    def start(self, ctx, now: float) -> list[Out]:
        super().start(ctx, now)
        if self.once:
            self.send(P.PlanGoal(self.o.x, self.o.y), now)
        return []  # sent from tick, once the answers' subscription is in place

    def send(self, goal: P.PlanGoal, now: float) -> None:
        """Queue a goal (from the logic's own thread: the one that calls start/handle/tick)."""
        self._n += 1
        self.pending.append(_Pending(replace(goal, token=f"{self._prefix}-{self._n}"), now + self.o.timeout))
        self.next_poll = now

    def handle(self, key: str, msg, now: float) -> list[Out]:
        if key.startswith(P.NODES + "/"):
            self._on_token(key, bool(msg))
            return []
        if key != P.PLAN_GOAL_ACK:
            return []
        p = next((p for p in self.pending if p.sent and msg.token is not None and p.goal.token == msg.token), None)
        if p is None:
            return []  # another sender's goal
        if not p.answers:
            p.settle_at, p.resend_at = now + SETTLE_S, math.inf
            self.next_poll = min(self.next_poll, p.settle_at)
        # A planner answers a repeat alike: a few answers are plenty to compare, but a live planner's first
        # answer is always kept (else a forger's 16 answers first would leave it waited for, unheard)
        if len(p.answers) < 16 or (msg.host, str(msg.pid)) in self._unanswered(p):
            p.answers.append(msg)
        return []

    def _on_token(self, key: str, alive: bool) -> None:
        parts = key.split(P.NODES + "/", 1)[-1].split("/")
        if len(parts) != 3 or not parts[0].startswith("planner"):
            return
        if not alive:
            self.planners.discard((parts[1], parts[2]))
        elif len(self.planners) < MAX_PLANNERS:
            self.planners.add((parts[1], parts[2]))

    def _unanswered(self, p: _Pending) -> set[tuple[str, str]]:
        """The live planner processes that have not answered goal ``p`` yet."""
        return self.planners - {(a.host, str(a.pid)) for a in p.answers if a.host is not None}

    def _settled(self, p: _Pending) -> list[Out]:
        """The outcome of a goal SETTLE_S after its first answer. Anyone on an open bus can answer with the
        goal's token (it is in the goal); answers that disagree (taken and rejected: one is forged) are not
        believed: the goal's outcome is unknown, never a forged "taken". (Answers that agree need no choosing:
        a planner restarted without its journal answers a repeat under another planner id.)"""
        self.pending.remove(p)
        g, msg = p.goal, p.answers[0]
        at = f"({g.x:.2f}, {g.y:.2f})"
        if len({a.accepted for a in p.answers}) > 1:
            why = (f"goal {at}: answers that disagree, with its token (from planners "
                   f"{', '.join(sorted({P.printable(a.planner or '?', 20) for a in p.answers}))}): one is forged, "
                   "none is believed")
            if self.once:
                return list(self.fail(why))
            self.dropped.append(g)
            self.ctx.log.warning("%s", why)
            return []
        self.answers.append(msg)
        reason = P.printable(msg.reason, P.MAX_REASON)  # any answerer's text, off the wire
        if msg.accepted:
            self.ctx.log.info("the planner took goal %s: %s", at, reason)
            self.finished = self.finished or self.once
            return []
        # lmsim's planner names the goal in its reason; one of your own may not
        why = f"the planner rejected the goal: {reason}" if at in reason else \
            f"the planner rejected goal {at}: {reason}"
        if self.once:
            return list(self.fail(why))
        self.ctx.log.warning("%s", why)
        return []

    def tick(self, now: float) -> list[Out]:
        if not self.pending:
            self.next_poll = math.inf
            return []
        self.next_poll = now + POLL_S
        out: list[Out] = []
        for p in [p for p in self.pending if now >= p.settle_at and (now > p.give_up or not self._unanswered(p))]:
            out += self._settled(p)
            if self.finished:
                return out
        if any(not p.sent or now >= p.resend_at for p in self.pending) and self.ctx.matched(P.PLAN_GOAL):
            for p in self.pending:
                if not p.sent:
                    p.sent = True
                    self.ctx.log.info("sent goal (%.2f, %.2f) on plan/goal", p.goal.x, p.goal.y)
                    self.sent.append(p.goal)
                elif now >= p.resend_at:
                    self.resent += 1
                    self.ctx.log.info("no answer to goal (%.2f, %.2f) yet: sent again", p.goal.x, p.goal.y)
                    p.wait *= 2
                else:
                    continue
                p.resend_at = now + p.wait
                out.append((P.PLAN_GOAL, p.goal))
        for p in [p for p in self.pending if now > p.give_up and not p.answers]:
            self.pending.remove(p)
            g = p.goal
            why = (f"no planner answered on plan/goal_ack within {self.o.timeout:g} s (what listens on plan/goal "
                   "is not a planner, or one that does not answer)" if p.sent else
                   f"no planner is listening on plan/goal (waited {self.o.timeout:g} s)")
            if self.once:
                return out + list(self.fail(f"goal ({g.x:.2f}, {g.y:.2f}): {why}"))
            self.dropped.append(g)
            self.ctx.log.warning("goal (%.2f, %.2f) dropped: %s", g.x, g.y, why)
        return out

    def deadline(self) -> float:
        return self.next_poll


NODE = NodeDef(command="goal", summary="send a goal point to the planner (plan/goal) and wait for its answer",
               options=GoalOptions, inputs=lambda o: (Port(P.PLAN_GOAL_ACK), Port(f"{P.NODES}/**")),
               outputs=lambda o: (Port(P.PLAN_GOAL),), make=GoalLogic, one_shot=True)
