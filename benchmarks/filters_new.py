"""UKF-SLAM, UKF localization and graph SLAM against the EKFs on the demo's runs (issue 11's acceptance).

Each run is the headless demo without the bus (tests/filter_sim.simulate_tour): the default scenario
(scenarios/default.toml: random landmarks within its bound), the noise profile, and the nearest-neighbour
Tour seeded with the seed.
Every filter is fed the same run alone (one BLAS thread) and timed (filter calls only, not the simulator);
graph_slam's smoothed trajectory (smoothed_trajectory() at the end) is scored as its own row.

    /work/venv/bin/python benchmarks/filters_new.py                 # seeds 0-9, 1000 steps, low and high
    /work/venv/bin/python benchmarks/filters_new.py --seeds 0-4 --profiles high

Prints steps/s per filter, then per profile and filter the median and p90 of ate_rmse, mean_nees and
landmark_rmse, the per-seed mean_nees on the high profile, the paired per-seed ATE ratios of the UKFs
and graph_slam to the EKFs, and the acceptance checks.
"""

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from filter_sim import simulate_tour  # noqa: E402

from lmsim_zenoh.core import metrics  # noqa: E402
from lmsim_zenoh.core.config import load_sim_config  # noqa: E402
from lmsim_zenoh.filters import EkfLoc, EkfMap, EkfSlam, Naive  # noqa: E402
from lmsim_zenoh.filters.graph_slam import GraphSlam  # noqa: E402
from lmsim_zenoh.filters.ukf_loc import UkfLoc  # noqa: E402
from lmsim_zenoh.filters.ukf_slam import UkfSlam  # noqa: E402

FILTERS = {"ekf_slam": EkfSlam, "ukf_slam": UkfSlam, "ekf_loc": EkfLoc, "ukf_loc": UkfLoc, "graph_slam": GraphSlam,
           "naive": Naive, "ekf_map": EkfMap}
ROWS = ("ekf_slam", "ukf_slam", "ekf_loc", "ukf_loc", "graph_slam", "graph_slam_smoothed", "naive", "ekf_map")
KEYS = ("ate_rmse", "mean_nees", "landmark_rmse")
SCENARIO = "scenarios/default.toml"  # the runs' world (the default scenario)


def seeds(spec: str) -> list[int]:
    out: list[int] = []
    for part in spec.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


def run_one(kind: str, run) -> tuple[dict, float, dict | None, float]:
    """Metrics and steps/s of one filter on one run (+ the smoothed metrics and smoothing seconds for graph_slam)."""
    f = FILTERS[kind](run.poses[0], run.V, run.W)
    if f.needs_truth_landmarks:
        f.set_true_landmarks(run.world.ids, run.world.xy)
    poses, covs = np.empty((len(run.cmds), 3)), np.empty((len(run.cmds), 3, 3))
    t0 = time.perf_counter()
    for k, (cmd, (ids, r, b)) in enumerate(zip(run.cmds, run.meas, strict=True)):
        f.predict(float(cmd[0]), float(cmd[1]))
        if f.needs_truth_pose:
            f.set_true_pose(run.poses[k + 1])
        f.update(ids, r, b)
        est = f.estimate()
        poses[k], covs[k] = est.pose, est.pose_cov
    sps = len(run.cmds) / (time.perf_counter() - t0)
    pos, _ = metrics.pose_errors(run.poses[1:], poses)
    n = metrics.nees(run.poses[1:], poses, covs)
    ok = np.isfinite(n)  # NaN where the pose covariance is singular (e.g. a known pose)
    m = {"ate_rmse": float(np.sqrt(np.mean(pos**2))), "mean_nees": float(np.mean(n[ok])) if ok.any() else None}
    m["landmark_rmse"] = (metrics.landmark_rmse(run.world.ids, run.world.xy, est.ids, est.landmarks,
                                                by_id=est.id_source == "truth") if len(est.ids) else None)
    smoothed, t_smooth = None, 0.0
    if kind == "graph_slam":
        t1 = time.perf_counter()
        sm = f.smoothed_trajectory()
        t_smooth = time.perf_counter() - t1
        pos, _ = metrics.pose_errors(run.poses[1:], sm)
        smoothed = {"ate_rmse": float(np.sqrt(np.mean(pos**2))), "mean_nees": None, "landmark_rmse": None}
    return m, sps, smoothed, t_smooth


def stat(vals: list, q: float) -> float | None:
    v = [x for x in vals if x is not None]
    return float(np.percentile(v, q)) if v else None


def fmt(v: float | None, nd: int = 4) -> str:
    return "n/a" if v is None else f"{v:.{nd}f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--profiles", default="low,high")
    a = ap.parse_args()
    profiles = [p.strip() for p in a.profiles.split(",") if p.strip()]
    S = seeds(a.seeds)
    res: dict[str, dict[str, list[dict]]] = {p: {r: [] for r in ROWS} for p in profiles}
    speed: dict[str, dict[str, list[float]]] = {p: {k: [] for k in FILTERS} for p in profiles}
    smooth_s: dict[str, list[float]] = {p: [] for p in profiles}
    for p in profiles:
        for s in S:
            run = simulate_tour(seed=s, steps=a.steps, noise=p, scenario=SCENARIO)
            for kind in FILTERS:
                m, sps, sm, ts = run_one(kind, run)
                res[p][kind].append(m)
                speed[p][kind].append(sps)
                if sm is not None:
                    res[p]["graph_slam_smoothed"].append(sm)
                    smooth_s[p].append(ts)
            print(f"{p} seed {s}: " + " | ".join(f"{k} ate {fmt(res[p][k][-1]['ate_rmse'], 3)} "
                                                   f"nees {fmt(res[p][k][-1]['mean_nees'], 2)}" for k in ROWS),
                  flush=True)
    w = load_sim_config(SCENARIO).world
    print(f"\nseeds {a.seeds}, {a.steps} steps, default scenario ({w.num_landmarks} random landmarks, bound "
          f"{w.bound:g} m), Tour trajectory; filter calls only, one BLAS thread")
    print(f"\nsteps/s (median over seeds; each filter alone, {w.num_landmarks} landmarks)")
    print(f"{'filter':<14}" + "".join(f"{p:>10}" for p in profiles))
    for k in FILTERS:
        print(f"{k:<14}" + "".join(f"{np.median(speed[p][k]):>10.0f}" for p in profiles))
    print("graph_slam smoothed_trajectory() at the end: " +
          ", ".join(f"{p} {1e3 * np.median(smooth_s[p]):.0f} ms" for p in profiles))
    for p in profiles:
        print(f"\n[{p}] median / p90 over seeds")
        print(f"{'filter':<20}" + "".join(f"{k + ' med':>19}{'p90':>9}" for k in KEYS))
        for r in ROWS:
            line = f"{r:<20}"
            for k in KEYS:
                vals = [m[k] for m in res[p][r]]
                line += f"{fmt(stat(vals, 50)):>19}{fmt(stat(vals, 90)):>9}"
            print(line)
    if "high" in profiles:
        print("\n[high] per-seed mean_nees")
        print(f"{'filter':<20}" + "".join(f"{s:>7}" for s in S) + f"{'> 4.5':>7}")
        for r in ("ekf_slam", "ukf_slam", "ekf_loc", "ukf_loc", "graph_slam"):
            v = [m["mean_nees"] for m in res["high"][r]]
            print(f"{r:<20}" + "".join(f"{fmt(x, 2):>7}" for x in v) + f"{sum(x > 4.5 for x in v):>7}")
    print(f"\nmarkdown (seeds {a.seeds}, {a.steps} steps; median / p90 over seeds)\n")
    print("| filter | " + " | ".join(f"{k} {p}" for p in profiles for k in KEYS) + " |")
    print("|---|" + "---|" * (len(profiles) * len(KEYS)))
    for r in ROWS:
        cells = []
        for p in profiles:
            for k in KEYS:
                vals = [m[k] for m in res[p][r]]
                med, p90 = stat(vals, 50), stat(vals, 90)
                nd = 2 if k == "mean_nees" else 3
                cells.append("–" if med is None else f"{med:.{nd}f} / {p90:.{nd}f}")
        print(f"| {r} | " + " | ".join(cells) + " |")  # no backticks: the docs test reads `kind` rows as the kinds
    # Paired per-seed comparison: every filter is fed the same run, so the per-seed ATE ratio separates an
    # estimator's difference from the seed-to-seed spread that the medians of the checks below carry.
    print("\npaired ate_rmse ratio per seed (geometric mean, 95% interval of it; seeds where the first is lower)")
    for p in profiles:
        for a_, b_ in (("ukf_slam", "ekf_slam"), ("graph_slam", "ekf_slam"), ("ukf_loc", "ekf_loc")):
            lr = np.log([x["ate_rmse"] / y["ate_rmse"] for x, y in zip(res[p][a_], res[p][b_], strict=True)])
            half = 1.96 * lr.std(ddof=1) / np.sqrt(lr.size) if lr.size > 1 else float("nan")
            print(f"  {p:<5} {a_} / {b_}: {np.exp(lr.mean()):.3f} [{np.exp(lr.mean() - half):.3f}, "
                  f"{np.exp(lr.mean() + half):.3f}], lower on {int((lr < 0).sum())} of {lr.size}")
    # Acceptance (issue 11).
    print("\nacceptance")

    def med(p: str, r: str, k: str = "ate_rmse") -> float:
        return float(stat([m[k] for m in res[p][r]], 50))

    checks = []
    if "high" in profiles:
        checks.append(("graph_slam smoothed ate <= 0.85 x ekf_slam (high)",
                       med("high", "graph_slam_smoothed"), 0.85 * med("high", "ekf_slam")))
    for p in profiles:
        checks.append((f"graph_slam online ate <= 1.05 x ekf_slam ({p})", med(p, "graph_slam"),
                       1.05 * med(p, "ekf_slam")))
        checks.append((f"ukf_slam ate <= 1.05 x ekf_slam ({p})", med(p, "ukf_slam"), 1.05 * med(p, "ekf_slam")))
    ok_all = True
    for name, v, lim in checks:
        ok = v <= lim
        ok_all &= ok
        print(f"  {'PASS' if ok else 'FAIL'}  {name}: {v:.4f} vs {lim:.4f}")
    for p in profiles:
        v = med(p, "graph_slam", "mean_nees")
        ok = 1.0 <= v <= 4.5
        ok_all &= ok
        print(f"  {'PASS' if ok else 'FAIL'}  graph_slam mean_nees in [1, 4.5] ({p}): {v:.2f}")
    for p in profiles:
        v = float(np.median(speed[p]["graph_slam"]))
        ok = v >= 500
        ok_all &= ok
        print(f"  {'PASS' if ok else 'FAIL'}  graph_slam >= 500 steps/s ({p}): {v:.0f}")
    if "high" in profiles:
        u, e = med("high", "ukf_slam", "mean_nees"), med("high", "ekf_slam", "mean_nees")
        ok = 1.0 <= u <= 4.5 and u <= e
        ok_all &= ok
        print(f"  {'PASS' if ok else 'FAIL'}  ukf_slam mean_nees in [1, 4.5] and <= ekf_slam's (high): "
              f"{u:.2f} vs {e:.2f}")
        nu = sum(m["mean_nees"] > 4.5 for m in res["high"]["ukf_slam"])
        ne = sum(m["mean_nees"] > 4.5 for m in res["high"]["ekf_slam"])
        ok = nu < ne
        ok_all &= ok
        print(f"  {'PASS' if ok else 'FAIL'}  ukf_slam seeds with mean_nees > 4.5 fewer than ekf_slam's (high): "
              f"{nu} vs {ne}")
        ul, el = med("high", "ukf_loc"), med("high", "ekf_loc")
        ok = ul <= el
        ok_all &= ok
        print(f"  {'PASS' if ok else 'FAIL'}  ukf_loc ate <= ekf_loc (high): {ul:.4f} vs {el:.4f}")
    print("all targets met" if ok_all else "some targets missed")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
