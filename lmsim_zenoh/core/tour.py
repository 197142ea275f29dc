"""Open-loop tour generator: the reference's nearest-neighbour travelling-salesman tour.

The generator works on a noisy copy of the landmark map (uniform +-landmark_noise
per coordinate), orders the landmarks by the nearest-neighbour heuristic from
the initial pose, and steers the *commanded* (noise-free) vehicle towards the
current target. A target within ``visitation_threshold`` counts as visited and
moves to the end of the list, so the tour loops until the commands run out.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from lmsim_zenoh.core.geometry import wrap
from lmsim_zenoh.core.motion import Constraints, move


@dataclass(frozen=True)
class TourConfig:
    landmark_noise: float = 0.2
    visitation_threshold: float = 3.0
    num_iterations: int = 1000


def nearest_neighbour_order(start_xy: np.ndarray, xy: np.ndarray) -> list[int]:
    """Indices of ``xy`` in nearest-neighbour order starting from ``start_xy``: each next point is the nearest
    one left (``hypot`` distance), the lowest index among equally near ones.

    Exact, and O(n) per point only in the worst case: the points left sit in a grid of about one point a
    cell, searched ring by ring outwards until no nearer point can be in the next ring; the grid is rebuilt
    coarser whenever half the points are gone, so the sparse end of a tour does not scan empty cells. (A
    plain scan of every point left is quadratic: 426 s for 10,000 landmarks in Python, a stalled sim for
    the 100,000 a scenario may have.)"""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    cur = np.asarray(start_xy, dtype=float)
    left = np.ones(len(xy), dtype=bool)
    order: list[int] = []
    grid = _Grid(xy, np.flatnonzero(left))
    while len(order) < len(xy):
        if grid.count * 2 < grid.built_with and grid.count > 64:
            grid = _Grid(xy, np.flatnonzero(left))
        i = grid.nearest(cur)
        grid.remove(i)
        left[i] = False
        order.append(i)
        cur = xy[i]
    return order


class _Grid:
    """The points left of :func:`nearest_neighbour_order`, bucketed in square cells."""

    def __init__(self, xy: np.ndarray, idx: np.ndarray) -> None:
        self.xy, self.count, self.built_with = xy, len(idx), len(idx)
        pts = xy[idx]
        self.lo = pts.min(axis=0) if len(idx) else np.zeros(2)
        span = float(np.max(pts.max(axis=0) - self.lo)) if len(idx) else 0.0
        self.size = max(span / max(np.sqrt(len(idx)), 1.0), 1e-9)
        cells = np.floor((pts - self.lo) / self.size).astype(np.int64)
        self.n = cells.max(axis=0) + 1 if len(idx) else np.ones(2, dtype=np.int64)
        self.cells: dict[tuple[int, int], list[int]] = {}
        for i, (cx, cy) in zip(idx.tolist(), cells.tolist(), strict=True):  # idx ascending: each list sorted
            self.cells.setdefault((cx, cy), []).append(i)

    def _cell(self, p: np.ndarray) -> tuple[int, int]:
        c = np.floor((p - self.lo) / self.size).astype(np.int64)
        return int(c[0]), int(c[1])

    def remove(self, i: int) -> None:
        cell = self._cell(self.xy[i])
        self.cells[cell].remove(i)
        if not self.cells[cell]:
            del self.cells[cell]
        self.count -= 1

    def nearest(self, cur: np.ndarray) -> int:
        # Rings of cells around cur's cell, clamped into the grid (cur may lie far outside it), until the grid
        # ends or the next ring is farther than the best so far: every point of ring r is at least (r - 1)
        # cells away from cur along one axis, whether cur is in the clamped cell or beyond it.
        cx, cy = (int(v) for v in np.clip(self._cell(cur), 0, self.n - 1))
        far = int(max(abs(cx), abs(cx - self.n[0] + 1), abs(cy), abs(cy - self.n[1] + 1)))
        best = (np.inf, -1)
        for r in range(far + 1):
            if (r - 1) * self.size > best[0]:
                break
            found = [i for cell in _ring(cx, cy, r) for i in self.cells.get(cell, ())]
            if found:
                ids = np.asarray(found)
                d = np.hypot(self.xy[ids, 0] - cur[0], self.xy[ids, 1] - cur[1])
                k = int(np.lexsort((ids, d))[0])  # nearest, then lowest index
                if (float(d[k]), int(ids[k])) < best:
                    best = (float(d[k]), int(ids[k]))
        return best[1]


def _ring(cx: int, cy: int, r: int) -> list[tuple[int, int]]:
    """The cells at Chebyshev distance ``r`` from (cx, cy)."""
    if r == 0:
        return [(cx, cy)]
    top = [(x, cy + r) for x in range(cx - r, cx + r + 1)] + [(x, cy - r) for x in range(cx - r, cx + r + 1)]
    return top + [(cx - r, y) for y in range(cy - r + 1, cy + r)] + [(cx + r, y) for y in range(cy - r + 1, cy + r)]


class Tour:
    """Yields ``num_iterations`` commands (fwd, ang) within the constraints."""

    def __init__(self, landmarks_xy: np.ndarray, init_pose: np.ndarray, constraints: Constraints,
                 cfg: TourConfig, rng: np.random.Generator) -> None:
        xy = np.asarray(landmarks_xy, dtype=float).reshape(-1, 2)
        self.noisy_xy = xy + rng.uniform(-cfg.landmark_noise, cfg.landmark_noise, size=xy.shape)
        self.cfg = cfg
        self.constraints = constraints
        self.pose = np.asarray(init_pose, dtype=float).copy()
        self.targets = deque(nearest_neighbour_order(self.pose[:2], self.noisy_xy))

    def command_for(self, pose: np.ndarray) -> tuple[float, float]:
        """The next command from ``pose``, marking targets visited as the vehicle gets near them."""
        c = self.constraints
        if not self.targets:
            return 0.0, c.th_max  # no landmarks: turn on the spot, still within the constraints
        for _ in range(len(self.targets)):
            tgt = self.noisy_xy[self.targets[0]]
            if np.hypot(*(tgt - pose[:2])) > self.cfg.visitation_threshold:
                break
            self.targets.rotate(-1)  # visited: to the end of the list
        tgt = self.noisy_xy[self.targets[0]]
        err = wrap(np.arctan2(tgt[1] - pose[1], tgt[0] - pose[0]) - pose[2])
        # Slow down while turning hard so the vehicle doesn't circle around a close target.
        fwd = c.d_max * max(0.2, np.cos(err)) if abs(err) < np.pi / 2 else 0.2 * c.d_max
        return c.clip(fwd, err)

    def __iter__(self) -> Iterator[tuple[float, float]]:
        for _ in range(self.cfg.num_iterations):
            fwd, ang = self.command_for(self.pose)
            self.pose = move(self.pose, fwd, ang)
            yield fwd, ang
