"""Click-to-goal, the pure part (no Zenoh, no Rerun import): a click in Rerun's viewer -> a world goal.

Rerun's notebook viewer (``rerun.notebook.Viewer.on_event``) reports a click on an entity as a
``SelectionChangeEvent`` whose ``EntitySelectionItem`` carries the picked position in the space of
the view's origin (``[x, y, None]`` in a 2D view). The viewer's world view (``WORLD_VIEW``) has the
root as its origin and the ``world`` entity scaled by ``VIEW_SCALE_XY`` (a y-up world in Rerun's y-down
2D view), so the world point is the position divided by that scale. A position comes only with a
click on an entity: the occupancy image covers the whole map when there is a grid; otherwise click a
landmark, a path or the vehicle (the picked point is where the cursor is, not the entity's centre).

The goal is checked against the map as the planner checks it (:func:`off_map_reason`); obstacles are
left to the planner, which knows its mode. Events are read by attribute, so this module works on
Rerun's own event classes without importing Rerun.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from lmsim_zenoh.core.geometry import VIEW_SCALE_XY, WORLD_BOUND
from lmsim_zenoh.planning.goal_planner import off_map_reason
from lmsim_zenoh.planning.occupancy import OccupancyGrid
from lmsim_zenoh.wire import protocol as P

WORLD_ENTITY = "/world"


@dataclass(frozen=True)
class Click:
    """One click on the world view: the goal it makes, or why it makes none (``reason``; ``goal`` None)."""

    entity: str
    position: tuple[float, ...] | None  # as the viewer reported it (view space)
    goal: tuple[float, float] | None
    reason: str = ""


@dataclass(frozen=True)
class MapArea:
    """Where a goal may lie: the occupancy grid's extent, else +-bound."""

    grid: OccupancyGrid | None = None
    bound: float = WORLD_BOUND

    @classmethod
    def from_messages(cls, init: P.TruthInit | None, grid: P.Grid | None) -> MapArea | None:
        """The area from the latched sim/truth/init and sim/grid; None before sim/truth/init arrived."""
        if init is None:
            return None
        return cls(OccupancyGrid.from_msg(grid) if grid is not None else None, init.bound or WORLD_BOUND)

    def check(self, x: float, y: float) -> str:
        return off_map_reason(x, y, self.grid, self.bound)


def view_to_world(position: Any) -> tuple[float, float]:
    """A position picked in the world view -> world metres (the inverse of the viewer's ``world`` scale).
    Raises ValueError for anything that is not two finite numbers first."""
    try:
        vx, vy = float(position[0]), float(position[1])
    except (TypeError, ValueError, IndexError, KeyError):
        raise ValueError(f"not a position: {position!r}"[:200]) from None
    if not (math.isfinite(vx) and math.isfinite(vy)):
        raise ValueError(f"not a finite position: {position!r}"[:200])
    return vx / VIEW_SCALE_XY[0], vy / VIEW_SCALE_XY[1]


def _in_world(path: Any) -> bool:
    return isinstance(path, str) and (path == WORLD_ENTITY or path.startswith(WORLD_ENTITY + "/"))


def click_from_event(event: Any, area: MapArea | None) -> Click | None:
    """The click a viewer event stands for, or None when it is none on the world (another event type, a
    deselection, a click on a plot, a view or a container). ``area`` None: the map is not known yet."""
    if getattr(event, "type", None) != "selection_change":
        return None
    items = [it for it in (getattr(event, "items", None) or ())
             if getattr(it, "type", None) == "entity" and _in_world(getattr(it, "entity_path", None))]
    if not items:
        return None
    # With several selected (shift-click), the newest is the last; prefer the last one with a position.
    with_pos = [it for it in items if getattr(it, "position", None) is not None]
    it = (with_pos or items)[-1]
    entity, pos = it.entity_path, getattr(it, "position", None)
    if pos is None:
        return Click(entity, None, None, "the viewer gave no position for this selection (click on the map)")
    shown = tuple(pos) if isinstance(pos, list | tuple) else None
    try:
        x, y = view_to_world(pos)
    except ValueError as e:
        return Click(entity, shown, None, str(e))
    if area is None:
        return Click(entity, shown, None, "no map yet (waiting for sim/truth/init)")
    reason = area.check(x, y)
    return Click(entity, shown, None if reason else (x, y), reason)
