"""The landmark tour's nearest-neighbour order: the grid search gives exactly the order of a plain scan (the
nearest point left, the lowest index among equally near ones), so every run's commands stay what they were,
for maps of up to MAX_LANDMARKS points (a plain scan took 426 s for 10,000)."""

from __future__ import annotations

import numpy as np
import pytest

from lmsim_zenoh.core.tour import nearest_neighbour_order


def plain_scan(start: np.ndarray, xy: np.ndarray) -> list[int]:
    left, order, cur = list(range(len(xy))), [], np.asarray(start, dtype=float)
    while left:
        d = [float(np.hypot(*(xy[i] - cur))) for i in left]
        i = left.pop(int(np.argmin(d)))
        order.append(i)
        cur = xy[i]
    return order


def maps(rng: np.random.Generator, kind: str, n: int) -> np.ndarray:
    if kind == "integer":  # many exact ties
        return rng.integers(-3, 4, (n, 2)).astype(float)
    if kind == "uniform":
        return rng.uniform(-50, 50, (n, 2))
    if kind == "clusters":  # two far clusters, one very tight: the grid is rebuilt coarser as points go
        return np.vstack([rng.normal(0, 1, (n // 2, 2)), rng.normal(0, 0.01, (n - n // 2, 2)) + 40])
    if kind == "duplicates":  # every point ten times
        return np.repeat(rng.uniform(-5, 5, (max(n // 10, 1), 2)), 10, axis=0)[:n]
    return np.column_stack([rng.uniform(-50, 50, n), np.zeros(n)])  # a line: no extent in y


@pytest.mark.parametrize("kind", ["integer", "uniform", "clusters", "duplicates", "line"])
def test_the_grid_search_gives_the_plain_scans_order(kind):
    rng = np.random.default_rng(len(kind))
    for _ in range(40):
        n = int(rng.integers(0, 300))
        xy = maps(rng, kind, n)
        start = rng.uniform(-600, 600, 2)  # often far outside the map
        assert nearest_neighbour_order(start, xy) == plain_scan(start, xy)


def test_a_large_map_is_ordered_completely():
    xy = np.random.default_rng(0).uniform(-900, 900, (20_000, 2))
    order = nearest_neighbour_order(np.array([1000.0, 0.0]), xy)
    assert sorted(order) == list(range(len(xy)))
    # each step goes to the nearest point left (checked on a sample of steps against all points left)
    left = np.ones(len(xy), dtype=bool)
    cur = np.array([1000.0, 0.0])
    for k, i in enumerate(order):
        if k % 997 == 0:
            d = np.hypot(*(xy[left] - cur).T)
            assert np.hypot(*(xy[i] - cur)) == d.min()
        left[i] = False
        cur = xy[i]
