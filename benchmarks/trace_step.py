"""Where one closed-loop step's time goes: a traced `lmsim demo --headless` (LMSIM_TRACE) broken down per hop.

    python benchmarks/trace_step.py                        # track_demo, filter+planner composed, 2000 steps
    python benchmarks/trace_step.py --variant separate     # every node in its own process
    python benchmarks/trace_step.py --config goal_demo.toml --goal 8 -8 --variant shipped

``--cpu N`` runs the loop's processes (sim, filter, planner) on CPU N only (the launch file's ``cpus``).
``--variant`` picks the processes: ``composed`` the filter and the planner in one process and the sim
alone, ``separate`` every node alone, ``shipped`` the launch file as it is (the built-in closed-loop
files run sim, filter and planner in one process: their hops are direct calls).

Each hop (sim/cmd: planner -> sim, sim/meas: sim -> filter, filter/state/ekf_slam: filter -> planner) is
split into encode+put (the sender's encoding, on-disk history and Zenoh put), transit (put returned ->
the receiver's callback: routing and wake-up), decode (msgpack + validation), lock and compute (the
receiver's logic); hop is put -> logic called. With the loop on one CPU (``--cpu``) the woken receiver
often runs before the sender's put has returned (wake-up preemption): encode+put then holds the
receiver's start and transit is negative; the hop (put -> logic called) is what compares. Medians and
p99 in microseconds over every step after the first 50.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from lmsim_zenoh.core.config import resolve_path
from lmsim_zenoh.runtime.bus import free_tcp_port
from lmsim_zenoh.runtime.trace import STAGES, loop_breakdown, read_traces


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))] if xs else float("nan")


VARIANTS = ("composed", "separate", "shipped")


LOOP_COMMANDS = ('command = "sim"', 'command = "filter"', 'command = "planner"')


def launch_variant(config: str, variant: str, tmp: Path, cpu: int | None = None) -> str:
    """A copy of launch file ``config`` with the processes of ``variant`` (see the module docstring): the
    ``process`` lines dropped, of every node (separate) or of the sim only (composed); with ``cpu``, the
    loop's nodes (sim, filter, planner) get ``cpus = [cpu]``."""
    if variant == "shipped" and cpu is None:
        return config
    out, block = [], []

    def flush() -> None:
        sim = any(ln.strip() == 'command = "sim"' for ln in block)
        out.extend(ln for ln in block if not (ln.startswith("process") and variant != "shipped"
                                              and (variant == "separate" or sim)))
        if cpu is not None and any(ln.strip() in LOOP_COMMANDS for ln in block):
            out.append(f"cpus = [{cpu}]")
        block.clear()

    for ln in resolve_path(config).read_text().splitlines():
        if ln.strip() == "[[node]]":
            flush()
        block.append(ln)
    flush()
    path = tmp / f"{variant}{'' if cpu is None else f'_cpu{cpu}'}_{Path(config).name}"
    path.write_text("\n".join(out) + "\n")
    return str(path)


def traced_run(config: str, steps: int, seed: int, goal, out: Path, tree: Path | None = None) -> dict:
    """The loop's breakdown (loop_breakdown) of one traced run; with ``tree``, lmsim from that source tree."""
    trace_dir = out / "trace"
    env = {**os.environ, "LMSIM_TRACE": str(trace_dir), **({"PYTHONPATH": str(tree)} if tree else {})}
    # A port of its own: the default (7447, when free) is what every other demo on the machine takes too.
    cmd = [sys.executable, "-m", "lmsim_zenoh", "demo", "--config", config, "--headless", "--steps", str(steps),
           "--seed", str(seed), "--out", str(out), "--listen", f"tcp/127.0.0.1:{free_tcp_port()}"]
    if goal:
        cmd += ["--goal", *map(str, goal)]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tree)
    if r.returncode != 0:
        raise SystemExit(f"{config} failed:\n{r.stderr[-2000:]}")
    return loop_breakdown(read_traces(trace_dir), "filter/state/ekf_slam")


def report(res: dict, title: str) -> None:
    print(f"{title}: step p50 {statistics.median(res['step']['step']):.0f} us "
          f"(p99 {pct(res['step']['step'], 0.99):.0f})")
    print(f"  {'hop':24s}" + "".join(f"{s:>13s}" for s in (*STAGES, "hop")) + "   (p50 us; hop p99)")
    for key in ("sim/cmd", "sim/meas", "filter/state/ekf_slam"):
        st = res[key]
        cells = "".join(f"{statistics.median(st[s]):13.0f}" if st[s] else f"{'-':>13s}" for s in (*STAGES, "hop"))
        print(f"  {key:24s}{cells}   {pct(st['hop'], 0.99):.0f}" if st["hop"] else f"  {key:24s}{cells}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="track_demo.toml")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--goal", type=float, nargs=2, default=None)
    ap.add_argument("--variant", choices=VARIANTS, default="composed")
    ap.add_argument("--cpu", type=int, default=None, help="run the loop's processes on this CPU only (cpus)")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="lmsim-trace-") as tmp:
        config = launch_variant(a.config, a.variant, Path(tmp), a.cpu)
        where = "" if a.cpu is None else f", loop on CPU {a.cpu}"
        report(traced_run(config, a.steps, a.seed, a.goal, Path(tmp)), f"{a.config} ({a.variant}{where})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
