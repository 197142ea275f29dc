"""Closed-loop throughput: sim, filter and planner as separate processes vs the same loop in one process.

    python benchmarks/closed_loop.py                 # track and goal demos, 3 runs each
    python benchmarks/closed_loop.py --repeats 5 --steps 3000

Each run is `lmsim demo --headless` (the command for step k+1 is computed from the
filter's state at step k), with the launch file's nodes in five arrangements
(trace_step.launch_variant): separate processes (every step crosses the bus three times),
the filter and the planner composed with the sim alone (twice), the launch file as
shipped (sim, filter and planner in one process: no hop on the loop, every key still
published), and the first two again with the loop's processes on one CPU (``cpus``: a
hop then wakes no other CPU; the recorder keeps the rest). The baseline, measured in the
same run, is the identical loop of core objects in this process with no bus: the ratio is
what distribution costs.

In the same run (issue 14's figures side by side): the bare three-process ring (peer links
and through the router, free and on one CPU) as the transport's limit; per case, traced
runs (LMSIM_TRACE, see trace_step.py) separate, composed and separate on one CPU for the
pipeline's per-hop latency p50/p99 against the ring's per-hop time (the free ring's, and
for the pinned run also the pinned ring's; for context, the ring whose members each read
4 MB before a put, as a node's step leaves the caches cold for its next hop); and the open
loop, `lmsim demo --headless --steps 1000` over ``--open-seeds``. Ends with issue 14's acceptance checks.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from lmsim_zenoh.core.config import load_sim_config
from lmsim_zenoh.core.simulator import Simulator
from lmsim_zenoh.filters import make_filter, noise_covariances
from lmsim_zenoh.planning.goal_planner import Planner, PlannerParams
from lmsim_zenoh.planning.occupancy import OccupancyGrid

TOUCH_MB = 4.0  # the loaded ring's members read this much memory before each put

CASES = {  # launch file, scenario, planner mode, goal, goal tolerance
    "track": ("track_demo.toml", "scenarios/track.toml", "local", None, None),
    "goal": ("goal_demo.toml", "scenarios/building.toml", "goal", (8.0, -8.0), 0.05),
}


def in_process(scenario: str, mode: str, goal, tol, steps: int, seed: int) -> float:
    """Steps/s of sim -> filter -> planner in one process, no bus (same models and parameters)."""
    cfg = load_sim_config(scenario, seed=seed)
    w = cfg.world
    grid = OccupancyGrid.from_image(w.occ_map, bound=w.bound, size=w.occ_map_size, threshold=w.occ_threshold,
                                    balloon=w.occ_map_balloon_amt)
    sim = Simulator(cfg, occupied=lambda x, y: grid.is_occupied(x, y, inflated=False))
    f = make_filter("ekf_slam", sim.pose, *noise_covariances(cfg.noise))
    params = PlannerParams(goal_tolerance=tol) if tol else PlannerParams()
    planner = Planner(grid, cfg.constraints, mode, np.random.default_rng(seed), params)
    if goal:
        planner.add_goal(*goal)
    pose = sim.pose.copy()
    t0 = time.perf_counter()
    for _ in range(steps):
        fwd, ang, _ = planner.step(pose)
        r = sim.step(fwd, ang)
        f.predict(*r.cmd)
        f.update(r.ids, r.ranges, r.bearings)
        pose = f.estimate().pose
    return steps / (time.perf_counter() - t0)


def distributed(launch: str, goal, steps: int, seed: int, out: Path) -> dict:
    cmd = [sys.executable, "-m", "lmsim_zenoh", "demo", "--config", launch, "--headless", "--steps", str(steps),
           "--seed", str(seed), "--out", str(out)]
    if goal:
        cmd += ["--goal", str(goal[0]), str(goal[1])]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"{launch} failed:\n{r.stderr[-2000:]}")
    return json.loads((out / "summary.json").read_text())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--cases", default="track,goal")
    ap.add_argument("--open-seeds", default="0-9", help="seeds of the open-loop runs (1000 steps each)")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="lmsim-loop-"))
    sys.path.insert(0, str(Path(__file__).parent))
    from headless_seeds import seeds
    from ring import loops_per_s, ring_stats
    from trace_step import launch_variant, pct, traced_run

    cpu = max(os.sched_getaffinity(0))  # the loop's CPU in the pinned arrangements (the launch file's cpus)
    ring = {(r, c): loops_per_s(r, cpu=c) for c in (None, cpu) for r in (False, True)}
    for (r, c), lps in ring.items():
        print(f"bare 3-process ring, {'through the router' if r else 'peer links'}"
              f"{'' if c is None else f', members on CPU {c}'}: {lps:.0f} loops/s, {1e6 / lps / 3:.0f} us per hop",
              flush=True)
    hop_ring, hop_ring_pinned = 1e6 / ring[False, None] / 3, 1e6 / ring[False, cpu] / 3
    # Context, not the measure: the same ring whose members read TOUCH_MB before each put, as a
    # node's step evicts the caches its next hop runs in; its hop latency (put -> decoded) p50.
    loaded = {c: ring_stats(False, cpu=c, touch_mb=TOUCH_MB)["hop_us"] for c in (None, cpu)}
    for c, h in loaded.items():
        print(f"the ring, peer links{'' if c is None else f', members on CPU {c}'}, each member reading "
              f"{TOUCH_MB:g} MB before each put: hop (put -> decoded) p50 {h:.0f} us", flush=True)
    checks: list[tuple[str, float, float, bool]] = []  # (label, value, limit, the value must not exceed it)
    arrangements = {"separate": ("separate", None), "composed": ("composed", None), "shipped": ("shipped", None),
                    "separate, one CPU": ("separate", cpu), "composed, one CPU": ("composed", cpu)}
    for name in a.cases.split(","):
        launch, scenario, mode, goal, tol = CASES[name]
        rates: dict[str, list[float]] = {k: [] for k in arrangements}
        files = {k: launch_variant(launch, v, tmp, c) for k, (v, c) in arrangements.items()}
        local = []
        for k in range(a.repeats):
            for arr in arrangements:
                rates[arr].append(distributed(files[arr], goal, a.steps, k, tmp / f"{name}{k}{arr}")["steps_per_s"])
            local.append(in_process(scenario, mode, goal, tol, a.steps, k))
            print(f"{name} run {k}: " + ", ".join(f"{arr} {r[-1]:.0f}" for arr, r in rates.items())
                  + f", core objects in one process {local[-1]:.0f} steps/s", flush=True)
        med = {arr: statistics.median(r) for arr, r in rates.items()}
        ml = statistics.median(local)
        print(f"{name}: median steps/s " + ", ".join(f"{arr} {m:.0f} ({m / ml:.2f})" for arr, m in med.items())
              + f", core in one process {ml:.0f} (in brackets: the ratio to it)")
        for where in ("", ", one CPU"):
            checks.append((f"{name} separate{where} >= 700 steps/s", med["separate" + where], 700.0, False))
            checks.append((f"{name} composed{where} >= 1000 steps/s", med["composed" + where], 1000.0, False))
        for arr in ("separate", "composed", "separate, one CPU"):
            res = traced_run(files[arr], min(a.steps, 2000), 0, goal, tmp / f"{name}-trace-{arr}")
            hops = [(k, res[k]["hop"]) for k in ("sim/cmd", "sim/meas", "filter/state/ekf_slam") if res[k]["hop"]]
            if not res["step"]["step"] or len(hops) < 3:
                traces = sorted(p.name for p in (tmp / f"{name}-trace-{arr}" / "trace").glob("*"))
                print(f"{name} {arr}, traced: the traces ({', '.join(traces) or 'none'}) lack a hop's marks; "
                      "no figures from this run", flush=True)
                checks.append((f"{name} {arr}: traced", 0.0, 1.0, False))
                continue
            ref = hop_ring_pinned if "CPU" in arr else hop_ring
            busy = loaded[cpu if "CPU" in arr else None]
            print(f"{name} {arr}, traced: step p50 {statistics.median(res['step']['step']):.0f} us; per hop p50 / "
                  f"p99 (us; x the ring's peer hop{', members on one CPU' if 'CPU' in arr else ''}, x the "
                  f"{TOUCH_MB:g} MB ring's hop): " + ", ".join(
                      f"{k} {statistics.median(h):.0f} / {pct(h, 0.99):.0f} ({statistics.median(h) / ref:.2f}x, "
                      f"{statistics.median(h) / busy:.2f}x)" for k, h in hops), flush=True)
            if arr.startswith("separate"):
                worst = max(statistics.median(h) for _, h in hops)
                checks.append((f"{name} {arr}: slowest hop p50 <= 1.5 x the ring's ({hop_ring:.0f} us)",
                               worst, 1.5 * hop_ring, True))
                if "CPU" in arr:
                    checks.append((f"{name} {arr}: slowest hop p50 <= 1.5 x the ring's on one CPU "
                                   f"({hop_ring_pinned:.0f} us)", worst, 1.5 * hop_ring_pinned, True))
    open_rates = [distributed("ekf_demo.toml", None, 1000, sd, tmp / f"open{sd}")["steps_per_s"]
                  for sd in seeds(a.open_seeds)]
    mo = statistics.median(open_rates)
    print(f"open loop (ekf_demo, 1000 steps, seeds {a.open_seeds}): median {mo:.0f} steps/s "
          f"(min {min(open_rates):.0f}, max {max(open_rates):.0f})")
    checks.append(("open loop median >= 2500 steps/s", mo, 2500.0, False))
    print("\nacceptance (issue 14)")
    for label, v, lim, at_most in checks:
        ok = v <= lim if at_most else v >= lim
        print(f"  {'PASS' if ok else 'FAIL'}  {label}: {v:.0f} vs {lim:.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
