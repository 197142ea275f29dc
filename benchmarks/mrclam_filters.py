"""Every built-in filter over robots of a UTIAS MRCLAM dataset, in-process (no bus): the Dataset-6 table.

    python benchmarks/mrclam_filters.py DIR [--robots 1 2 3 4 5] [--filters ...] [--dt 0.02]
                                           [--noise-scale 1.0] [--steps N] [--json OUT]
                                           [--odometry-fit [SECONDS ...]] [--cmd-scale FWD ANG] [--truth-start]
                                           [--self-fit PASSES]

Each robot's log is parsed onto fixed steps (lmsim_zenoh.core.mrclam.load_mrclam), its noise calibrated
from the ground truth (lmsim_zenoh.core.calibration.calibrate: the per-step variance of 5 s odometry windows, the
gated readings' RMS counted with their correlation over those windows; ``--noise-scale`` multiplies all four),
and every filter is fed the steps as the filter node would: predict(cmd * dt), set_true_pose (mapping),
update(sightings), estimate(). Scored with lmsim_zenoh.core.metrics against the Vicon pose at each step's
end: position ATE (RMSE), the mean and median 3-DOF pose NEES (steps with a singular covariance left out),
the landmark RMSE of the last estimate (by id), graph_slam's smoothed ATE, the outlier gate's counts and the
filter's steps/s (its own predict/update/estimate calls). Prints one markdown table per robot and the
medians over the robots.

Diagnosis of the odometry (these use the Vicon truth, which no filter may: they are what-ifs, not results):
``--odometry-fit`` prints, per robot, the commands fitted to the truth over windows of the given lengths
(forward speed scale; angular rate scale and bias) and the heading they give up to the first sighting against
the truth's, then the true/commanded heading change of the robots' isolated turns by their length, and runs no
filter; ``--cmd-scale FWD ANG`` multiplies every forward and angular command (a constant
odometry calibration, e.g. a fitted one) before the noise calibration and the runs; ``--truth-start`` scales the
commanded turns before the first sighting so that the heading there is the truth's (the one thing the global
rotation of a SLAM solution with only the start pose known rests on); ``--self-fit PASSES`` scales the commands
by the same fit made to graph_slam's own smoothed trajectory instead of the truth (a self-calibration).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from lmsim_zenoh.core import metrics
from lmsim_zenoh.core.calibration import calibrate
from lmsim_zenoh.core.mrclam import MrclamRun, load_mrclam
from lmsim_zenoh.filters import FILTERS, noise_covariances
from lmsim_zenoh.filters.registry import BUILTIN

log = logging.getLogger("mrclam_filters")


def run_filter(kind: str, run: MrclamRun, V: np.ndarray, W: np.ndarray, steps: int) -> dict:
    """One filter over the first ``steps`` steps of ``run``; its scores."""
    f = FILTERS[kind](run.init_pose, V, W)
    if f.needs_truth_landmarks:
        f.set_true_landmarks(run.landmark_ids, run.landmark_xy)
    poses, covs = np.zeros((steps, 3)), np.zeros((steps, 3, 3))
    move = run.cmd[:steps] * run.dt
    empty = np.zeros((0, 3))
    t = time.perf_counter()
    est = None
    for k in range(steps):
        f.predict(float(move[k, 0]), float(move[k, 1]))
        if f.needs_truth_pose:
            f.set_true_pose(run.truth[k])
        s = run.sightings[k] if run.sightings[k].size else empty
        f.update(s[:, 0].astype(np.int64), s[:, 1], s[:, 2])
        est = f.estimate()
        poses[k], covs[k] = est.pose, est.pose_cov
    smoothed = f.smoothed_trajectory() if f.smooths else None
    wall = time.perf_counter() - t
    truth = run.truth[:steps]
    pos, _ = metrics.pose_errors(truth, poses)
    nees = metrics.nees(truth, poses, covs)
    out: dict = {"filter": kind, "robot": run.robot, "steps": steps,
                 "ate": float(np.sqrt(np.mean(pos**2))),
                 "nees_mean": float(np.nanmean(nees)) if np.isfinite(nees).any() else None,
                 "nees_median": float(np.nanmedian(nees)) if np.isfinite(nees).any() else None,
                 "landmark_rmse": None, "smoothed_ate": None, "steps_per_s": steps / wall,
                 **(dict(est.stats) if est is not None and est.stats else {})}
    if est is not None and len(est.ids):
        out["landmark_rmse"] = metrics.landmark_rmse(run.landmark_ids, run.landmark_xy, est.ids, est.landmarks)
    if smoothed is not None:
        sp, _ = metrics.pose_errors(truth, smoothed)
        out["smoothed_ate"] = float(np.sqrt(np.mean(sp**2)))
    return out


def fit_odometry(run: MrclamRun, window: int) -> dict:
    """The commands against the Vicon truth over consecutive windows of ``window`` steps (diagnosis).

    Per window: the true heading change against the commanded one and the window's length (least squares:
    angular scale and bias, rad/s), and the true displacement along the window's mean heading against the
    commanded distance (forward scale; the chord of a turn is shorter than its arc, by about turn^2 / 24).
    A delay between command and motion moves part of a short turn into the next window, which biases the
    angular scale low on short windows (MRCLAM's turns are 0.2-0.5 s pulses); the forward commands are near
    constant, so their scale is not. The angular scale and bias are told apart only if the turn rate varies
    over the windows. Also the heading change up to the first sighting, commanded and true."""
    if window < 1 or window > run.steps:
        raise ValueError(f"a window of {window} steps does not fit a run of {run.steps}")
    poses = np.vstack([run.init_pose, run.truth])
    th = np.unwrap(poses[:, 2])
    n = (run.steps // window) * window
    ends = np.arange(0, n + 1, window)
    dth = np.diff(th[ends])
    d = np.diff(poses[ends, :2], axis=0)
    mid = th[ends[:-1]] + 0.5 * dth
    fwd = d[:, 0] * np.cos(mid) + d[:, 1] * np.sin(mid)
    cmd = run.cmd[:n].reshape(-1, window, 2).sum(axis=1) * run.dt
    (ang_scale, bias), *_ = np.linalg.lstsq(np.column_stack([cmd[:, 1], np.full(len(dth), window * run.dt)]),
                                            dth, rcond=None)
    first = next((k for k, s in enumerate(run.sightings) if s.size), run.steps)
    fwd_scale = float(fwd @ cmd[:, 0] / (cmd[:, 0] @ cmd[:, 0]))
    return {"robot": run.robot, "window_s": window * run.dt, "fwd_scale": fwd_scale, "ang_scale": float(ang_scale),
            "ang_bias": float(bias), "first_sighting": first,
            "heading_cmd": float(run.cmd[:first, 1].sum() * run.dt), "heading_true": float(th[first] - th[0])}


def turn_pulses(run: MrclamRun, quiet: int = 50, merge: int = 5) -> np.ndarray:
    """The isolated turns of ``run`` (diagnosis): (n, 3) rows of duration (s), commanded and true heading change.

    A turn is a run of steps with a nonzero angular command (gaps of up to ``merge`` steps joined), with at least
    ``quiet`` steps without one on both sides; its true heading change is taken from 10 steps before it to
    ``quiet`` steps after (the vehicle answers late), so it holds the straight driving's heading noise too."""
    th = np.unwrap(np.r_[run.init_pose[2], run.truth[:, 2]])
    on = np.flatnonzero(run.cmd[:, 1] != 0.0)
    if on.size == 0:
        return np.zeros((0, 3))
    groups = np.split(on, np.flatnonzero(np.diff(on) > merge) + 1)
    rows = []
    for i, g in enumerate(groups):
        s, e = int(g[0]), int(g[-1]) + 1
        before = s - int(groups[i - 1][-1]) - 1 if i else s
        after = int(groups[i + 1][0]) - e if i + 1 < len(groups) else run.steps - e
        if before >= quiet and after >= quiet:
            rows.append(((e - s) * run.dt, run.cmd[s:e, 1].sum() * run.dt, th[e + quiet] - th[max(s - 10, 0)]))
    return np.array(rows).reshape(-1, 3)


def truth_start(run: MrclamRun) -> MrclamRun:
    """``run`` with the angular commands before the first sighting scaled so that the heading they give there is
    the truth's (a what-if that uses the truth: diagnosis only)."""
    f = fit_odometry(run, 1)
    if f["heading_cmd"] == 0.0:
        return run
    cmd = run.cmd.copy()
    cmd[:f["first_sighting"], 1] *= f["heading_true"] / f["heading_cmd"]
    return replace(run, cmd=cmd)


def own_calibration(run: MrclamRun, V: np.ndarray, W: np.ndarray, passes: int, window: int = 250) -> np.ndarray:
    """(forward, angular) command scales fitted, as :func:`fit_odometry` does, to graph_slam's own smoothed
    trajectory instead of the truth, ``passes`` times, each on the commands the last pass scaled: a
    self-calibration that uses no truth (diagnosis: what a graph estimating its odometry scales would reach)."""
    scale = np.ones(2)
    empty = np.zeros((0, 3))
    for _ in range(passes):
        cur = replace(run, cmd=run.cmd * scale)
        f = FILTERS["graph_slam"](cur.init_pose, V, W)
        move = cur.cmd * cur.dt
        for k in range(cur.steps):
            f.predict(float(move[k, 0]), float(move[k, 1]))
            s = cur.sightings[k] if cur.sightings[k].size else empty
            f.update(s[:, 0].astype(np.int64), s[:, 1], s[:, 2])
        fit = fit_odometry(replace(cur, truth=f.smoothed_trajectory()), window)
        scale = scale * np.array([fit["fwd_scale"], fit["ang_scale"]])
    return scale


def _f(x: float | None, digits: int = 3) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def table(rows: list[dict]) -> str:
    head = ("| robot | filter | ATE (m) | smoothed ATE (m) | mean NEES | median NEES | landmark RMSE (m) | gated | "
            "readmitted | steps/s |\n|---|---|---|---|---|---|---|---|---|---|\n")
    return head + "".join(
        f"| {r['robot']} | {r['filter']} | {_f(r['ate'])} | {_f(r['smoothed_ate'])} | {_f(r['nees_mean'], 2)} | "
        f"{_f(r['nees_median'], 2)} | {_f(r['landmark_rmse'])} | {r.get('gated', '–')} | {r.get('readmitted', '–')} | "
        f"{r['steps_per_s']:.0f} |\n" for r in rows)


def medians(rows: list[dict]) -> str:
    kinds = sorted({r["filter"] for r in rows})
    out = "| filter | robots | ATE median | ATE max | smoothed ATE median | smoothed ATE max | median NEES range |\n"
    out += "|---|---|---|---|---|---|---|\n"
    for k in kinds:
        rs = [r for r in rows if r["filter"] == k]
        ate = [r["ate"] for r in rs]
        sm = [r["smoothed_ate"] for r in rs if r["smoothed_ate"] is not None]
        nm = [r["nees_median"] for r in rs if r["nees_median"] is not None]
        out += (f"| {k} | {len(rs)} | {_f(float(np.median(ate)))} | {_f(max(ate))} | "
                f"{_f(float(np.median(sm)) if sm else None)} | {_f(max(sm) if sm else None)} | "
                f"{_f(min(nm) if nm else None, 2)}–{_f(max(nm) if nm else None, 2)} |\n")
    return out


def odometry_fits(a: argparse.Namespace) -> int:
    """``--odometry-fit``: one markdown table row per robot and window length; the isolated turns by length."""
    out = ("| robot | window (s) | forward scale | angular scale | angular bias (rad/s) | first sighting (step) | "
           "heading there, commanded | true |\n|---|---|---|---|---|---|---|---|\n")
    pulses = []
    try:
        for robot in a.robots:
            run = load_mrclam(a.dir, robot, a.dt)
            for w in a.odometry_fit or (1.0, 5.0):
                f = fit_odometry(run, round(w / a.dt))
                out += (f"| {robot} | {f['window_s']:g} | {f['fwd_scale']:.4f} | {f['ang_scale']:.4f} | "
                        f"{f['ang_bias']:.5f} | {f['first_sighting']} | {f['heading_cmd']:.3f} | "
                        f"{f['heading_true']:.3f} |\n")
            pulses.append(turn_pulses(run))
    except (OSError, ValueError) as e:
        print(f"mrclam_filters: {e}", file=sys.stderr)
        return 2
    print(out)
    p = np.vstack(pulses)
    out = ("| isolated turns of (s) | turns | true / commanded: median | quartiles | sum of true / sum of commanded |\n"
           "|---|---|---|---|---|\n")
    for lo, hi in ((0.0, 0.3), (0.3, 0.6), (0.6, 1.2), (1.2, 3.0), (3.0, math.inf)):
        m = (p[:, 0] >= lo) & (p[:, 0] < hi) & (p[:, 1] != 0.0)
        if m.any():
            g = p[m, 2] / p[m, 1]
            out += (f"| {lo:g}–{hi:g} | {int(m.sum())} | {np.median(g):.3f} | {np.percentile(g, 25):.3f}–"
                    f"{np.percentile(g, 75):.3f} | {p[m, 2].sum() / p[m, 1].sum():.3f} |\n")
    print(out)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path, help="the dataset directory (Barcodes.dat, RobotN_*.dat, ...)")
    ap.add_argument("--robots", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--filters", nargs="+", default=[c.name for c in BUILTIN], choices=sorted(FILTERS))
    ap.add_argument("--dt", type=float, default=0.02)
    ap.add_argument("--noise-scale", type=float, default=1.0, help="multiplies the four calibrated sigmas")
    ap.add_argument("--steps", type=int, default=None, help="only the first N steps of each robot")
    ap.add_argument("--json", type=Path, default=None, help="also write every row to this file")
    ap.add_argument("--odometry-fit", type=float, nargs="*", default=None, metavar="SECONDS",
                    help="diagnosis: fit the commands to the truth over windows of these lengths (default 1 5) and "
                         "run no filter")
    ap.add_argument("--cmd-scale", type=float, nargs=2, default=None, metavar=("FWD", "ANG"),
                    help="what-if: multiply the forward and angular commands before calibrating and running")
    ap.add_argument("--self-fit", type=int, default=0, metavar="PASSES",
                    help="what-if without the truth: scale the commands by a fit to graph_slam's own smoothed "
                         "trajectory (5 s windows), PASSES times, then run")
    ap.add_argument("--truth-start", action="store_true",
                    help="what-if using the truth: the turns before the first sighting give the true heading there")
    a = ap.parse_args(argv)
    if a.odometry_fit is not None:
        return odometry_fits(a)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    rows = []
    try:
        for robot in a.robots:
            run = load_mrclam(a.dir, robot, a.dt)
            if a.cmd_scale is not None:
                run = replace(run, cmd=run.cmd * np.array(a.cmd_scale))
            if a.truth_start:
                run = truth_start(run)
            noise = calibrate(run).profile()
            V, W = noise_covariances(noise)
            V, W = V * a.noise_scale**2, W * a.noise_scale**2
            if a.self_fit > 0:
                scale = own_calibration(run, V, W, a.self_fit)
                log.info("robot %d: commands scaled by %.4f %.4f (fitted to graph_slam's smoothed trajectory)",
                         robot, *scale)
                run = replace(run, cmd=run.cmd * scale)
                V, W = noise_covariances(calibrate(run).profile())
                V, W = V * a.noise_scale**2, W * a.noise_scale**2
            steps = run.steps if a.steps is None else min(a.steps, run.steps)
            log.info("robot %d: %d steps, sigmas fwd %.5f ang %.5f range %.4f bearing %.5f (x %g)", robot, steps,
                     noise.sigma_fwd, noise.sigma_ang, noise.sigma_range, noise.sigma_bearing, a.noise_scale)
            for kind in a.filters:
                r = run_filter(kind, run, V, W, steps)
                log.info("  %s", json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()}))
                rows.append(r)
    except (OSError, ValueError) as e:
        print(f"mrclam_filters: {e}", file=sys.stderr)
        return 2
    if a.json is not None:
        a.json.write_text(json.dumps(rows, indent=1) + "\n")
    print(table(rows))
    print(medians(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
