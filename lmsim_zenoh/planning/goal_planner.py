"""Goal planner core (no bus): A* on the inflated grid + pure pursuit, one command per step.

Modes:

* ``goal``: plans to each goal given with :meth:`Planner.add_goal`; further goals
  queue behind the current one. An unreachable goal is dropped with a status
  reason and the planner sends zero commands until it gets another goal.
* ``auto``: keeps choosing random reachable free goals itself (at least
  ``auto_min_dist`` away).
* ``local``: looks only ``local_planner_dist`` ahead: among a fan of directions
  around the heading it finds the clear ones (a straight line free in the inflated
  grid), takes the run of clear directions nearest the heading and aims at its
  middle; replanned every ``replan_every`` steps. This laps a looping track.
* ``direct``: straight pursuit of each goal, no grid needed.

When the vehicle's own cell is occupied in the inflated grid (it can drift close
to a wall) the search starts from the nearest free cell.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

from lmsim_zenoh.core.geometry import WORLD_BOUND
from lmsim_zenoh.core.motion import Constraints
from lmsim_zenoh.planning.astar import astar
from lmsim_zenoh.planning.occupancy import OccupancyGrid
from lmsim_zenoh.planning.pursuit import PurePursuit

MODES = ("goal", "auto", "local", "direct")
MAX_QUEUED_GOALS = 1000  # goals waiting behind the current one; more are rejected


@dataclass(frozen=True)
class PlannerParams:
    """Tuning of :class:`Planner` (defaults follow the reference's params.yaml where it has one)."""

    local_planner_dist: float = 1.8
    lookahead_dist_init: float = 0.2
    lookahead_dist_max: float = 2.0
    diagonal: bool = True
    gains: str = "tight"
    goal_tolerance: float = 0.15
    replan_every: int = 5  # local mode: steps between replans
    replan_off_path: float = 1.0  # goal/auto: replan when this far (m) from the path
    auto_min_dist: float = 3.0  # auto mode: minimum distance to a new random goal
    fan_half_angle: float = 1.57  # local mode: fan of directions, +- this around the heading
    fan_rays: int = 37
    bound: float = WORLD_BOUND  # world bound when there is no grid (direct mode)


def off_map_reason(x: float, y: float, grid: OccupancyGrid | None, bound: float) -> str:
    """Why (x, y) cannot be a goal on this map ("" if it can): not finite, or off the grid (or off
    +-``bound`` without a grid). Obstacles are judged by :class:`Planner`, which knows its mode."""
    if not (math.isfinite(x) and math.isfinite(y)):
        return "goal is not a finite point"
    if grid is None:
        return "" if abs(x) <= bound and abs(y) <= bound else f"goal ({x:.2f}, {y:.2f}) is off the map (+-{bound:g} m)"
    if not grid.contains(x, y):
        return f"goal ({x:.2f}, {y:.2f}) is off the map (+-{grid.bound:g} m)"
    return ""


class Planner:
    """Chooses the vehicle command each step; see the module docstring for the modes."""

    def __init__(self, grid: OccupancyGrid | None, constraints: Constraints, mode: str = "goal",
                 rng: np.random.Generator | None = None, params: PlannerParams | None = None):
        if mode not in MODES:
            raise ValueError(f"unknown planner mode {mode!r} (choose from {', '.join(MODES)})")
        self.params = params or PlannerParams()
        if grid is None and mode != "direct":
            grid = OccupancyGrid.blank(self.params.bound)
        self.grid = grid
        self.constraints = constraints
        self.mode = mode
        self.rng = rng if rng is not None else np.random.default_rng()
        p = self.params
        self.pursuit = PurePursuit(constraints, p.lookahead_dist_init, p.lookahead_dist_max,
                                   gains="loose" if mode == "local" else p.gains,
                                   mode="direct" if mode == "direct" else "path",
                                   goal_tolerance=p.goal_tolerance)
        self.pursuit.slow_near_goal = mode != "local"
        self.queue: deque[tuple[float, float]] = deque()
        self.goal: tuple[float, float] | None = None
        self.goals_reached = 0
        self.status = "idle: waiting for a goal" if mode in ("goal", "direct") else "starting"
        self._steps = 0
        self._free_cells: np.ndarray | None = None
        self._fan_for: tuple | None = None
        self._fan_cache: tuple = ()

    # -- goals ----------------------------------------------------------------------------------
    def check_goal(self, x: float, y: float) -> str:
        """Why (x, y) cannot be a goal on this planner's map ("" if it can): off the map, in an obstacle or
        too close to one (the same verdict :meth:`add_goal` gives; ``lmsim demo`` asks it before a run starts)."""
        reason = off_map_reason(x, y, self.grid, self.params.bound)
        if reason or self.grid is None:
            return reason
        if self.grid.is_occupied(x, y, inflated=False):
            return f"goal ({x:.2f}, {y:.2f}) is inside an obstacle"
        if self.grid.is_occupied(x, y, inflated=True):
            return f"goal ({x:.2f}, {y:.2f}) is too close to an obstacle"
        return ""

    def add_goal(self, x: float, y: float) -> tuple[bool, str]:
        """Queue a goal; returns (accepted, reason). Off-map or occupied goals are rejected."""
        if self.mode in ("auto", "local"):
            return False, f"goals are chosen by the planner in {self.mode} mode"
        reason = self.check_goal(float(x), float(y))
        if reason:
            return False, reason
        if len(self.queue) >= MAX_QUEUED_GOALS:  # a flood of goals (forged, or a script gone wrong)
            return False, f"{MAX_QUEUED_GOALS} goals are queued already"
        self.queue.append((float(x), float(y)))
        return True, "queued" if self.goal is not None or len(self.queue) > 1 else "accepted"

    @property
    def path(self) -> np.ndarray:
        """The current (remaining) world path as an (n, 2) array."""
        return self.pursuit.path.copy()

    # -- planning -------------------------------------------------------------------------------
    def _start_cell(self, x: float, y: float) -> tuple[int, int] | None:
        g = self.grid
        r, c = g.world_to_cell(x, y)
        if g.in_bounds(r, c) and not g.inflated[r, c]:
            return r, c
        if self._free_cells is None:
            self._free_cells = np.argwhere(~g.inflated)
        if len(self._free_cells) == 0:
            return None
        k = int(np.argmin(((self._free_cells - (r, c)) ** 2).sum(axis=1)))
        return int(self._free_cells[k, 0]), int(self._free_cells[k, 1])

    def _plan_to(self, pose, goal: tuple[float, float]) -> bool:
        """Plan A* from the pose to the goal; sets the pursuit path. False if unreachable."""
        g = self.grid
        start = self._start_cell(float(pose[0]), float(pose[1]))
        cell = g.world_to_cell(*goal)
        if start is None:
            self.status = "no free cell on the map"
            return False
        cells = astar(g.inflated, start, cell, diagonal=self.params.diagonal)
        if cells is None:
            self.status = f"goal ({goal[0]:.2f}, {goal[1]:.2f}) unreachable"
            return False
        pts = g.cells_to_world(np.array(cells))
        pts[-1] = goal
        self.pursuit.set_path(pts)
        self.status = f"following a {len(pts)}-point path to ({goal[0]:.2f}, {goal[1]:.2f})"
        return True

    def _random_goal(self, pose) -> tuple[float, float] | None:
        """A random free cell reachable from the pose (same 4-connected free component)."""
        g = self.grid
        start = self._start_cell(float(pose[0]), float(pose[1]))
        if start is None:
            return None
        _, labels = cv2.connectedComponents((~g.inflated).astype(np.uint8), connectivity=4)
        cells = np.argwhere(labels == labels[start])
        pts = g.cells_to_world(cells)
        far = np.hypot(pts[:, 0] - pose[0], pts[:, 1] - pose[1]) >= self.params.auto_min_dist
        choices = pts[far] if far.any() else pts
        if len(choices) == 0:
            return None
        x, y = choices[int(self.rng.integers(len(choices)))]
        return float(x), float(y)

    def _fan(self) -> tuple[np.ndarray, np.ndarray, list[float], list[float]]:
        """The local fan: ray angles relative to the heading, sample distances along each ray (kept while the
        parameters and the grid's resolution stay the same)."""
        p, g = self.params, self.grid
        key = (p, g.resolution)
        if self._fan_for != key:
            rel = np.linspace(-p.fan_half_angle, p.fan_half_angle, p.fan_rays)
            # Skip the first samples: near a wall the vehicle's own surroundings may be inflated.
            skip = min(0.4, 0.5 * p.local_planner_dist)
            dists = np.arange(skip, p.local_planner_dist + 1e-9, 0.5 * g.resolution)
            self._fan_cache = (rel, dists, rel.tolist(), np.abs(rel).tolist())
            self._fan_for = key
        return self._fan_cache

    def _local_target(self, pose) -> tuple[float, float] | None:
        """The free point local_planner_dist ahead in the clear direction nearest the heading."""
        g, p = self.grid, self.params
        x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
        rel, dists, rel_l, abs_rel = self._fan()
        ang = th + rel
        px = x + np.cos(ang)[:, None] * dists[None, :]
        py = y + np.sin(ang)[:, None] * dists[None, :]
        cols = np.floor((px - g.origin[0]) / g.resolution).astype(int)
        rows = g.rows - 1 - np.floor((py - g.origin[1]) / g.resolution).astype(int)
        inside = (rows >= 0) & (rows < g.rows) & (cols >= 0) & (cols < g.cols)
        occ = np.ones_like(inside)
        occ[inside] = g.inflated[rows[inside], cols[inside]]
        clear = (~occ.any(axis=1)).tolist()
        # Runs of consecutive clear rays; pick the run holding the ray nearest the heading (the first such).
        best: tuple[float, int, int] | None = None
        i, n = 0, len(clear)
        while i < n:
            if not clear[i]:
                i += 1
                continue
            j = i
            while j + 1 < n and clear[j + 1]:
                j += 1
            near = min(abs_rel[i : j + 1])
            if best is None or near < best[0]:
                best = (near, i, j)
            i = j + 1
        if best is None:
            return None
        _, r0, r1 = best
        a = th + 0.5 * (rel_l[r0] + rel_l[r1])
        if not clear[(r0 + r1) // 2]:  # cannot happen for a run, but stay safe
            a = th + rel_l[r0 + (r1 - r0 + 1) // 2]
        d = p.local_planner_dist
        return x + d * math.cos(a), y + d * math.sin(a)

    # -- stepping -------------------------------------------------------------------------------
    def step(self, pose) -> tuple[float, float, bool]:
        """Command for the next step given the current pose estimate: (fwd, ang, path_changed)."""
        self._steps += 1
        if self.mode == "local":
            return self._step_local(pose)
        changed = False
        if self.goal is not None and self.pursuit.done(pose):
            self.goals_reached += 1
            self.goal = None
            self.pursuit.set_path(np.zeros((0, 2)))
            self.status = f"goal reached ({self.goals_reached} so far)"
            changed = True
        if self.goal is None:
            changed = self._next_goal(pose) or changed
            if self.goal is None:
                return 0.0, 0.0, changed
        elif self.mode != "direct" and self._off_path(pose):
            if not self._plan_to(pose, self.goal):
                self.goal = None
                self.pursuit.set_path(np.zeros((0, 2)))
                return 0.0, 0.0, True
            changed = True
        fwd, ang = self.pursuit.command(pose)
        return fwd, ang, changed

    def _next_goal(self, pose) -> bool:
        """Pursue the first queued goal that can be reached (auto mode: queue a random one first); True when a
        goal was taken from the queue. Left without a goal, its status says idle unless it says why ("goal reached",
        "goal ... unreachable")."""
        if not self.queue and self.mode == "auto":
            nxt = self._random_goal(pose)
            if nxt is not None:
                self.queue.append(nxt)
        changed = False
        while self.queue and self.goal is None:
            goal = self.queue.popleft()
            if self.mode == "direct":
                self.pursuit.set_goal(*goal)
                self.goal = goal
                self.status = f"heading straight for ({goal[0]:.2f}, {goal[1]:.2f})"
            elif self._plan_to(pose, goal):
                self.goal = goal
            changed = True
        if self.goal is None and not self.status.startswith("goal") and self.mode != "auto":
            self.status = "idle: waiting for a goal"
        return changed

    def _off_path(self, pose) -> bool:
        p = self.pursuit.path
        if len(p) == 0:
            return False
        return float(np.hypot(p[:, 0] - pose[0], p[:, 1] - pose[1]).min()) > self.params.replan_off_path

    def _step_local(self, pose) -> tuple[float, float, bool]:
        changed = False
        if len(self.pursuit.path) == 0 or self._steps % self.params.replan_every == 1 \
                or self.params.replan_every <= 1:
            target = self._local_target(pose)
            if target is None:
                self.pursuit.set_path(np.zeros((0, 2)))
                self.goal = None
                self.status = "local: no clear direction ahead, turning on the spot"
                return 0.0, self.constraints.th_max, True
            n = max(2, int(self.params.local_planner_dist / 0.1) + 1)
            self.pursuit.set_path(np.linspace((float(pose[0]), float(pose[1])), target, n))
            self.goal = target
            self.status = "local: following the free space ahead"
            changed = True
        fwd, ang = self.pursuit.command(pose)
        return fwd, ang, changed
