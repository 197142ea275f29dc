"""The landmark world: a map from landmark id to (x, y).

Maps come from four sources, as in the reference: random (rejection sampling
with a minimum separation), a regular grid, the fixed 20-landmark demo map, or
a CSV file of ``id,x,y`` rows.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lmsim_zenoh.core.config import MAX_LANDMARKS
from lmsim_zenoh.core.geometry import MAX_COORD

# The reference's fixed 20-landmark "demo" map, ids 0..19 in this order.
DEMO_LANDMARKS: tuple[tuple[float, float], ...] = (
    (6.2945, 8.1158),
    (-7.4603, 8.2675),
    (2.6472, -8.0492),
    (-4.43, 0.9376),
    (9.1501, 9.2978),
    (-6.8477, 9.4119),
    (9.1433, -0.2925),
    (6.0056, -7.1623),
    (-1.5648, 8.3147),
    (5.8441, 9.1898),
    (3.1148, -9.2858),
    (6.9826, 8.6799),
    (3.5747, 5.1548),
    (4.8626, -2.1555),
    (3.1096, -6.5763),
    (4.1209, -9.3633),
    (-4.4615, -9.0766),
    (-8.0574, 6.4692),
    (3.8966, -3.658),
    (9.0044, -9.3111),
)


@dataclass(frozen=True)
class LandmarkMap:
    """Landmark ids (int array, n) and positions (float array, n x 2), in matching order."""

    ids: np.ndarray
    xy: np.ndarray

    def __post_init__(self) -> None:
        if self.ids.shape[0] != self.xy.shape[0] or self.xy.ndim != 2 or self.xy.shape[1] != 2:
            raise ValueError("ids and xy must have matching lengths and xy must be n x 2")
        if len(set(self.ids.tolist())) != len(self.ids):
            raise ValueError("landmark ids must be unique")

    def __len__(self) -> int:
        return int(self.ids.shape[0])


def random_map(rng: np.random.Generator, num: int, bound: float, min_sep: float,
               max_tries: int = 1_000_000) -> LandmarkMap:
    """``num`` landmarks uniform in [-bound, bound]^2, rejecting any closer than ``min_sep`` to another."""
    pts: list[np.ndarray] = []
    tries = 0
    while len(pts) < num:
        tries += 1
        if tries > max_tries:
            raise ValueError(f"could not place {num} landmarks with min_sep {min_sep} within bound {bound}")
        p = rng.uniform(-bound, bound, size=2)
        if all(np.hypot(*(p - q)) >= min_sep for q in pts):
            pts.append(p)
    return LandmarkMap(np.arange(num), np.array(pts, dtype=float).reshape(-1, 2))


def grid_map(bound: float, step: float) -> LandmarkMap:
    """Landmarks on a square grid of spacing ``step`` covering [-bound, bound]^2, centred on the origin."""
    if step <= 0:
        raise ValueError("grid_step must be positive")
    k = int(np.floor(bound / step + 1e-9))
    axis = np.arange(-k, k + 1) * step
    xx, yy = np.meshgrid(axis, axis)
    xy = np.column_stack([xx.ravel(), yy.ravel()])
    return LandmarkMap(np.arange(len(xy)), xy)


def demo_map() -> LandmarkMap:
    xy = np.array(DEMO_LANDMARKS, dtype=float)
    return LandmarkMap(np.arange(len(xy)), xy)


def load_csv(path: str | Path) -> LandmarkMap:
    """Read ``id,x,y`` rows; a header row and blank or ``#`` lines are skipped."""
    ids: list[int] = []
    xy: list[tuple[float, float]] = []
    try:
        with open(path, newline="") as fh:
            rows = list(csv.reader(fh))
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a landmark file (expected text rows id,x,y)") from None
    for row in rows:
        if not row or row[0].strip().startswith("#"):
            continue
        if len(ids) >= MAX_LANDMARKS:
            raise ValueError(f"{path}: more than {MAX_LANDMARKS:,} landmarks (the most a scenario may have)")
        try:
            i, x, y = int(row[0]), float(row[1]), float(row[2])
        except (ValueError, IndexError):
            if not ids:  # header line
                continue
            raise ValueError(f"{path}: bad landmark row {row!r}") from None
        if not (math.isfinite(x) and math.isfinite(y) and max(abs(x), abs(y)) <= MAX_COORD):
            raise ValueError(f"{path}: landmark {i} at ({x}, {y}) not finite or beyond +-{MAX_COORD:g} m")
        ids.append(i)
        xy.append((x, y))
    if not ids:
        raise ValueError(f"{path}: no landmarks")
    return LandmarkMap(np.array(ids, dtype=np.int64), np.array(xy, dtype=float))
