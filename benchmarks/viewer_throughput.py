"""Does the viewer slow the simulation? Headless demo throughput with and without it, in one run.

Runs ``lmsim demo --headless --steps N --seed S --out DIR`` alternately without
and with ``--rrd FILE`` (which attaches the viewer in --save mode), reads
``steps_per_s`` from each summary.json and prints the medians and their ratio.
Alternating keeps slow drifts of the machine out of the ratio.

    python benchmarks/viewer_throughput.py --repeats 3 --steps 2000
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

log = logging.getLogger("bench.viewer")


def run_once(steps: int, seed: int, out: Path, rrd: Path | None, timeout: float) -> dict:
    argv = [sys.executable, "-m", "lmsim_zenoh", "demo", "--headless", "--steps", str(steps), "--seed", str(seed),
            "--out", str(out), "--log-level", "warning"]
    if rrd is not None:
        argv += ["--rrd", str(rrd)]
    p = subprocess.run(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=timeout)
    if p.returncode != 0:
        raise RuntimeError(f"demo failed ({p.returncode}):\n{p.stdout[-2000:]}")
    return json.loads((out / "summary.json").read_text())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3, help="runs of each kind")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=120.0)
    ap.add_argument("--json", default=None, metavar="FILE", help="also write the figures as JSON")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    rates: dict[str, list[float]] = {"without": [], "with": []}
    rrd_sizes: list[int] = []
    with tempfile.TemporaryDirectory(prefix="lmsim-viewer-bench-") as tmp:
        for i in range(a.repeats):
            for kind in ("without", "with"):
                out = Path(tmp) / f"{kind}{i}"
                rrd = out / "run.rrd" if kind == "with" else None
                s = run_once(a.steps, a.seed + i, out, rrd, a.timeout)
                if s["steps"] != a.steps:
                    raise RuntimeError(f"{kind} run {i}: {s['steps']} of {a.steps} steps")
                rates[kind].append(float(s["steps_per_s"]))
                if rrd is not None:
                    rrd_sizes.append(rrd.stat().st_size)
                log.info("run %d %-7s viewer: %7.0f steps/s", i, kind, s["steps_per_s"])
    med = {k: statistics.median(v) for k, v in rates.items()}
    ratio = med["with"] / med["without"]
    log.info("median steps/s without viewer %.0f, with viewer %.0f: ratio %.2f (target >= 0.80); "
             "rrd %.1f MB median", med["without"], med["with"], ratio, statistics.median(rrd_sizes) / 1e6)
    if a.json:
        Path(a.json).write_text(json.dumps({"steps": a.steps, "repeats": a.repeats, "rates": rates,
                                            "median": med, "ratio": ratio, "rrd_bytes": rrd_sizes}, indent=2))
    return 0 if ratio >= 0.8 else 1


if __name__ == "__main__":
    sys.exit(main())
