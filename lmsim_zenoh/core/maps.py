"""The map images we ship in ``configs/maps``, drawn with our own cv2 code.

Every image covers the default world [-bound, bound]^2, bound = ``WORLD_BOUND`` (row 0 at the top,
largest y). Regenerate with ``python -m lmsim_zenoh.core.maps configs/maps``.

* ``blank.png``: all white (no obstacles).
* ``building.png``: a floor plan: outer walls, a corridor across the middle and
  seven rooms with 1.7 m doorways. The top-right room is entered only from the
  top-middle room, the bottom room at x in [1, 5] only from its right-hand
  neighbour, so goals there need two doorways.
* ``track.png`` + ``track_landmarks.csv``: a looping track course in the style of
  the reference's IGVC course: dark-green outside (occupied), a 2.8 m wide grey
  road (free) with black borders, and barrels (landmarks) in pairs just outside
  both road edges. Start on the road at :data:`TRACK_START` heading along it
  (counter-clockwise); the same pose is in the CSV's ``# start: x y yaw`` header.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import cv2
import numpy as np

from lmsim_zenoh.core.geometry import WORLD_BOUND

BOUND = WORLD_BOUND
PX = 600  # image side in pixels
WALL_PX = 6  # wall thickness (0.2 m)
TRACK_WIDTH = 2.8  # road width in metres
TRACK_BORDER = 0.13  # black border width in metres
BARREL_RADIUS = 0.15
BARREL_OFFSET = 0.25  # barrel centre beyond the road edge, metres
BARREL_SPACING = 2.2  # arclength between consecutive barrel pairs (one each side of the road)

GREEN = (40, 100, 40)  # BGR
GREY = (215, 215, 215)
BARREL = (20, 60, 160)


def _px(x: float, y: float) -> tuple[int, int]:
    """World (x, y) -> integer pixel (u, v) with v = 0 at the top."""
    s = PX / (2.0 * BOUND)
    return int(round((x + BOUND) * s)), int(round((BOUND - y) * s))


def _m(metres: float) -> int:
    return max(1, int(round(metres * PX / (2.0 * BOUND))))


def blank() -> np.ndarray:
    return np.full((PX, PX, 3), 255, np.uint8)


def building() -> np.ndarray:
    """Floor plan; walls are (x0, y0, x1, y1) segments in metres, doorways are gaps."""
    img = blank()
    walls = [
        # outer walls
        (-9.5, -9.5, 9.5, -9.5), (9.5, -9.5, 9.5, 9.5), (9.5, 9.5, -9.5, 9.5), (-9.5, 9.5, -9.5, -9.5),
        # corridor top wall (y = 1.2): doors to room A at x [-7, -5.3] and room B at x [-1, 0.7]
        (-9.5, 1.2, -7.0, 1.2), (-5.3, 1.2, -1.0, 1.2), (0.7, 1.2, 9.5, 1.2),
        # top rooms A | B | C; C only through its door from B at y [6, 7.7]
        (-3.0, 1.2, -3.0, 9.5), (3.0, 1.2, 3.0, 6.0), (3.0, 7.7, 3.0, 9.5),
        # a partial wall inside room A
        (-9.5, 5.5, -6.0, 5.5),
        # corridor bottom wall (y = -1.2): doors to D [-8, -6.3], E [-3, -1.3], G [6.5, 8.2]
        (-9.5, -1.2, -8.0, -1.2), (-6.3, -1.2, -3.0, -1.2), (-1.3, -1.2, 6.5, -1.2), (8.2, -1.2, 9.5, -1.2),
        # bottom rooms D | E | F | G; F only through its door from G at y [-7, -5.3]
        (-5.0, -1.2, -5.0, -9.5), (1.0, -1.2, 1.0, -9.5), (5.0, -1.2, 5.0, -5.3), (5.0, -7.0, 5.0, -9.5),
        # a desk block in room E
        (-3.0, -6.0, -1.0, -6.0),
    ]
    for x0, y0, x1, y1 in walls:
        cv2.line(img, _px(x0, y0), _px(x1, y1), (0, 0, 0), WALL_PX, lineType=cv2.LINE_8)
    return img


def track_centreline(n: int = 720) -> np.ndarray:
    """Closed centreline of the track as an (n, 2) array of world points, counter-clockwise."""
    t = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    r = 6.4 + 1.3 * np.cos(2.0 * t) + 0.5 * np.sin(3.0 * t)
    return np.stack([r * np.cos(t) - 0.2, r * np.sin(t) * 0.95], axis=1)


def _normals(c: np.ndarray) -> np.ndarray:
    tang = np.roll(c, -1, axis=0) - np.roll(c, 1, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    return np.stack([-tang[:, 1], tang[:, 0]], axis=1)  # left normal (towards the inside)


def track_start() -> tuple[float, float, float]:
    """Start pose on the centreline at its first point, heading along the track."""
    c = track_centreline()
    d = c[1] - c[-1]
    return (round(float(c[0, 0]), 3), round(float(c[0, 1]), 3), round(math.atan2(d[1], d[0]), 4))


TRACK_START = track_start()


def track_landmarks() -> np.ndarray:
    """Barrel positions (n, 2): pairs just outside both road edges every BARREL_SPACING metres."""
    c = track_centreline()
    seg = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)[:-1]])
    normals = _normals(c)
    rng = np.random.default_rng(7)
    out = []
    for sk in np.arange(0.5, s[-1] + seg[-1] - 0.5, BARREL_SPACING):
        for side in (1.0, -1.0):
            i = int(np.searchsorted(s, sk + float(rng.uniform(-0.2, 0.2))))
            off = TRACK_WIDTH / 2 + BARREL_OFFSET + float(rng.uniform(0.0, 0.1))
            out.append(c[i % len(c)] + side * off * normals[i % len(c)])
    return np.array(out)


def track() -> np.ndarray:
    img = np.empty((PX, PX, 3), np.uint8)
    img[:] = GREEN
    pts = np.array([_px(x, y) for x, y in track_centreline()], np.int32).reshape(-1, 1, 2)
    cv2.polylines(img, [pts], True, (0, 0, 0), _m(TRACK_WIDTH + 2 * TRACK_BORDER), lineType=cv2.LINE_8)
    cv2.polylines(img, [pts], True, GREY, _m(TRACK_WIDTH), lineType=cv2.LINE_8)
    for x, y in track_landmarks():
        cv2.circle(img, _px(x, y), _m(BARREL_RADIUS), BARREL, -1, lineType=cv2.LINE_AA)
    return img


def write_landmarks_csv(path: Path, lms: np.ndarray, start: tuple[float, float, float]) -> None:
    lines = [f"# start: {start[0]} {start[1]} {start[2]}", "id,x,y"]
    lines += [f"{i},{x:.4f},{y:.4f}" for i, (x, y) in enumerate(lms)]
    path.write_text("\n".join(lines) + "\n")


def write_all(out_dir: str | Path) -> list[Path]:
    """Draw every map into ``out_dir``; returns the files written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for name, fn in (("blank", blank), ("building", building), ("track", track)):
        p = out / f"{name}.png"
        cv2.imwrite(str(p), fn())
        files.append(p)
    p = out / "track_landmarks.csv"
    write_landmarks_csv(p, track_landmarks(), TRACK_START)
    files.append(p)
    return files


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m lmsim_zenoh.core.maps OUT_DIR", file=sys.stderr)
        return 2
    for p in write_all(args[0]):
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
