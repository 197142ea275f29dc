"""Pure pursuit of a world path (or of a single point) for the unicycle vehicle.

Each step the controller pares the path (drops the points the vehicle has passed),
chooses a lookahead point and steers toward it:

* lookahead: the radius starts at ``lookahead_dist_init`` and grows in steps of
  ``lookahead_step`` up to ``lookahead_dist_max``; the lookahead point is the first
  path point (searching along the path from the vehicle's nearest point) at least
  that far away. The radius stops growing as soon as the straight line to the
  point would stray more than the gain set's ``corridor`` from the path between,
  so the lookahead is long on straights and short at corners and doorways.
* command: heading error a = bearing to the lookahead point; ang = k_ang * a,
  fwd = d_max * max(0, 1 - |a| / slow_angle), reduced to ``k_stop * distance``
  near the final point; both clipped to the constraints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lmsim_zenoh.core.geometry import wrap
from lmsim_zenoh.core.motion import Constraints


@dataclass(frozen=True)
class Gains:
    """A pursuit gain set.

    k_ang: angular command per radian of heading error (then clipped to th_max).
    slow_angle: heading error (rad) at which the forward command reaches 0; smaller
        values turn more on the spot (sharp turns through doorways).
    speed: fraction of d_max used on straights.
    k_stop: near the final point fwd <= k_stop * distance, so the vehicle creeps in.
    corridor: how far (m) the line to the lookahead point may stray from the path.
    """

    k_ang: float
    slow_angle: float
    speed: float
    k_stop: float
    corridor: float


GAINS: dict[str, Gains] = {
    # gentler steering, full speed, wide lookahead: open spaces and tracks
    "loose": Gains(k_ang=0.6, slow_angle=1.6, speed=1.0, k_stop=0.25, corridor=0.35),
    # stronger steering, slows hard on heading error: tight turns through doorways
    "tight": Gains(k_ang=1.2, slow_angle=0.7, speed=0.8, k_stop=0.2, corridor=0.15),
}


class PurePursuit:
    """Pure-pursuit controller; ``mode="path"`` follows a path, ``"direct"`` heads straight for a goal."""

    def __init__(self, constraints: Constraints, lookahead_dist_init: float = 0.2,
                 lookahead_dist_max: float = 2.0, gains: str | Gains = "loose", mode: str = "path",
                 goal_tolerance: float = 0.15, lookahead_step: float = 0.1, pare_radius: float = 0.15):
        if mode not in ("path", "direct"):
            raise ValueError(f"unknown pursuit mode {mode!r} (choose path or direct)")
        if isinstance(gains, str):
            if gains not in GAINS:
                raise ValueError(f"unknown gain set {gains!r} (choose from {', '.join(GAINS)})")
            gains = GAINS[gains]
        self.constraints = constraints
        self.gains = gains
        self.mode = mode
        self.l_init, self.l_max, self.l_step = lookahead_dist_init, lookahead_dist_max, lookahead_step
        self.goal_tolerance = goal_tolerance
        self.pare_radius = pare_radius
        self.slow_near_goal = True
        self._path = np.zeros((0, 2))
        self.lookahead: np.ndarray | None = None
        self._radii_for: tuple[float, float, float] | None = None
        self._radii_cache = np.zeros(0)

    # -- path handling --------------------------------------------------------------------------
    def set_path(self, path) -> None:
        """Follow a new path (sequence of world (x, y)); in direct mode only its last point counts."""
        p = np.asarray(path, dtype=np.float64).reshape(-1, 2)
        self._path = p[-1:].copy() if self.mode == "direct" else p.copy()
        self.lookahead = None

    def set_goal(self, x: float, y: float) -> None:
        self.set_path([(x, y)])

    @property
    def path(self) -> np.ndarray:
        """The remaining (pared) path."""
        return self._path

    @property
    def goal(self) -> tuple[float, float] | None:
        return (float(self._path[-1, 0]), float(self._path[-1, 1])) if len(self._path) else None

    def distance_to_goal(self, pose) -> float:
        g = self.goal
        return math.inf if g is None else math.hypot(g[0] - pose[0], g[1] - pose[1])

    def done(self, pose) -> bool:
        """True when within the goal tolerance of the final point (or there is no path)."""
        return self.distance_to_goal(pose) <= self.goal_tolerance

    def _pare(self, pos: np.ndarray) -> None:
        """Drop the points before the nearest one (looking a little ahead) and those within pare_radius."""
        p = self._path
        if len(p) <= 1:
            return
        w = p[: min(len(p), 40)]
        dx, dy = w[:, 0] - pos[0], w[:, 1] - pos[1]
        d = np.sqrt(dx * dx + dy * dy)
        i = int(d.argmin())
        # Then past the points still within pare_radius (their distances are in d while inside the window).
        dl = d.tolist()
        x0, y0 = float(pos[0]), float(pos[1])
        while i < len(p) - 1:
            di = dl[i] if i < len(dl) else math.sqrt((float(p[i, 0]) - x0) ** 2 + (float(p[i, 1]) - y0) ** 2)
            if di >= self.pare_radius:
                break
            i += 1
        if i:
            self._path = p[i:]

    def _radii(self) -> np.ndarray:
        """The lookahead radii l_init, l_init + l_step, ... up to l_max (kept while the three stay the same)."""
        key = (self.l_init, self.l_max, self.l_step)
        if self._radii_for != key:
            n_r = int(np.floor((self.l_max - self.l_init) / self.l_step + 1e-9)) + 1
            self._radii_cache = self.l_init + self.l_step * np.arange(max(n_r, 0))
            self._radii_for = key
        return self._radii_cache

    def _choose_lookahead(self, pos: np.ndarray) -> np.ndarray:
        """Grow the radius from l_init by l_step up to l_max; the lookahead point is the first path
        point at least that far, as long as the chord to it stays within the corridor of the path.

        All radii are evaluated in a few array operations on x and y apart (this runs every step of the
        closed loop, on small arrays: the number of numpy calls, not the arithmetic, is its cost).
        """
        p = self._path
        px, py = p[:, 0] - pos[0], p[:, 1] - pos[1]  # path points relative to the vehicle
        d = np.sqrt(px * px + py * py)
        last = len(p) - 1
        best = last if d[-1] < self.l_init else None
        radii = self._radii()
        if not len(radii):
            return p[best if best is not None else 0]
        # The first point at least r away is the first where the running maximum of d reaches r.
        reach = np.maximum.accumulate(d)
        if reach[-1] >= radii[-1]:  # no radius looks past the first point beyond the largest: the same answer
            n = int(reach.searchsorted(radii[-1])) + 1
            px, py, d, reach = px[:n], py[:n], d[:n], reach[:n]
        first_at = reach.searchsorted(radii)  # len(d) where no point is that far
        first = first_at.tolist()
        k_has = int(first_at.searchsorted(len(d)))  # radii with a point that far (a prefix: first grows)
        jmax = first[k_has - 1] if k_has else 0
        off: list[float] = []
        if jmax > 0:
            # Distance of each earlier point q = p[:jmax] to each chord from the vehicle to p[first[k]].
            tgt = first_at[:k_has, None]
            bx, by = px[tgt], py[tgt]
            denom = np.maximum(bx * bx + by * by, 1e-12)
            qx, qy = px[None, :jmax], py[None, :jmax]
            t = (qx * bx + qy * by) / denom
            np.minimum(np.maximum(t, 0.0, out=t), 1.0, out=t)  # clip to the segment (np.clip costs more)
            ex, ey = qx - t * bx, qy - t * by
            dist = np.sqrt(ex * ex + ey * ey)
            dist *= np.arange(jmax)[None, :] < tgt  # only the points before each target
            off = dist.max(axis=1).tolist()
        corridor = self.gains.corridor
        for k, j in enumerate(first):
            if k >= k_has:
                best = last  # the whole remaining path is within the radius
                break
            if best is not None and j > 0 and off[k] > corridor:
                break  # the chord would cut too far off the path: keep the shorter lookahead
            best = j
        return p[best if best is not None else 0]

    # -- control ----------------------------------------------------------------------------------
    def command(self, pose) -> tuple[float, float]:
        """The (fwd, ang) command for this step, clipped to the constraints; (0, 0) when done."""
        if len(self._path) == 0 or self.done(pose):
            return 0.0, 0.0
        pos = np.asarray(pose[:2], dtype=np.float64)
        if self.mode == "path":
            self._pare(pos)
            target = self._choose_lookahead(pos)
        else:
            target = self._path[-1]
        self.lookahead = target
        g, c = self.gains, self.constraints
        err = wrap(math.atan2(target[1] - pos[1], target[0] - pos[0]) - float(pose[2]))
        ang = g.k_ang * err
        fwd = g.speed * c.d_max * max(0.0, 1.0 - abs(err) / g.slow_angle)
        if self.slow_near_goal:
            fwd = min(fwd, g.k_stop * self.distance_to_goal(pose))
        # Do not overshoot the final point: the step lands at most at its distance.
        fwd = min(fwd, self.distance_to_goal(pose) * max(0.0, math.cos(err)) + 1e-9)
        return c.clip(fwd, ang)
