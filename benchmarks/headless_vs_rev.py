"""Headless demo throughput of this tree against an earlier revision, measured in the same run.

    python benchmarks/headless_vs_rev.py --rev 52af6af              # default launch file, seeds 0-9, 1000 steps
    python benchmarks/headless_vs_rev.py --rev 52af6af --rounds 3 --config track_demo.toml

The revision is checked out into a temporary git worktree (removed at the end). For each round and
seed, `lmsim demo --headless` runs once from each tree, alternating which goes first, so both see the
same machine load; each run's figure is the summary's steps/s. Prints every run, then per tree the
median over all runs and the ratio of the medians (this tree / the revision), then the ratios of the
pairs (the two runs of one seed and round) with their quartiles.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from headless_seeds import seeds  # the same seed list syntax (0-9,12)

ROOT = Path(__file__).resolve().parent.parent


def run(tree: Path, config: str | None, steps: int, seed: int) -> float:
    with tempfile.TemporaryDirectory(prefix="lmsim-vs-") as out:
        cmd = [sys.executable, "-m", "lmsim_zenoh", "demo", "--headless", "--steps", str(steps), "--seed", str(seed),
               "--out", out] + (["--config", config] if config else [])
        env = {**os.environ, "PYTHONPATH": str(tree)}  # this tree's or the revision's packages first
        r = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, timeout=600)
        if r.returncode != 0:
            raise SystemExit(f"{tree}: seed {seed} failed:\n{r.stderr[-2000:]}")
        return float(json.loads((Path(out) / "summary.json").read_text())["steps_per_s"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rev", required=True, help="the git revision to compare with")
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--config", default=None, help="launch file (default: the demo's default)")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="lmsim-rev-") as tmp:
        base = Path(tmp) / "rev"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(base), a.rev], check=True)
        # The editable install maps lmsim_zenoh.nodes to this tree's nodes/ (the package-dir mapping), which
        # the revision's own lmsim_zenoh package would fall back to: give it its own nodes/ inside it.
        if (base / "nodes").is_dir() and not (base / "lmsim_zenoh" / "nodes").exists():
            (base / "lmsim_zenoh" / "nodes").symlink_to("../nodes", target_is_directory=True)
        try:
            res: dict[str, list[float]] = {"this tree": [], a.rev: []}
            trees = [("this tree", ROOT), (a.rev, base)]
            for rnd in range(a.rounds):
                for i, seed in enumerate(seeds(a.seeds)):
                    for name, tree in trees if (i + rnd) % 2 == 0 else trees[::-1]:
                        res[name].append(run(tree, a.config, a.steps, seed))
                    print(f"round {rnd} seed {seed}: this tree {res['this tree'][-1]:.0f} steps/s, "
                          f"{a.rev} {res[a.rev][-1]:.0f}", flush=True)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)], check=False)
    m_here, m_rev = statistics.median(res["this tree"]), statistics.median(res[a.rev])
    print(f"median over {len(res['this tree'])} runs: this tree {m_here:.0f} steps/s, {a.rev} {m_rev:.0f} steps/s: "
          f"ratio {m_here / m_rev:.2f}")
    # The same seed and round, run back to back: a pair sees nearly the same machine load, so the pairs'
    # ratios show the spread that the ratio of the medians hides.
    pairs = sorted(h / r for h, r in zip(res["this tree"], res[a.rev], strict=True))
    q1, q2, q3 = statistics.quantiles(pairs, n=4) if len(pairs) > 1 else (pairs[0],) * 3
    faster = sum(p > 1 for p in pairs)
    print(f"per pair (same seed and round): median ratio {q2:.2f}, quartiles {q1:.2f}-{q3:.2f}; this tree faster "
          f"in {faster} of {len(pairs)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
