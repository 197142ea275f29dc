"""MRCLAM's robots at once: the cooperative EKF (lmsim_zenoh.filters.coop_ekf) against independent filters, per robot.

    python benchmarks/mrclam_coop.py DIR [--robots 1 2 3 4 5] [--dt 0.02] [--steps N] [--slam]
                                         [--blind-s 5] [--json OUT]

The robots are loaded on one clock (lmsim_zenoh.core.mrclam.load_mrclam_fleet). Each robot's noise is
calibrated from its ground truth as benchmarks/mrclam_filters.py does (lmsim_zenoh.core.calibration), and
the robot sightings' range and bearing sigmas the same way: 1.4826 x MAD of their residuals against the
Vicon poses of both robots, about the median (the median is printed: the barcode is read on the
robot's tube, not at its centre). Filters, all on the same steps and the true landmark map:

* ``ekf_loc``: five independent runs, one per robot (landmark sightings only);
* ``coop_ekf``: the joint EKF over all robots, the landmark sightings plus the robot sightings;
* ``coop_ekf W=lm``: the same with the robot sightings given the landmark sigmas (a wrong noise model);
* ``ekf_slam`` (``--slam``): five independent SLAM runs, no map given;
* ``coop_slam`` (``--slam``): the joint SLAM of all robots, one shared map (known ids), plus the robot
  sightings; ``coop_slam map only``: the shared map without the robot sightings.

Per robot: position ATE (RMSE against the Vicon pose at each step's end), the ATE over the steps at
which the robot has seen no landmark for ``--blind-s`` seconds ("blind") and over the others, the
share of steps at which coop_ekf's error is below ekf_loc's, and the filter's robot sightings used and
gated. Prints markdown tables; pure numpy, no bus.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from lmsim_zenoh.core.calibration import MAD_SCALE, calibrate
from lmsim_zenoh.core.geometry import wrap_angle
from lmsim_zenoh.core.mrclam import MrclamFleet, load_mrclam_fleet
from lmsim_zenoh.filters import FILTERS, noise_covariances
from lmsim_zenoh.filters.coop_ekf import CoopEkf, CoopOptions, CoopSlam, run_fleet

log = logging.getLogger("mrclam_coop")


def robot_residuals(fleet: MrclamFleet, steps: int) -> np.ndarray:
    """(range, bearing) residuals (n, 2) of every robot sighting against the two robots' Vicon poses."""
    out = []
    for r in fleet.robots:
        for k, s in enumerate(fleet.robot_sightings[r][:steps]):
            if s.size == 0:
                continue
            p = fleet.runs[r].truth[k]
            q = np.array([fleet.runs[int(j)].truth[k] for j in s[:, 0].tolist()])
            dx, dy = q[:, 0] - p[0], q[:, 1] - p[1]
            out.append(np.column_stack([s[:, 1] - np.hypot(dx, dy), wrap_angle(s[:, 2] - (np.arctan2(dy, dx) - p[2]))]))
    return np.vstack(out) if out else np.zeros((0, 2))


def readings(fleet: MrclamFleet, steps: int) -> tuple[np.ndarray, list, list]:
    """Per-step motions (steps, N, 2), landmark sightings [t][k] and robot sightings [t][k] (robot indices)."""
    rs = fleet.robots
    index = {r: k for k, r in enumerate(rs)}
    cmds = np.stack([fleet.runs[r].cmd[:steps] * fleet.dt for r in rs], axis=1)
    lm = [[fleet.runs[r].sightings[t] for r in rs] for t in range(steps)]
    rb = []
    for t in range(steps):
        row = []
        for r in rs:
            s = fleet.robot_sightings[r][t]
            row.append(np.column_stack([[float(index[int(j)]) for j in s[:, 0].tolist()], s[:, 1:]]) if s.size
                       else np.zeros((0, 3)))
        rb.append(row)
    return cmds, lm, rb


def independent(kind: str, fleet: MrclamFleet, V: np.ndarray, W: np.ndarray, cmds: np.ndarray, lm: list) -> np.ndarray:
    """One single-robot filter per robot over the same steps; poses (steps, N, 3)."""
    steps, n = cmds.shape[:2]
    out = np.zeros((steps, n, 3))
    for k, r in enumerate(fleet.robots):
        run = fleet.runs[r]
        f = FILTERS[kind](run.init_pose, V[k], W[k])
        if f.needs_truth_landmarks:
            f.set_true_landmarks(run.landmark_ids, run.landmark_xy)
        for t in range(steps):
            f.predict(float(cmds[t, k, 0]), float(cmds[t, k, 1]))
            s = lm[t][k]
            f.update(s[:, 0].astype(np.int64), s[:, 1], s[:, 2])
            out[t, k] = f.estimate().pose
    return out


def blind_mask(lm: list, k: int, window: int) -> np.ndarray:
    """Steps at which robot k has seen no landmark in the last ``window`` steps (itself included)."""
    seen = np.array([lm[t][k].shape[0] > 0 for t in range(len(lm))], dtype=np.int64)
    c = np.concatenate([[0], np.cumsum(seen)])
    t = np.arange(len(lm))
    return (c[t + 1] - c[np.maximum(t + 1 - window, 0)]) == 0


def _rmse(e: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(e**2))) if e.size else None


def _f(x: float | None) -> str:
    return "–" if x is None else f"{x:.3f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path, help="the dataset directory (Barcodes.dat, RobotN_*.dat, ...)")
    ap.add_argument("--robots", type=int, nargs="+", default=None, help="robot subjects (default: all)")
    ap.add_argument("--dt", type=float, default=0.02)
    ap.add_argument("--steps", type=int, default=None, help="only the first N steps")
    ap.add_argument("--slam", action="store_true", help="also five independent ekf_slam runs and coop_slam")
    ap.add_argument("--blind-s", type=float, default=5.0, help="'blind': no landmark seen for this many seconds")
    ap.add_argument("--json", type=Path, default=None, help="also write every row to this file")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if a.steps is not None and a.steps < 1 or not a.blind_s > 0:
        print("mrclam_coop: --steps must be >= 1 and --blind-s > 0", file=sys.stderr)
        return 2
    try:
        fleet = load_mrclam_fleet(a.dir, None if a.robots is None else tuple(a.robots), a.dt)
    except (OSError, ValueError) as e:
        print(f"mrclam_coop: {e}", file=sys.stderr)
        return 2
    steps = fleet.steps if a.steps is None else min(a.steps, fleet.steps)
    rs = fleet.robots
    VW = [noise_covariances(calibrate(fleet.runs[r], steps=steps).profile()) for r in rs]
    V, W = np.array([v for v, _ in VW]), np.array([w for _, w in VW])
    res = robot_residuals(fleet, steps)
    med = np.median(res, axis=0)
    sig = MAD_SCALE * np.median(np.abs(res - med), axis=0)
    log.info("%d robots, %d steps of %g s; %d robot sightings: range sigma %.4f m (median %+.4f), bearing sigma "
             "%.5f rad (median %+.5f)", len(rs), steps, fleet.dt, res.shape[0], sig[0], med[0], sig[1], med[1])
    cmds, lm, rb = readings(fleet, steps)
    truth = np.stack([fleet.runs[r].truth[:steps] for r in rs], axis=1)
    init = np.array([fleet.runs[r].init_pose for r in rs])
    est: dict[str, np.ndarray] = {}
    stats: dict[str, dict] = {}
    wall: dict[str, float] = {}
    variants = [("coop_ekf", CoopEkf, np.diag(sig**2), True), ("coop_ekf W=lm", CoopEkf, None, True)]
    if a.slam:
        variants += [("coop_slam", CoopSlam, np.diag(sig**2), True), ("coop_slam map only", CoopSlam, None, False)]
    for name, cls, Wr, use in variants:
        f = cls(init, V, W, Wr, CoopOptions(use_robots=use))
        if cls is CoopEkf:
            f.set_true_landmarks(fleet.runs[rs[0]].landmark_ids, fleet.runs[rs[0]].landmark_xy)
        t0 = time.perf_counter()
        est[name] = run_fleet(f, cmds, lm, rb)
        wall[name], stats[name] = time.perf_counter() - t0, f.stats()
        log.info("%s: %.1f s, %s", name, wall[name], stats[name])
    for kind in ("ekf_loc", "ekf_slam") if a.slam else ("ekf_loc",):
        t0 = time.perf_counter()
        est[kind] = independent(kind, fleet, V, W, cmds, lm)
        wall[kind] = time.perf_counter() - t0
        log.info("%s x %d: %.1f s", kind, len(rs), wall[kind])
    err = {k: np.hypot(e[:, :, 0] - truth[:, :, 0], e[:, :, 1] - truth[:, :, 1]) for k, e in est.items()}
    window = max(1, int(round(a.blind_s / fleet.dt)))
    rows = []
    for k, r in enumerate(rs):
        blind = blind_mask(lm, k, window)
        made = sum(row[k].shape[0] for row in rb)
        got = sum(int(np.count_nonzero(row[j][:, 0] == k)) for row in rb for j in range(len(rs)) if row[j].size)
        for name, e in err.items():
            rows.append({"robot": r, "filter": name, "ate": _rmse(e[:, k]), "ate_blind": _rmse(e[blind, k]),
                         "ate_seeing": _rmse(e[~blind, k]), "blind_share": float(blind.mean()),
                         "sightings_made": made, "sighted_by_others": got,
                         "better_than_ekf_loc": None if name == "ekf_loc"
                         else float(np.mean(e[:, k] < err["ekf_loc"][:, k]))})
    if a.json is not None:
        a.json.write_text(json.dumps({"rows": rows, "stats": stats, "wall_s": wall, "steps": steps,
                                      "robot_sigma": sig.tolist(), "robot_median": med.tolist()}, indent=1) + "\n")
    print("| robot | filter | ATE (m) | ATE blind (m) | ATE seeing (m) | blind steps | robot sightings made / of it | "
          "steps below ekf_loc's error |\n|---|---|---|---|---|---|---|---|")
    for x in rows:
        better = "–" if x["better_than_ekf_loc"] is None else f"{100 * x['better_than_ekf_loc']:.0f} %"
        print(f"| {x['robot']} | {x['filter']} | {_f(x['ate'])} | {_f(x['ate_blind'])} | {_f(x['ate_seeing'])} | "
              f"{100 * x['blind_share']:.0f} % | {x['sightings_made']} / {x['sighted_by_others']} | {better} |")
    print("\n| filter | ATE median (m) | ATE max (m) | robot sightings used | gated | wall (s) |")
    print("|---|---|---|---|---|---|")
    for name in err:
        ates = [x["ate"] for x in rows if x["filter"] == name]
        s = stats.get(name, {})
        print(f"| {name} | {np.median(ates):.3f} | {max(ates):.3f} | {s.get('robot_used', '–')} | "
              f"{s.get('robot_gated', '–')} | {wall[name]:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
