"""Benchmark: our numpy path search vs the plain heapq A* on maze-like grids.

Run: ``python benchmarks/astar_bench.py``. Builds a 150x150 and a 1000x1000 grid
with maze-like walls (deterministic seed), start and goal in opposite corners,
times :func:`lmsim_zenoh.planning.astar.astar` (median of several runs) and
:func:`astar_reference` on the same grids, and checks that both path lengths agree.
"""

from __future__ import annotations

import statistics
import sys
import time

import numpy as np

from lmsim_zenoh.planning.astar import astar, astar_reference, path_length


def maze_grid(n: int, seed: int = 0) -> np.ndarray:
    """An n x n grid with long walls every ~n/10 cells, each broken by a few random doorways.

    Vertical walls span the whole height and horizontal wall stubs hang between
    them, so a corner-to-corner path must weave through doorways. Some random
    clutter (small blocks) is sprinkled in the free space.
    """
    rng = np.random.default_rng(seed)
    occ = np.zeros((n, n), dtype=bool)
    step = max(n // 10, 6)
    thick = max(n // 150, 1)
    door = max(n // 30, 3)
    for i, c in enumerate(range(step, n - step // 2, step)):
        occ[:, c:c + thick] = True
        for _ in range(2):  # two doorways per vertical wall, alternating top/bottom halves
            lo, hi = (0, n // 2 - door) if i % 2 == 0 else (n // 2, n - door)
            r = int(rng.integers(lo, hi))
            occ[r:r + door, c:c + thick] = False
        for _ in range(3):  # horizontal stubs between this wall and the next
            r = int(rng.integers(step // 2, n - step // 2))
            occ[r:r + thick, c:min(c + int(step * 0.7), n)] = True
    for _ in range(n // 3):  # clutter
        r, c = (int(v) for v in rng.integers(0, n - 3, size=2))
        occ[r:r + 2, c:c + 2] = True
    occ[: n // 20 + 2, : n // 20 + 2] = False  # keep the corners free
    occ[-(n // 20 + 2):, -(n // 20 + 2):] = False
    return occ


def _time(fn, reps: int) -> tuple[float, list]:
    times, out = [], None
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times), out


def main() -> int:
    ok = True
    for n, reps, ref_reps in ((150, 15, 3), (1000, 5, 1)):
        occ = maze_grid(n, seed=1)
        start, goal = (1, 1), (n - 2, n - 2)
        ms, path = _time(lambda occ=occ, s=start, g=goal: astar(occ, s, g), reps)
        ref_ms, ref = _time(lambda occ=occ, s=start, g=goal: astar_reference(occ, s, g), ref_reps)
        if path is None or ref is None:
            print(f"{n}x{n}: no path (ours={path is not None}, reference={ref is not None})")
            ok = False
            continue
        la, lb = path_length(path), path_length(ref)
        same = abs(la - lb) < 1e-6
        ok &= same
        print(f"{n}x{n}: astar {ms:8.1f} ms (median of {reps})   heapq A* {ref_ms:8.1f} ms "
              f"(median of {ref_reps})   ratio {ref_ms / ms:6.1f}x   length {la:.3f} vs {lb:.3f} "
              f"{'OK' if same else 'MISMATCH'}   ({len(path)} cells, {occ.mean():.0%} occupied)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
