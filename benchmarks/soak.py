"""Soak: RSS of every process of a long headless run, from 10% in to the end (issue 9: < 10% growth).

    python benchmarks/soak.py                      # 100,000 steps, default launch file
    python benchmarks/soak.py --steps 20000 --config filters_demo.toml

Samples /proc/PID/status (VmRSS) of lmsim demo and of each node it starts, four times a second, and
prints per process the RSS at 10% of the steps and at the end, the growth between them, and the peak after
10% (the demo draws summary.png at the very end). A process's RSS moves by about 10% within seconds
(allocator arenas, Zenoh's queues under back-pressure), so besides the single samples it prints the
medians of the samples taken in steps 10-15% and 95-100% of the run (before the nodes are stopped): a
leak shows in those, a momentary peak does not.
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path


def rss_kib(pid: int, field: str = "VmRSS") -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--config", default="ekf_demo.toml")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--field", default="VmRSS", choices=("VmRSS", "RssAnon"),
                    help="VmRSS (all resident pages) or RssAnon (without shared libraries' pages, touched lazily)")
    ap.add_argument("extra", nargs="*", help="more arguments for lmsim demo (after --), e.g. -- --set "
                    "trajectory.lead=0")
    a = ap.parse_args()
    out = Path(tempfile.mkdtemp(prefix="lmsim-soak-"))
    demo = subprocess.Popen([sys.executable, "-m", "lmsim_zenoh", "demo", "--headless", "--config", a.config,
                             "--steps", str(a.steps), "--seed", str(a.seed), "--out", str(out), *a.extra],
                            stderr=subprocess.PIPE, text=True)
    pids = {"demo": demo.pid}
    step = [0]

    def pump() -> None:
        log = open(out / "demo.log", "w")
        for line in demo.stderr:
            log.write(line)
            m = re.search(r"started (\S+) \(pid (\d+)\)", line)
            if m:
                pids[m.group(1)] = int(m.group(2))
            m = re.search(r"step (\d+)/", line)
            if m:
                step[0] = int(m.group(1))

    threading.Thread(target=pump, daemon=True).start()
    at10: dict[str, int] = {}
    last: dict[str, int] = {}
    peak: dict[str, int] = {}  # the highest after 10% (the end of a run draws its summary)
    early: dict[str, list[int]] = {}  # samples in steps 10-15%
    late: dict[str, list[int]] = {}  # samples in steps 95-100%, while the run goes on
    while demo.poll() is None:
        for name, pid in list(pids.items()):
            r = rss_kib(pid, a.field)
            if r is None:
                continue
            last[name] = r
            if step[0] >= a.steps // 10 and name not in at10:
                at10[name] = r
            if name in at10:
                peak[name] = max(peak.get(name, 0), r)
            if a.steps // 10 <= step[0] <= a.steps * 15 // 100:
                early.setdefault(name, []).append(r)
            elif a.steps * 95 // 100 <= step[0] < a.steps:
                late.setdefault(name, []).append(r)
        time.sleep(0.25)
    print(f"{a.steps} steps, exit {demo.returncode}, output in {out}, {a.field}")
    print(f"{'process':12s} {'RSS at 10% (MiB)':>17s} {'at the end':>11s} {'growth':>8s} {'peak after 10%':>15s}   "
          f"{'median 10-15%':>13s} {'median 95-100%':>14s} {'growth':>7s}")
    for name in pids:
        if name in at10 and name in last:
            row = (f"{name:12s} {at10[name] / 1024:17.1f} {last[name] / 1024:11.1f} "
                   f"{100 * (last[name] - at10[name]) / at10[name]:7.1f}% {peak[name] / 1024:11.1f} "
                   f"({100 * (peak[name] - at10[name]) / at10[name]:+.1f}%)")
            if early.get(name) and late.get(name):
                e, f = statistics.median(early[name]), statistics.median(late[name])
                row += f"   {e / 1024:13.1f} {f / 1024:14.1f} {100 * (f - e) / e:6.1f}%"
            print(row)
    return demo.returncode


if __name__ == "__main__":
    raise SystemExit(main())
