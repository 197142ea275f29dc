"""lmsim batch: the in-process engine against the bus pipeline on the same runs, and 1 vs 2 local workers.

    python benchmarks/batch_engines.py                               # seeds 0-4, 1000 steps; a 40-run batch
    python benchmarks/batch_engines.py --seeds 3 --steps 500 --batch-runs 20
    python benchmarks/batch_engines.py --skip-workers                # engines only

Engines: for each launch file (ekf_demo: open loop; track_demo: closed loop) and seed, the bus engine
(``lmsim demo --headless``: a router and every node its own process) and the inproc engine (the same node
logics in one process) make the same run, one after the other in this process's order (interleaved, so
both see the same load). Printed per run: the run's wall time from start to files written, its steps/s
(steps / that wall time) and the pipeline's own steps/s from summary.json (first step to last message:
no process start-up) and the CPU seconds the run took (this process for inproc; the demo and all its node
processes for bus: what bounds a batch's throughput once every core has a worker); then the medians and
their ratios, inproc over bus. The TUM files of every pair are compared byte for byte.

Workers: the same batch (ekf_demo, --batch-runs seeds, inproc) on an embedded Dask cluster of 1 and then
2 local workers, each into a fresh directory; the ratio of their wall times (cluster start-up included).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

from lmsim_zenoh.sweeps.cluster import dask_executor
from lmsim_zenoh.sweeps.engines import execute
from lmsim_zenoh.sweeps.results import RunStore
from lmsim_zenoh.sweeps.runner import run_batch
from lmsim_zenoh.sweeps.sweep import RunSpec, load_sweep

CASES = ("ekf_demo.toml", "track_demo.toml")


def engines(steps: int, seeds: int) -> bool:
    same = True
    for launch in CASES:
        wall: dict[str, list[float]] = {"bus": [], "inproc": []}
        pipe: dict[str, list[float]] = {"bus": [], "inproc": []}
        cpu: dict[str, list[float]] = {"bus": [], "inproc": []}
        for seed in range(seeds):
            spec = RunSpec(f"{launch}-{seed}", launch, None, None, seed, steps)
            res = {}
            for e in ("bus", "inproc"):
                c0 = _cpu(e)
                res[e] = execute(spec, e)
                cpu[e].append(_cpu(e) - c0)
            for e, r in res.items():
                if not r.ok:
                    raise SystemExit(f"{launch} seed {seed} {e}: {r.error}\n{r.log_tail}")
                wall[e].append(r.wall_s)
                pipe[e].append(json.loads(r.files["summary.json"])["steps_per_s"])
            tums = sorted(n for n in res["bus"].files if n.endswith(".tum"))
            identical = all(res["bus"].files[n] == res["inproc"].files.get(n) for n in tums)
            same &= identical
            print(f"{launch} seed {seed}: bus {wall['bus'][-1]:.2f} s ({steps / wall['bus'][-1]:.0f} steps/s, "
                  f"pipeline {pipe['bus'][-1]:.0f}, CPU {cpu['bus'][-1]:.2f} s), inproc {wall['inproc'][-1]:.2f} s "
                  f"({steps / wall['inproc'][-1]:.0f} steps/s, pipeline {pipe['inproc'][-1]:.0f}, CPU "
                  f"{cpu['inproc'][-1]:.2f} s); TUM files {'identical' if identical else 'DIFFERENT'}", flush=True)
        wb, wi = statistics.median(wall["bus"]), statistics.median(wall["inproc"])
        cb, ci = statistics.median(cpu["bus"]), statistics.median(cpu["inproc"])
        pb, pi = statistics.median(pipe["bus"]), statistics.median(pipe["inproc"])
        print(f"{launch}: median run wall bus {wb:.2f} s, inproc {wi:.2f} s: inproc {wb / wi:.1f}x the bus "
              f"({steps / wb:.0f} vs {steps / wi:.0f} steps/s end to end); pipeline only {pb:.0f} vs {pi:.0f} "
              f"steps/s: {pi / pb:.1f}x; CPU per run {cb:.2f} vs {ci:.2f} s: {cb / ci:.1f}x", flush=True)
    return same


def _cpu(engine: str) -> float:
    """CPU seconds so far: of this process (inproc runs here), or of its finished children and their
    descendants (the bus demo and its nodes)."""
    if engine == "inproc":
        return time.process_time()
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def workers(runs: int, steps: int) -> None:
    with tempfile.TemporaryDirectory(prefix="lmsim-bench-") as tmp:
        sweep = Path(tmp) / "bench.toml"
        sweep.write_text(f'launch = ["ekf_demo.toml"]\nseeds = "0-{runs - 1}"\nsteps = {steps}\n')
        sw = load_sweep(sweep)
        walls = {}
        for n in (1, 2):
            res = run_batch(sw, Path(tmp) / f"w{n}", "inproc", dask_executor(workers=n), stream=io.StringIO())
            if res.failed or res.made != runs:
                raise SystemExit(f"{n} worker(s): {res.made} made, {res.failed} failed")
            walls[n] = res.wall_s
            store = RunStore(Path(tmp) / f"w{n}")
            per_run = statistics.median(store.record(s.run_id)["wall_s"] for s in sw.runs)
            print(f"{runs} runs x {steps} steps on {n} local worker(s): {res.wall_s:.1f} s (median run "
                  f"{per_run:.2f} s: a run that takes longer with more workers had no free core)", flush=True)
        print(f"1 vs 2 workers: wall time ratio {walls[1] / walls[2]:.2f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--batch-runs", type=int, default=40)
    ap.add_argument("--batch-steps", type=int, default=1000)
    ap.add_argument("--skip-engines", action="store_true")
    ap.add_argument("--skip-workers", action="store_true")
    a = ap.parse_args()
    print(f"load average before: {' '.join(f'{x:.1f}' for x in os.getloadavg())}, cores {os.cpu_count()}")
    same = True
    if not a.skip_engines:
        same = engines(a.steps, a.seeds)
    if not a.skip_workers:
        workers(a.batch_runs, a.batch_steps)
    print(f"load average after: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
