"""Length-optimal grid path search.

Cells are ``(row, col)`` on a boolean grid (True = occupied). Moves are the
4 orthogonal ones (cost 1) and, with ``diagonal=True``, the 4 diagonal ones
(cost sqrt(2)); a diagonal move is allowed only if both orthogonal cells it
passes between are free (no cutting past the corner of an occupied cell).

:func:`astar` is the fast entry point. Despite the name (kept for the reference's
API) it runs an exact *bidirectional batched Dijkstra* in numpy: every edge costs
at least 1, so all open cells whose tentative distance is below ``min + 1`` are
final and are expanded together in one vectorised step. The number of numpy
steps is about the path length in cells rather than the number of cells, which
brings a 1000x1000 maze from several seconds (plain heapq A*) to a few hundred
milliseconds. :func:`astar_reference` is the plain heapq A* kept as the baseline.
"""

from __future__ import annotations

import heapq
import math

import numpy as np

SQRT2 = math.sqrt(2.0)

Cell = tuple[int, int]

_ORTHO = ((-1, 0), (1, 0), (0, -1), (0, 1))
_DIAG = ((-1, -1), (-1, 1), (1, -1), (1, 1))


def _check(occupied: np.ndarray, cell: Cell, name: str) -> tuple[int, int]:
    r, c = int(cell[0]), int(cell[1])
    rows, cols = occupied.shape
    if not (0 <= r < rows and 0 <= c < cols):
        raise ValueError(f"{name} cell {(r, c)} is off the grid ({rows} rows x {cols} cols)")
    if occupied[r, c]:
        raise ValueError(f"{name} cell {(r, c)} is occupied")
    return r, c


def _validate(occupied: np.ndarray, start: Cell, goal: Cell) -> tuple[np.ndarray, Cell, Cell]:
    occ = np.asarray(occupied, dtype=bool)
    if occ.ndim != 2:
        raise ValueError(f"occupied must be a 2-D grid, got shape {occ.shape}")
    return occ, _check(occ, start, "start"), _check(occ, goal, "goal")


def path_length(path: list[Cell]) -> float:
    """Length of a cell path: 1 per orthogonal step, sqrt(2) per diagonal step."""
    total = 0.0
    for (r0, c0), (r1, c1) in zip(path, path[1:], strict=False):
        total += SQRT2 if (r0 != r1 and c0 != c1) else 1.0
    return total


def _moves(diagonal: bool) -> list[tuple[int, int, float]]:
    moves = [(dr, dc, 1.0) for dr, dc in _ORTHO]
    if diagonal:
        moves += [(dr, dc, SQRT2) for dr, dc in _DIAG]
    return moves


class _Graph:
    """The padded flat grid with, for each move, where it is allowed."""

    def __init__(self, occ: np.ndarray, diagonal: bool):
        rows, cols = occ.shape
        self.width = cols + 2
        free = np.zeros((rows + 2, cols + 2), dtype=bool)  # a 1-cell occupied border
        free[1:-1, 1:-1] = ~occ
        self.size = free.size
        moves = _moves(diagonal)
        self.offsets = np.array([dr * self.width + dc for dr, dc, _ in moves], dtype=np.int64)
        self.costs = np.array([w for _, _, w in moves])
        # ok[k, i]: move k from flat cell i lands on a free cell without cutting a corner.
        ok = np.zeros((len(moves),) + free.shape, dtype=bool)
        inner = (slice(1, -1), slice(1, -1))
        h, w = free.shape

        def shifted(dr: int, dc: int) -> np.ndarray:  # free[r + dr, c + dc] over the inner cells
            return free[1 + dr:h - 1 + dr, 1 + dc:w - 1 + dc]

        for k, (dr, dc, _) in enumerate(moves):
            m = free[inner] & shifted(dr, dc)
            if dr and dc:
                m &= shifted(dr, 0) & shifted(0, dc)
            ok[k][inner] = m
        ok = ok.reshape(len(moves), -1)
        self.ok2 = np.concatenate((ok, ok), axis=1)  # ok2[k, i] for i in 0..2N-1 (both searches)

    def flat(self, cell: Cell) -> int:
        return (cell[0] + 1) * self.width + (cell[1] + 1)

    def cell(self, i: int) -> Cell:
        return (i // self.width - 1, i % self.width - 1)


def _chain(move: np.ndarray, offsets: np.ndarray, i: int) -> list[int]:
    """Follow the recorded moves back from cell ``i`` to its search's source."""
    out = [i]
    k = int(move[i])
    while k >= 0:
        i -= int(offsets[k])
        out.append(i)
        k = int(move[i])
    return out


def astar(occupied: np.ndarray, start: Cell, goal: Cell, diagonal: bool = True) -> list[Cell] | None:
    """Shortest path from ``start`` to ``goal`` (both included) or None when unreachable.

    Raises ValueError when the grid is not 2-D or start/goal is off the grid or occupied.

    Both searches (from the start and from the goal) live in one pair of arrays of
    2N labels (forward cells are 0..N-1, backward cells N..2N-1) so that one round
    of numpy calls advances both wavefronts. The search stops when the two open
    minima add up to at least the best meeting length found, which is exact.
    """
    occ, s, t = _validate(occupied, start, goal)
    if s == t:
        return [s]
    g = _Graph(occ, diagonal)
    n = g.size
    dist = np.full(2 * n, np.inf)
    move = np.full(2 * n, -1, dtype=np.int8)  # index of the move that reached each cell
    stamp = np.full(2 * n, -1, dtype=np.int64)
    src_f, src_b = g.flat(s), g.flat(t) + n
    dist[src_f] = dist[src_b] = 0.0
    cells = np.array([src_f, src_b])  # the open cells of both searches
    side = np.array([False, True])  # True for backward cells
    n2 = 2 * n
    best, meet = math.inf, -1
    while True:
        d = dist[cells]
        d_f, d_b = d[~side], d[side]
        top_f = float(d_f.min()) if d_f.size else math.inf
        top_b = float(d_b.min()) if d_b.size else math.inf
        if top_f + top_b >= best:
            break  # no path through a cell still open can be shorter
        if math.isinf(top_f) or math.isinf(top_b):
            return None  # one side exhausted its component without meeting the other
        # Every open cell below its side's min + 1 is final (each move costs >= 1): expand them all.
        sel = d < np.where(side, top_b + 1.0, top_f + 1.0)
        batch, d_batch, rest = cells[sel], d[sel], cells[~sel]
        ks, rows = g.ok2[:, batch].nonzero()
        nb = batch[rows] + g.offsets[ks]
        nd = d_batch[rows] + g.costs[ks]
        better = nd < dist[nb] - 1e-9  # the tolerance stops float-rounding churn
        ks, nb, nd = ks[better], nb[better], nd[better]
        np.minimum.at(dist, nb, nd)
        d_nb = dist[nb]
        win = d_nb == nd
        move[nb[win]] = ks[win]
        if nb.size:
            both = d_nb + dist[(nb + n) % n2]
            k = int(np.argmin(both))
            if both[k] < best:
                best, meet = float(both[k]), int(nb[k]) % n
        # New open cells: the unexpanded rest plus the improved cells, each once.
        cand = np.concatenate((rest, nb))
        idx = np.arange(cand.size)
        stamp[cand] = idx
        cells = cand[stamp[cand] == idx]
        side = cells >= n
    if meet < 0:
        return None
    fwd = _chain(move, g.offsets, meet)[::-1]
    bwd = [i - n for i in _chain(move, g.offsets, meet + n)[1:]]
    return [g.cell(i) for i in fwd + bwd]


def astar_reference(
    occupied: np.ndarray, start: Cell, goal: Cell, diagonal: bool = True
) -> list[Cell] | None:
    """Plain heapq A* with the octile (or Manhattan) heuristic: the baseline for tests and benchmarks."""
    occ, s, t = _validate(occupied, start, goal)
    rows, cols = occ.shape
    moves = _moves(diagonal)

    def h(r: int, c: int) -> float:
        dr, dc = abs(r - t[0]), abs(c - t[1])
        if diagonal:
            return (SQRT2 - 1.0) * min(dr, dc) + max(dr, dc)
        return float(dr + dc)

    g = {s: 0.0}
    parent: dict[Cell, Cell] = {}
    heap = [(h(*s), 0.0, s)]
    closed: set[Cell] = set()
    while heap:
        _, gc, cur = heapq.heappop(heap)
        if cur in closed:
            continue
        if cur == t:
            path = [cur]
            while path[-1] in parent:
                path.append(parent[path[-1]])
            return path[::-1]
        closed.add(cur)
        r, c = cur
        for dr, dc, w in moves:
            nr, nc = r + dr, c + dc
            if not (0 <= nr < rows and 0 <= nc < cols) or occ[nr, nc]:
                continue
            if dr and dc and (occ[r + dr, c] or occ[r, c + dc]):
                continue
            ng = gc + w
            if ng < g.get((nr, nc), math.inf):
                g[(nr, nc)] = ng
                parent[(nr, nc)] = cur
                heapq.heappush(heap, (ng + h(nr, nc), ng, (nr, nc)))
    return None
