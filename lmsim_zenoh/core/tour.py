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
    """Indices of ``xy`` in nearest-neighbour order starting from ``start_xy``."""
    left = list(range(len(xy)))
    order: list[int] = []
    cur = np.asarray(start_xy, dtype=float)
    while left:
        d = [float(np.hypot(*(xy[i] - cur))) for i in left]
        i = left.pop(int(np.argmin(d)))
        order.append(i)
        cur = xy[i]
    return order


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
