"""Acceptance runs of the headless demo over several seeds: accuracy, consistency and throughput.

    python benchmarks/headless_seeds.py                       # default config, seeds 0-9, 1000 steps
    python benchmarks/headless_seeds.py --config ekf_demo.toml --seeds 10-19 --steps 1000

Each run is `lmsim demo --headless` (sim, trajectory and filters as separate
processes). Prints one line per run and the medians per filter.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path


def seeds(spec: str) -> list[int]:
    out: list[int] = []
    for part in spec.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


def _fmt(v: float | None, nd: int = 3) -> str:
    return "n/a" if v is None else f"{v:.{nd}f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="ekf_demo.toml")
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--out", default=None, help="keep the run directories here")
    ap.add_argument("extra", nargs="*", help="extra arguments for lmsim demo (after --)")
    a = ap.parse_args()
    root = Path(a.out or tempfile.mkdtemp(prefix="lmsim-seeds-"))
    rows: dict[str, list[dict]] = {}
    sps, failures = [], 0
    for s in seeds(a.seeds):
        d = root / f"seed{s}"
        r = subprocess.run([sys.executable, "-m", "lmsim_zenoh", "demo", "--config", a.config, "--headless",
                            "--steps", str(a.steps), "--seed", str(s), "--out", str(d), *a.extra],
                           capture_output=True, text=True)
        if r.returncode != 0:
            failures += 1
            print(f"seed {s}: exit {r.returncode}\n{r.stderr[-2000:]}")
            continue
        summ = json.loads((d / "summary.json").read_text())
        tum = {p.stem: sum(1 for _ in p.open()) for p in sorted(d.glob("*.tum"))}
        sps.append(summ["steps_per_s"])
        line = [f"seed {s}: exit 0, {summ['steps_per_s']:.0f} steps/s, tum poses {tum}"]
        if "collisions" in summ:
            line.append(f"collisions {summ['collisions']}")
        line.append(f"true landmarks seen {summ['true_landmarks_seen']}")
        for name, m in summ["filters"].items():
            rows.setdefault(name, []).append(m)
            line.append(f"{name}: ate {_fmt(m['ate_rmse'])} nees {_fmt(m['mean_nees'], 2)} "
                        f"lm_rmse {_fmt(m['landmark_rmse'])} seen {m['landmarks_seen']}")
        print(" | ".join(line), flush=True)
    print(f"\n{len(sps)} runs ok, {failures} failed; median steps/s {statistics.median(sps) if sps else 0:.0f}")
    for name, ms in rows.items():
        def med(k, ms=ms):
            v = [m[k] for m in ms if m[k] is not None]
            return f"{statistics.median(v):.4f}" if v else "n/a"
        print(f"{name}: median ate_rmse {med('ate_rmse')} m, mean_nees {med('mean_nees')}, "
              f"landmark_rmse {med('landmark_rmse')} m, mean_pos_err {med('mean_pos_err')} m")
    print(f"run directories: {root}")
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
