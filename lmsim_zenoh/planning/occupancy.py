"""Occupancy grid of the square world [-bound, bound]^2 built from a map image.

Convention (the same as :class:`lmsim_zenoh.wire.protocol.Grid`): the image covers the
whole world, row 0 is the top of the map (largest y), ``origin`` is the world's
lower-left corner (-bound, -bound) and ``resolution = 2 * bound / size``. Cell
(r, c) has its centre at x = origin[0] + (c + 0.5) * res,
y = origin[1] + (rows - r - 0.5) * res.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from lmsim_zenoh.core.geometry import WORLD_BOUND
from lmsim_zenoh.wire.protocol import Grid


def _load_bgr(src: str | Path | np.ndarray) -> np.ndarray:
    """Read an image as 8-bit BGR; transparent pixels are composited onto white."""
    if isinstance(src, np.ndarray):
        img = src
    else:
        img = cv2.imread(str(src), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise FileNotFoundError(f"cannot read map image {str(src)!r}")
    if img.dtype != np.uint8:
        top = 65535.0 if img.dtype == np.uint16 else float(max(img.max(), 1))
        img = np.clip(img.astype(np.float64) * (255.0 / top), 0, 255).astype(np.uint8)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.ndim != 3 or img.shape[2] not in (1, 3, 4):
        raise ValueError(f"unsupported map image shape {img.shape}")
    if img.shape[2] == 1:
        return cv2.cvtColor(img[:, :, 0], cv2.COLOR_GRAY2BGR)
    if img.shape[2] == 4:
        alpha = img[:, :, 3:4].astype(np.float64) / 255.0
        out = img[:, :, :3].astype(np.float64) * alpha + 255.0 * (1.0 - alpha)
        return np.round(out).astype(np.uint8)
    return img


def inflate(raw: np.ndarray, balloon: int) -> np.ndarray:
    """Dilate ``raw`` by a disc of radius ``balloon`` cells (no-op for balloon <= 0)."""
    if balloon <= 0:
        return raw.copy()
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * balloon + 1, 2 * balloon + 1))
    return cv2.dilate(raw.astype(np.uint8), kernel).astype(bool)


@dataclass
class OccupancyGrid:
    """Boolean occupancy (``raw``) and its inflation (``inflated``) over [-bound, bound]^2."""

    raw: np.ndarray  # rows x cols bool, True = occupied
    inflated: np.ndarray  # raw dilated by ``balloon`` cells
    bound: float
    image_png: bytes = b""  # colour display image (PNG bytes)

    @classmethod
    def from_image(cls, src: str | Path | np.ndarray, bound: float = WORLD_BOUND, size: int = 150,
                   threshold: int = 200, balloon: int = 2) -> OccupancyGrid:
        """Threshold an image (path or array): cells with gray < ``threshold`` are occupied."""
        if size < 1 or bound <= 0:
            raise ValueError("size must be >= 1 and bound > 0")
        bgr = cv2.resize(_load_bgr(src), (size, size), interpolation=cv2.INTER_AREA)
        raw = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY) < threshold
        ok, png = cv2.imencode(".png", bgr)
        return cls(raw, inflate(raw, balloon), float(bound), png.tobytes() if ok else b"")

    @classmethod
    def blank(cls, bound: float = WORLD_BOUND, size: int = 150) -> OccupancyGrid:
        """An all-free grid."""
        raw = np.zeros((size, size), dtype=bool)
        ok, png = cv2.imencode(".png", np.full((size, size, 3), 255, np.uint8))
        return cls(raw, raw.copy(), float(bound), png.tobytes() if ok else b"")

    @property
    def rows(self) -> int:
        return int(self.raw.shape[0])

    @property
    def cols(self) -> int:
        return int(self.raw.shape[1])

    @property
    def resolution(self) -> float:
        return 2.0 * self.bound / self.cols

    @property
    def origin(self) -> tuple[float, float]:
        return (-self.bound, -self.bound)

    def world_to_cell(self, x: float, y: float) -> tuple[int, int]:
        """The (row, col) containing world point (x, y); may be off the grid (see :meth:`in_bounds`)."""
        res = self.resolution
        ox, oy = self.origin
        return self.rows - 1 - math.floor((y - oy) / res), math.floor((x - ox) / res)

    def cell_to_world(self, row: int, col: int) -> tuple[float, float]:
        """World coordinates of the centre of cell (row, col)."""
        res = self.resolution
        return (self.origin[0] + (col + 0.5) * res, self.origin[1] + (self.rows - row - 0.5) * res)

    def cells_to_world(self, cells: np.ndarray) -> np.ndarray:
        """Vectorised :meth:`cell_to_world` for an (n, 2) array of (row, col); returns (n, 2) x, y."""
        cells = np.asarray(cells, dtype=np.float64).reshape(-1, 2)
        res = self.resolution
        x = self.origin[0] + (cells[:, 1] + 0.5) * res
        y = self.origin[1] + (self.rows - cells[:, 0] - 0.5) * res
        return np.stack([x, y], axis=1)

    def in_bounds(self, row: int, col: int) -> bool:
        return 0 <= row < self.rows and 0 <= col < self.cols

    def contains(self, x: float, y: float) -> bool:
        """True if the world point lies on the map."""
        return self.in_bounds(*self.world_to_cell(x, y))

    def is_occupied(self, x: float, y: float, inflated: bool = True) -> bool:
        """Occupancy at a world point; points off the map count as occupied."""
        r, c = self.world_to_cell(x, y)
        if not self.in_bounds(r, c):
            return True
        return bool((self.inflated if inflated else self.raw)[r, c])

    def occupied_fraction(self, inflated: bool = False) -> float:
        return float((self.inflated if inflated else self.raw).mean())

    def to_msg(self) -> Grid:
        return Grid(self.rows, self.cols, self.resolution, self.origin, self.raw.copy(),
                    self.inflated.copy(), self.image_png)

    @classmethod
    def from_msg(cls, msg: Grid) -> OccupancyGrid:
        """Rebuild from the wire form; the world must be square and centred on the origin."""
        bound = 0.5 * msg.resolution * msg.cols
        if msg.rows != msg.cols or abs(msg.origin[0] + bound) > 1e-6 or abs(msg.origin[1] + bound) > 1e-6:
            raise ValueError("grid message does not describe a square world centred on the origin")
        return cls(np.asarray(msg.raw, dtype=bool).reshape(msg.rows, msg.cols),
                   np.asarray(msg.inflated, dtype=bool).reshape(msg.rows, msg.cols), float(bound),
                   bytes(msg.image_png))
