"""Click-to-goal's bus part: clicks in Rerun's notebook viewer become goals on ``plan/goal``.

Not an ``lmsim`` command: it runs inside the notebook kernel that shows the viewer (started by
:class:`lmsim_zenoh.tools.notebook.ClickToGoal`, on the bus through the one adapter). It reads the latched
``sim/truth/init`` and ``sim/grid`` for the map's extent, turns each viewer event with
:func:`lmsim_zenoh.tools.goal_click.click_from_event` and sends the goals with :class:`nodes.goal.GoalLogic`
(the code of ``lmsim goal``). The planner then drives there as its mode says (A* + pure pursuit in
``goal`` mode, straight in ``direct``). Each goal carries the click's number as its id.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from lmsim_zenoh.core.options import opt
from lmsim_zenoh.nodes.goal import GoalLogic, GoalOptions
from lmsim_zenoh.runtime.node import NodeDef, Out, Port
from lmsim_zenoh.tools.goal_click import Click, MapArea, click_from_event
from lmsim_zenoh.wire import protocol as P

EVENT_POLL_S = 0.05  # how often queued viewer events are looked at
EVENTS_MAX = 1000  # viewer events held before the oldest are dropped (a flood from a broken front end)


@dataclass(frozen=True)
class ClickGoalOptions:
    timeout: float = opt(5.0, "seconds a click's goal waits for a planner to take it before it is dropped")

    def check(self) -> None:
        if not (self.timeout > 0 and math.isfinite(self.timeout)):
            raise ValueError("--timeout must be a positive number of seconds")


class ClickGoalLogic(GoalLogic):
    """Viewer events in (:meth:`on_event`, any thread), goals out on plan/goal."""

    def __init__(self, o: ClickGoalOptions) -> None:
        super().__init__(GoalOptions(timeout=o.timeout), once=False)
        self.init: P.TruthInit | None = None
        self.grid: P.Grid | None = None
        self.area: MapArea | None = None
        self.clicks: list[Click] = []  # every click on the world, with its goal or the reason for none
        self._events: deque[Any] = deque(maxlen=EVENTS_MAX)
        self._last: tuple[str, Any] | None = None
        self._stop = threading.Event()
        self.started = threading.Event()  # set once the node is on the bus (its start() ran)
        self._next_event_poll = 0.0
        self.timeline: str | None = None  # what the viewer shows: its timeline and time there (from its events)
        self.viewer_time: float | None = None
        self.listeners: list[Callable[[], None]] = []  # called (on the logic's thread) after each click or time change

    # -- any thread ---------------------------------------------------------------------------
    def on_event(self, event: Any) -> None:
        """A ``rerun.notebook`` viewer event (the ``Viewer.on_event`` callback); cheap, thread-safe."""
        self._events.append(event)

    def stop(self) -> None:
        self._stop.set()

    # -- the logic's thread ---------------------------------------------------------------------
    def start(self, ctx, now: float) -> list[Out]:
        out = super().start(ctx, now)
        self.started.set()
        return out

    def handle(self, key: str, msg, now: float) -> list[Out]:
        if key == P.PLAN_GOAL_ACK or key.startswith(P.NODES + "/"):
            return super().handle(key, msg, now)
        if key == P.TRUTH_INIT:
            self.init = msg
        elif key == P.GRID:
            self.grid = msg
        else:
            return []
        try:
            self.area = MapArea.from_messages(self.init, self.grid)
        except ValueError as e:  # a grid the planner cannot use either: judge by the bound alone
            self.ctx.warn("grid", f"sim/grid ignored: {e}")
            self.area = MapArea.from_messages(self.init, None)
        return []

    def tick(self, now: float) -> list[Out]:
        if self._stop.is_set():
            self.finished = True
            return []
        self._next_event_poll = now + EVENT_POLL_S
        changed = bool(self._events)
        while self._events:
            self._on_event(self._events.popleft(), now)
        out = super().tick(now)
        if changed:
            for listener in self.listeners:
                try:
                    listener()
                except Exception as e:  # a broken display must not stop the goals
                    self.ctx.warn("listener", f"status listener failed: {type(e).__name__}: {e}"[:300])
        return out

    def _on_event(self, event: Any, now: float) -> None:
        kind = getattr(event, "type", None)
        if kind in ("timeline_change", "time_update"):
            self.timeline = getattr(event, "timeline", self.timeline)
            self.viewer_time = getattr(event, "time", self.viewer_time)
            return
        try:
            click = click_from_event(event, self.area)
        except Exception as e:  # a front end sending something odd must never stop the node
            self.ctx.warn("event", f"viewer event ignored ({type(e).__name__}: {e})"[:300])
            return
        if click is None:
            return
        key = (click.entity, click.position)
        if key == self._last:
            return  # the viewer repeating the same selection is not a new click
        self._last = key
        self.clicks.append(click)
        if click.goal is None:
            self.ctx.log.warning("click on %s ignored: %s", P.printable(click.entity), click.reason)
            return
        self.send(P.PlanGoal(*click.goal, id=len([c for c in self.clicks if c.goal is not None])), now)

    def deadline(self) -> float:
        return min(super().deadline(), self._next_event_poll)

    def status(self) -> str:
        ok = sum(c.goal is not None for c in self.clicks)
        shown = "" if self.viewer_time is None else f"; the viewer shows {self.timeline} {self.viewer_time:g}"
        taken = sum(a.accepted for a in self.answers)
        return (f"{len(self.clicks)} clicks, {ok} goals, {len(self.sent)} sent, {taken} taken, "
                f"{len(self.answers) - taken} rejected, {len(self.dropped)} dropped{shown}")


NODE = NodeDef(command="click-goal", summary="clicks in Rerun's notebook viewer -> plan/goal",
               options=ClickGoalOptions, inputs=lambda o: (Port(P.TRUTH_INIT), Port(P.GRID), Port(P.PLAN_GOAL_ACK),
                                                                Port(f"{P.NODES}/**")),
               outputs=lambda o: (Port(P.PLAN_GOAL),), make=ClickGoalLogic)
