"""The closed loop against the yardstick a user would pick: dora-rs's three-node Python ring (issue 28).

    pip install -e '.[bench]'                              # dora-rs 1.1.0 (benchmark only)
    python benchmarks/closed_loop.py                       # 5 interleaved repeats, 3000 demo steps a run
    python benchmarks/closed_loop.py --repeats 7 --steps 5000 --rev main   # ours also from revision main

One repeat runs every contender once, in turn, so that each sees the same machine load: the dora-rs ring
(dora_ring.py: sim -> filter -> planner -> sim, msgpack ~60/400/60 bytes decoded and encoded by each
member, ``--loops`` loops), the bare Zenoh rings of the same messages (ring.py: peer links, and clients
through a router), and our loops, `lmsim demo --headless` of track_demo and goal_demo in three
arrangements (trace_step.launch_variant): ``separate`` every node its own process (the loop crosses the
bus three times a step), ``composed`` the filter and the planner in one process and the sim alone,
``shipped`` the launch file as it is (sim, filter and planner in one process). A step of ours is one
loop. The ceiling, measured in the same repeat: the same loop of core objects (Simulator, EkfSlam, Planner)
in this process with no bus, no validation, no history and no recorder (``in_process``). With ``--rev``,
our loops and the open loop also run from that git revision (a temporary worktree),
next to this tree's, for a before/after in the same run.

After the repeats: per contender the median [min-max] and each of ours as a ratio to the dora ring's
median; the step time (cmd k put -> cmd k+1 put) p50/p99 of track separate from one traced run per
repeat (LMSIM_TRACE, trace_step.py); the open loop, `lmsim demo --headless --steps 1000` of ekf_demo over
``--open-seeds``; then issue 28's acceptance checks. Without dora-rs the ring is skipped (one line) and
there are no ratios.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from lmsim_zenoh.core.config import load_sim_config, resolve_path
from lmsim_zenoh.core.simulator import Simulator
from lmsim_zenoh.filters import make_filter, noise_covariances
from lmsim_zenoh.planning.goal_planner import Planner, PlannerParams
from lmsim_zenoh.planning.occupancy import OccupancyGrid
from lmsim_zenoh.runtime.bus import free_tcp_port

sys.path.insert(0, str(Path(__file__).resolve().parent))
from dora_ring import dora_available, dora_ring_stats
from headless_seeds import seeds
from ring import ring_stats
from trace_step import launch_variant, pct, traced_run

ROOT = Path(__file__).resolve().parent.parent
DORA = "dora-rs ring, 3 Python nodes"
CASES = {"track": ("track_demo.toml", None), "goal": ("goal_demo.toml", (8.0, -8.0))}  # launch file, goal
CORE = {"track": ("scenarios/track.toml", "local", None), "goal": ("scenarios/building.toml", "goal", 0.05)}
ARRANGEMENTS = ("separate", "composed", "shipped")
TARGETS = {"separate": 1.0, "composed": 1.5, "shipped": 2.0}  # issue 28: x the dora ring's loops/s


def in_process(case: str, steps: int, seed: int) -> float:
    """Steps/s of sim -> filter -> planner as core objects in this process, no bus (the launch files' models
    and parameters: CORE); the goal case stops at its goal, as the headless demo does."""
    scenario, mode, tol = CORE[case]
    goal = CASES[case][1]
    cfg = load_sim_config(str(resolve_path(scenario)), seed=seed)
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
    n = 0
    while n < steps:
        n += 1
        fwd, ang, _ = planner.step(pose)
        r = sim.step(fwd, ang)
        f.predict(*r.cmd)
        f.update(r.ids, r.ranges, r.bearings)
        pose = f.estimate().pose
        if goal and planner.goals_reached:
            break
    return n / (time.perf_counter() - t0)


TICK_MS = 1000.0 / os.sysconf("SC_CLK_TCK")
PROGRESS = re.compile(r"^step (\d+)/")  # the demo's progress line


def _tree_cpu(pid: int) -> dict[int, tuple[str, float]]:
    """pid -> (role, CPU ms so far: user + system) of the demo ``pid`` and its children (the nodes' processes,
    named by their last --node-name); processes that ended meanwhile are left out."""
    out: dict[int, tuple[str, float]] = {}
    kids = [pid]
    for t in Path(f"/proc/{pid}/task").glob("*"):
        with contextlib.suppress(OSError, ValueError):
            kids += [int(c) for c in (t / "children").read_text().split()]
    for p in kids:
        try:
            stat = Path(f"/proc/{p}/stat").read_text().rpartition(")")[2].split()
            argv = Path(f"/proc/{p}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        names = [argv[i + 1].decode() for i, x in enumerate(argv[:-1]) if x == b"--node-name"]
        out[p] = ("demo" if p == pid else names[-1] if names else "other",
                  (int(stat[11]) + int(stat[12])) * TICK_MS)
    return out


def demo(tree: Path, launch: str, goal, steps: int, seed: int, out: Path,
         cpu: dict[str, float] | None = None) -> float:
    """Steps/s of one `lmsim demo --headless` run from ``tree`` (its packages first on the path). With ``cpu``,
    fills it with each process's CPU microseconds per step (the demo's and each node process's, by name)
    between the run's first and last progress lines: start-up and the final writing left out."""
    # A port of its own: the default (7447, when free) is what every other demo on the machine takes too.
    cmd = [sys.executable, "-m", "lmsim_zenoh", "demo", "--config", launch, "--headless", "--steps", str(steps),
           "--seed", str(seed), "--out", str(out), "--listen", f"tcp/127.0.0.1:{free_tcp_port()}"]
    if goal:
        cmd += ["--goal", str(goal[0]), str(goal[1])]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tree,
                         env={**os.environ, "PYTHONPATH": str(tree)})
    marks: list[tuple[int, dict[int, tuple[str, float]]]] = []  # (step, CPU) at each progress line
    tail: list[str] = []
    assert p.stdout is not None
    for line in p.stdout:
        tail = (tail + [line])[-40:]
        m = PROGRESS.match(line)
        if m and int(m.group(1)) > 0:
            marks.append((int(m.group(1)), _tree_cpu(p.pid)))
    if p.wait(900) != 0:
        raise SystemExit(f"{tree}: {launch} seed {seed} failed:\n{''.join(tail)}")
    if cpu is not None and len(marks) >= 2 and marks[-1][0] > marks[0][0]:
        (s0, c0), (s1, c1) = marks[0], marks[-1]
        for pid, (role, ms) in c1.items():
            if pid in c0:
                cpu[role] = cpu.get(role, 0.0) + (ms - c0[pid][1]) * 1e3 / (s1 - s0)
    return float(json.loads((out / "summary.json").read_text())["steps_per_s"])


def checkout(rev: str, tmp: Path) -> Path:
    """``rev`` in a temporary worktree under ``tmp``, importable as headless_vs_rev.py makes it."""
    base = tmp / "rev"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(base), rev], check=True)
    # The editable install maps lmsim_zenoh.nodes to this tree's nodes/: give the revision its own.
    if (base / "nodes").is_dir() and not (base / "lmsim_zenoh" / "nodes").exists():
        (base / "lmsim_zenoh" / "nodes").symlink_to("../nodes", target_is_directory=True)
    return base


def contenders(a: argparse.Namespace, tmp: Path, trees: dict[str, Path],
               cpu: dict[str, list[dict[str, float]]]) -> dict[str, Callable[[int], float]]:
    """Name -> one run's loops (or steps) per second, given the repeat's index (our runs' seed); each of our
    runs also appends its processes' CPU per step (demo's ``cpu``) to ``cpu[name]``."""
    out: dict[str, Callable[[int], float]] = {}
    if why := dora_available():
        print(why, flush=True)
    else:
        out[DORA] = lambda k: dora_ring_stats(a.loops)["loops_per_s"]
    out["zenoh-python ring, peer links"] = lambda k: ring_stats(False, a.loops, sized=True)["loops_per_s"]
    out["zenoh-python ring, clients through a router"] = lambda k: ring_stats(True, a.loops, sized=True)["loops_per_s"]
    for case in CASES:
        out[f"core objects in one process, {case} (no bus)"] = lambda k, case=case: in_process(case, a.steps, k)
    for tag, tree in trees.items():
        for case, (launch, goal) in CASES.items():
            for arr in ARRANGEMENTS:
                # The revision's launch file, in the same arrangement.
                f = launch_variant(str(tree / "configs" / launch), arr, tmp / f"variants{tag}")
                name = f"lmsim {case}_demo {arr}{tag and f' @{tag}'}"
                cpu[name] = []
                out[name] = (lambda k, tree=tree, f=f, goal=goal, name=name:
                             demo(tree, f, goal, a.steps, k, tmp / f"{name.replace(' ', '_')}_{k}",
                                  _new(cpu[name])))
    return out


def _new(runs: list[dict[str, float]]) -> dict[str, float]:
    runs.append({})
    return runs[-1]


def cpu_line(name: str, runs: list[dict[str, float]]) -> str:
    """The median over runs of each process's CPU microseconds per step, and of their sum."""
    roles = sorted({r for run in runs for r in run}, key=lambda r: (r == "demo", r))
    med = {r: statistics.median(run.get(r, 0.0) for run in runs) for r in roles}
    med = {r: v for r, v in med.items() if v >= 1.0}  # a helper process that did nothing on the loop
    total = statistics.median(sum(run.values()) for run in runs)
    return f"  {name:48s} " + ", ".join(f"{r} {v:.0f}" for r, v in med.items()) + f"; all {total:.0f}"


def summary_line(name: str, xs: list[float], ref: float | None, core: float | None = None) -> str:
    """Median [min-max]; for ours, x the dora ring's median (``ref``) and x the core loop's (``core``)."""
    m = statistics.median(xs)
    ratio = f"  {m / ref:.2f}x" if ref and name.startswith(("lmsim", "core")) else ""
    of_core = f"  ({m / core:.2f} of core)" if core else ""
    return f"  {name:48s} {m:7.0f} [{min(xs):.0f}-{max(xs):.0f}]{ratio}{of_core}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5, help="interleaved repeats (every contender once each)")
    ap.add_argument("--loops", type=int, default=5000, help="loops of a ring run")
    ap.add_argument("--steps", type=int, default=3000, help="steps of one of our runs")
    ap.add_argument("--trace-steps", type=int, default=2000, help="steps of the traced track separate run")
    ap.add_argument("--open-seeds", default="0-9", help="seeds of the open-loop runs (ekf_demo, 1000 steps)")
    ap.add_argument("--rev", default=None, help="also run ours and the open loop from this git revision")
    a = ap.parse_args()
    if a.repeats < 1 or a.loops < 1 or a.steps < 1:
        print("closed_loop.py: --repeats, --loops and --steps must be at least 1", file=sys.stderr)
        return 2
    tmp = Path(tempfile.mkdtemp(prefix="lmsim-loop-"))
    trees = {"": ROOT} | ({a.rev: checkout(a.rev, tmp)} if a.rev else {})
    for tag in trees:  # the launch variants' directories
        for d in (tmp / f"variants{tag}", tmp / f"trace{tag}"):
            d.mkdir(parents=True, exist_ok=True)
    try:
        return report(a, tmp, trees)
    finally:
        if a.rev:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(trees[a.rev])], check=False)


def report(a: argparse.Namespace, tmp: Path, trees: dict[str, Path]) -> int:
    cpu: dict[str, list[dict[str, float]]] = {}
    runs = contenders(a, tmp, trees, cpu)
    rates: dict[str, list[float]] = {n: [] for n in runs}
    steps_us: dict[str, list[tuple[float, float]]] = {t: [] for t in trees}  # (p50, p99) per traced run
    for k in range(a.repeats):
        for name, run in runs.items():
            rates[name].append(run(k))
        for tag, tree in trees.items():
            f = launch_variant(str(tree / "configs" / "track_demo.toml"), "separate", tmp / f"trace{tag}")
            st = traced_run(f, a.trace_steps, k, None, tmp / f"trace{tag}_{k}", tree)["step"]["step"]
            steps_us[tag].append((statistics.median(st), pct(st, 0.99)) if st else (float("nan"),) * 2)
        print(f"repeat {k}: " + ", ".join(f"{n} {r[-1]:.0f}" for n, r in rates.items()), flush=True)
    open_rates = {tag: [] for tag in trees}
    for i, sd in enumerate(seeds(a.open_seeds)):
        for tag, tree in (list(trees.items()) if i % 2 == 0 else list(trees.items())[::-1]):
            open_rates[tag].append(demo(tree, "ekf_demo.toml", None, 1000, sd, tmp / f"open{tag}{sd}"))
    ref = statistics.median(rates[DORA]) if DORA in rates else None
    print(f"\nmedian [min-max] of {a.repeats} interleaved runs, loops (rings) or steps (ours) per second"
          + (", ours x the dora-rs ring's median" if ref else "") + "; (of core): x the core loop's median")
    for name, xs in rates.items():
        case = next((c for c in CASES if name.startswith(f"lmsim {c}_demo")), None)
        core = statistics.median(rates[f"core objects in one process, {case} (no bus)"]) if case else None
        print(summary_line(name, xs, ref, core))
    print("CPU per step (us, user + system, median of the runs; demo: the embedded router and the recorder)")
    for name, cruns in cpu.items():
        if any(cruns):
            print(cpu_line(name, [c for c in cruns if c]))
    for tag, pp in steps_us.items():
        p50, p99 = statistics.median(p for p, _ in pp), statistics.median(q for _, q in pp)
        print(f"  track_demo separate{tag and f' @{tag}'}, traced: step p50 {p50:.0f} us, p99 {p99:.0f} us "
              f"(p99/p50 {p99 / p50:.1f}; medians of {len(pp)} runs)")
    for tag, xs in open_rates.items():
        print(summary_line(f"open loop ekf_demo 1000 steps, seeds {a.open_seeds}{tag and f' @{tag}'}", xs, None))
    short = a.repeats < 5 or a.loops < 5000 or a.steps < 3000
    print("\nacceptance (issue 28)" + (": fewer than 5 repeats or shorter runs than its 5,000 loops (and 3000"
                                       " steps), start-up weighs: not its figures" if short else ""))
    checks: list[tuple[str, bool]] = []
    for case in CASES:
        for arr, target in TARGETS.items():
            m = statistics.median(rates[f"lmsim {case}_demo {arr}"])
            checks.append((f"{case}_demo {arr} >= {target}x the dora ring: "
                           + (f"{m / ref:.2f}x" if ref else "no dora ring"), bool(ref) and m >= target * ref))
    p50, p99 = (statistics.median(x[i] for x in steps_us[""]) for i in (0, 1))
    checks.append((f"track separate step p99 <= 5x p50: {p99 / p50:.1f}x", p99 <= 5 * p50))
    if a.rev:
        here, then = statistics.median(open_rates[""]), statistics.median(open_rates[a.rev])
        checks.append((f"open loop not slower than {a.rev}: {here:.0f} vs {then:.0f} steps/s "
                       f"({here / then:.2f}x)", here >= then))
    for label, ok in checks:
        print(f"  {'PASS' if ok else 'FAIL'}  {label}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
