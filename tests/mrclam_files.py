"""Small MRCLAM-format datasets the tests write themselves (the real files' comment headers, irregular
times, a misread barcode, a sighting of another robot), so no test needs the real dataset."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

HEAD = ("# UTIAS Multi-Robot Cooperative Localization and Mapping Dataset\n"
        "# produced by Keith Leung (keith.leung@robotics.utias.utoronto.ca) 2009\n")
FORMATS = {
    "Barcodes": "# Barcode Data Fomat:\n# Subject #    Barcode #\n",
    "Landmark": "# Landmark Groundtruth Data Fomat:\n# Subject #    x [m]    y [m]    x std-dev [m]    y std-dev [m]\n",
    "Groundtruth": "# Robot Groundtruth Data Fomat:\n# Time [s]    x [m]    y [m]    orientation [rad]\n",
    "Odometry": "# Odometry Data Fomat:\n# Time [s]    forward velocity [m/s]    angular velocity[rad/s]\n",
    "Measurement": "# Measurement Data Fomat:\n# Time [s]    Subject #    range [m]    bearing [rad]\n",
}
T_BASE = 1248444175.103  # the real logs' clock (Unix seconds), so precision is tested as it is met
ROBOTS = {1: 5, 2: 14}  # subject -> barcode
LANDMARKS = {6: (63, 2.0, 0.5), 7: (81, 0.0, 2.5), 8: (7, -2.0, -0.5), 9: (70, 1.0, -2.5)}  # subject -> barcode, x, y
MISREAD = 99  # a barcode Barcodes.dat does not list


def write(path: Path, kind: str, rows: list[str]) -> None:
    path.write_text(HEAD + FORMATS[kind] + "".join(r + "\n" for r in rows), encoding="utf-8")


def write_maps(d: Path) -> None:
    codes = {**ROBOTS, **{s: v[0] for s, v in LANDMARKS.items()}}
    write(d / "Barcodes.dat", "Barcodes", [f"{s:3d} \t {b:3d}" for s, b in sorted(codes.items())])
    write(d / "Landmark_Groundtruth.dat", "Landmark",
          [f"{s:3d} \t {x:.8f} \t {y:.8f} \t 0.00004570 \t 0.00027395" for s, (_, x, y) in LANDMARKS.items()])


def truth_at(t: np.ndarray) -> np.ndarray:
    """A smooth reference path: a circle of radius 1.5 m at 0.25 m/s (theta crosses +-pi)."""
    w = 0.25 / 1.5
    th = w * t
    return np.column_stack([1.5 * np.sin(th), -1.5 * np.cos(th), th])


def write_robot(d: Path, robot: int, duration: float = 30.0, seed: int = 0, range_sd: float = 0.05,
                bearing_sd: float = 0.01) -> None:
    """RobotN files: Vicon at ~100 Hz, odometry (true v, w plus noise) at ~67 Hz starting 0.5 s after the
    truth, sightings of every landmark within 4 m about every 0.3 s, plus one misread and one robot sighting."""
    rng = np.random.default_rng(seed)
    tg = np.cumsum(rng.uniform(0.005, 0.015, int(duration / 0.01)))
    tg = tg[tg < duration]
    gt = truth_at(tg)
    gt_rows = [f"{T_BASE + t:.3f} \t {x:.8f} \t {y:.8f} \t {math.atan2(math.sin(a), math.cos(a)):.8f}"
               for t, (x, y, a) in zip(tg, gt, strict=True)]
    write(d / f"Robot{robot}_Groundtruth.dat", "Groundtruth", gt_rows)
    to = 0.5 + np.cumsum(rng.uniform(0.008, 0.022, int(duration / 0.015)))
    to = to[to < duration - 0.3]
    odo = [f"{T_BASE + t:.3f} \t {0.25 + rng.normal(0, 0.005):6.3f} \t {0.25 / 1.5 + rng.normal(0, 0.01):6.3f}"
           for t in to]
    write(d / f"Robot{robot}_Odometry.dat", "Odometry", odo)
    rows: list[tuple[float, int, float, float]] = []
    for t in np.arange(0.7, duration - 0.5, 0.3) + rng.uniform(0, 0.05):
        x, y, a = truth_at(np.array([t]))[0]
        for _, (code, lx, ly) in LANDMARKS.items():
            r = math.hypot(lx - x, ly - y)
            b = math.atan2(ly - y, lx - x) - a
            if r < 4.0:
                rows.append((t, code, r + rng.normal(0, range_sd),
                             math.atan2(math.sin(b), math.cos(b)) + rng.normal(0, bearing_sd)))
    other = next(c for s, c in ROBOTS.items() if s != robot)
    rows += [(1.01, MISREAD, 2.0, 0.1), (1.51, other, 1.2, -0.3)]
    rows.sort(key=lambda r: r[0])
    write(d / f"Robot{robot}_Measurement.dat", "Measurement",
          [f"{T_BASE + t:.3f} \t {c:4d} \t {r:6.3f} \t {b:6.3f}" for t, c, r, b in rows])


def write_dataset(d: Path, duration: float = 30.0) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    write_maps(d)
    for i, robot in enumerate(ROBOTS):
        write_robot(d, robot, duration, seed=i)
    return d
