"""A* exactness, pure pursuit convergence and closed-loop planner runs on our maps."""

from __future__ import annotations

import heapq
import math
from pathlib import Path

import numpy as np
import pytest

from lmsim_zenoh.core import maps
from lmsim_zenoh.core.motion import Constraints, move
from lmsim_zenoh.core.world import load_csv
from lmsim_zenoh.planning.astar import astar, astar_reference, path_length
from lmsim_zenoh.planning.goal_planner import MAX_QUEUED_GOALS, Planner, PlannerParams
from lmsim_zenoh.planning.occupancy import OccupancyGrid
from lmsim_zenoh.planning.pursuit import PurePursuit

OUR_MAPS = Path(__file__).resolve().parents[1] / "configs" / "maps"
C = Constraints()


def dijkstra(occ: np.ndarray, s, t, diagonal: bool) -> float | None:
    """Plain Dijkstra path length, independent of the module under test."""
    rows, cols = occ.shape
    moves = [(-1, 0, 1.0), (1, 0, 1.0), (0, -1, 1.0), (0, 1, 1.0)]
    if diagonal:
        moves += [(a, b, math.sqrt(2)) for a in (-1, 1) for b in (-1, 1)]
    dist = {s: 0.0}
    heap = [(0.0, s)]
    while heap:
        d, (r, c) = heapq.heappop(heap)
        if (r, c) == t:
            return d
        if d > dist[(r, c)]:
            continue
        for dr, dc, w in moves:
            nr, nc = r + dr, c + dc
            if not (0 <= nr < rows and 0 <= nc < cols) or occ[nr, nc]:
                continue
            if dr and dc and (occ[r + dr, c] or occ[r, c + dc]):
                continue
            if d + w < dist.get((nr, nc), math.inf):
                dist[(nr, nc)] = d + w
                heapq.heappush(heap, (d + w, (nr, nc)))
    return None


def check_valid(occ: np.ndarray, path, s, t, diagonal: bool) -> None:
    assert path[0] == s and path[-1] == t
    for (r0, c0), (r1, c1) in zip(path, path[1:], strict=False):
        assert not occ[r1, c1]
        dr, dc = r1 - r0, c1 - c0
        assert max(abs(dr), abs(dc)) == 1
        if dr and dc:
            assert diagonal
            assert not occ[r0 + dr, c0] and not occ[r0, c0 + dc], "cut past an occupied corner"


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("diagonal", [True, False])
def test_astar_matches_dijkstra(seed, diagonal):
    rng = np.random.default_rng(seed)
    for density in (0.0, 0.15, 0.3, 0.4):
        n = int(rng.integers(8, 45))
        occ = rng.random((n, int(rng.integers(8, 45)))) < density
        free = np.argwhere(~occ)
        for _ in range(4):
            s, t = (tuple(int(v) for v in free[i]) for i in rng.choice(len(free), 2, replace=False))
            ref = dijkstra(occ, s, t, diagonal)
            path = astar(occ, s, t, diagonal=diagonal)
            base = astar_reference(occ, s, t, diagonal=diagonal)
            if ref is None:
                assert path is None and base is None
                continue
            check_valid(occ, path, s, t, diagonal)
            check_valid(occ, base, s, t, diagonal)
            assert path_length(path) == pytest.approx(ref, abs=1e-9)
            assert path_length(base) == pytest.approx(ref, abs=1e-9)


def test_no_corner_cutting():
    occ = np.zeros((3, 3), dtype=bool)
    occ[0, 1] = occ[1, 0] = True  # (0,0) -> (1,1) only by cutting two corners: impossible
    assert astar(occ, (0, 0), (1, 1)) is None
    occ[1, 0] = False
    assert astar(occ, (0, 0), (1, 1)) == [(0, 0), (1, 0), (1, 1)]
    assert path_length(astar(np.zeros((5, 5), bool), (0, 0), (4, 4))) == pytest.approx(4 * math.sqrt(2))
    assert path_length(astar(np.zeros((5, 5), bool), (0, 0), (4, 4), diagonal=False)) == 8


def test_unreachable_and_errors():
    occ = np.zeros((10, 10), dtype=bool)
    occ[:, 5] = True
    assert astar(occ, (0, 0), (9, 9)) is None
    assert astar_reference(occ, (0, 0), (9, 9)) is None
    assert astar(occ, (3, 3), (3, 3)) == [(3, 3)]
    with pytest.raises(ValueError, match="start.*occupied"):
        astar(occ, (0, 5), (0, 0))
    with pytest.raises(ValueError, match="goal.*occupied"):
        astar(occ, (0, 0), (4, 5))
    with pytest.raises(ValueError, match="start.*off the grid"):
        astar(occ, (-1, 0), (0, 0))
    with pytest.raises(ValueError, match="goal.*off the grid"):
        astar(occ, (0, 0), (0, 10))


def test_astar_large_maze_matches_baseline():
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from astar_bench import maze_grid

    occ = maze_grid(150, seed=3)
    path = astar(occ, (1, 1), (148, 148))
    ref = astar_reference(occ, (1, 1), (148, 148))
    check_valid(occ, path, (1, 1), (148, 148), True)
    assert path_length(path) == pytest.approx(path_length(ref), abs=1e-9)


def _maze_grid(n: int, seed: int) -> np.ndarray:
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from astar_bench import maze_grid

    return maze_grid(n, seed=seed)


def _serpentine(rows: int, cols: int) -> np.ndarray:
    """Full-width walls every other row with one gap at alternating ends: a long winding corridor."""
    occ = np.zeros((rows, cols), dtype=bool)
    for i, r in enumerate(range(1, rows - 1, 2)):
        occ[r, :] = True
        occ[r, -1 if i % 2 == 0 else 0] = False
    return occ


@pytest.mark.parametrize("diagonal", [True, False])
def test_astar_mazes_and_corridors_match_dijkstra(diagonal):
    rng = np.random.default_rng(7)
    grids = [_maze_grid(n, seed) for n, seed in ((40, 0), (64, 1), (90, 2))]
    grids += [_serpentine(31, 23), _serpentine(12, 70)]
    for occ in grids:
        free = np.argwhere(~occ)
        pairs = [(tuple(free[0]), tuple(free[-1]))]
        pairs += [tuple(tuple(int(v) for v in free[i]) for i in rng.choice(len(free), 2, replace=False))
                  for _ in range(5)]
        for s, t in pairs:
            s, t = tuple(int(v) for v in s), tuple(int(v) for v in t)
            ref = dijkstra(occ, s, t, diagonal)
            path = astar(occ, s, t, diagonal=diagonal)
            assert ref is not None
            check_valid(occ, path, s, t, diagonal)
            assert path_length(path) == pytest.approx(ref, abs=1e-9)


@pytest.mark.parametrize("diagonal", [True, False])
def test_astar_unreachable_from_either_side(diagonal):
    occ = np.zeros((60, 60), dtype=bool)
    occ[10:15, 10:15] = True
    occ[11:14, 11:14] = False  # a 3x3 pocket inside a closed ring
    occ[40, 40] = True
    for s, t in (((12, 12), (55, 55)), ((55, 55), (12, 12)), ((11, 11), (13, 13))):
        expected = None if (s[0] < 20) != (t[0] < 20) else dijkstra(occ, s, t, diagonal)
        path = astar(occ, s, t, diagonal=diagonal)
        if expected is None:
            assert path is None
        else:
            assert path_length(path) == pytest.approx(expected, abs=1e-9)


@pytest.mark.parametrize("gains", ["loose", "tight"])
@pytest.mark.parametrize("mode", ["path", "direct"])
def test_pursuit_converges(gains, mode):
    for goal in [(3.0, 4.0), (-5.0, 1.0), (0.0, -6.0), (-1.0, 0.2), (0.4, 0.0)]:
        pp = PurePursuit(C, gains=gains, mode=mode)
        pp.set_path(np.linspace((0.0, 0.0), goal, 25))
        pose = np.zeros(3)
        for _ in range(2000):
            if pp.done(pose):
                break
            fwd, ang = pp.command(pose)
            assert 0.0 <= fwd <= C.d_max and abs(ang) <= C.th_max
            pose = move(pose, fwd, ang)
        assert math.hypot(pose[0] - goal[0], pose[1] - goal[1]) < 0.2
        assert pp.command(pose) == (0.0, 0.0)


def lookahead_reference(path: np.ndarray, pos, l_init: float, l_max: float, l_step: float, corridor: float) -> int:
    """PurePursuit's lookahead as its docstring states it, one radius and one point at a time."""
    d = [math.hypot(x - pos[0], y - pos[1]) for x, y in path]
    best = len(path) - 1 if d[-1] < l_init else None
    k = 0
    while l_init + l_step * k <= l_max + 1e-9 * l_step:
        r = l_init + l_step * k
        j = next((i for i, di in enumerate(d) if di >= r), None)
        if j is None:
            return len(path) - 1  # the whole remaining path is within the radius
        bx, by = path[j, 0] - pos[0], path[j, 1] - pos[1]
        off = 0.0
        for qx, qy in path[:j] - np.asarray(pos[:2]):
            t = min(max((qx * bx + qy * by) / max(bx * bx + by * by, 1e-12), 0.0), 1.0)
            off = max(off, math.hypot(qx - t * bx, qy - t * by))
        if best is not None and j > 0 and off > corridor:
            break
        best = j
        k += 1
    return best if best is not None else 0


def test_lookahead_equals_the_plain_per_radius_search():
    """The vectorised lookahead (running maximum, one chord matrix) picks the point of the plain search
    on random paths, including ones that double back, straight lines and radii that overshoot l_max."""
    rng = np.random.default_rng(7)
    differ = 0
    for case in range(600):
        n = int(rng.integers(1, 50))
        walk = np.cumsum(rng.normal(0, 0.12, (n, 2)), axis=0)
        path = walk if case % 3 else np.linspace((0, 0), rng.normal(0, 2, 2), n)
        pos = rng.normal(0, 0.4, 2)
        l_init, l_step = float(rng.uniform(0.05, 0.5)), float(rng.uniform(0.05, 0.3))
        l_max = l_init + float(rng.uniform(-0.1, 3.0))
        pp = PurePursuit(C, lookahead_dist_init=l_init, lookahead_dist_max=l_max, lookahead_step=l_step,
                         gains="tight" if case % 2 else "loose")
        pp.set_path(path)
        got = pp._choose_lookahead(pos)
        want = path[lookahead_reference(path, pos, l_init, l_max, l_step, pp.gains.corridor)]
        differ += not np.allclose(got, want, atol=0, rtol=0)
    assert differ == 0


def run(planner: Planner, grid: OccupancyGrid, pose, steps: int, rng=None, stop=None):
    """Closed loop with motion.move; returns (final pose, steps, collisions, poses)."""
    pose = np.asarray(pose, dtype=float)
    collisions, poses = 0, [pose]
    for k in range(steps):
        fwd, ang, _ = planner.step(pose)
        if rng is not None and fwd > 0:
            fwd += rng.normal(0, 0.002)
            ang += rng.normal(0, 0.002)
        pose = move(pose, fwd, ang)
        poses.append(pose)
        collisions += grid.is_occupied(pose[0], pose[1], inflated=False)
        if stop is not None and stop(planner, pose):
            return pose, k + 1, collisions, np.array(poses)
    return pose, steps, collisions, np.array(poses)


@pytest.fixture(scope="module")
def building():
    return OccupancyGrid.from_image(OUR_MAPS / "building.png")


def test_building_rooms_need_doorways(building):
    # Straight across is blocked: the top-right room's only door is from the top-middle room.
    start, goal = building.world_to_cell(-8.0, 0.0), building.world_to_cell(7.0, 5.0)
    path = astar(building.inflated, start, goal)
    pts = building.cells_to_world(np.array(path))
    assert path_length(path) * building.resolution > 1.15 * math.hypot(15.0, 5.0)
    assert ((pts[:, 0] > -3) & (pts[:, 0] < 3) & (pts[:, 1] > 1.2)).any()  # goes through room B
    # Closing the B -> C doorway makes the room unreachable.
    occ = building.inflated.copy()
    r0, c0 = building.world_to_cell(3.0, 7.9)
    r1, _ = building.world_to_cell(3.0, 5.8)
    occ[r0:r1 + 1, c0 - 1:c0 + 2] = True
    assert astar(occ, start, goal) is None


@pytest.mark.parametrize("noise", [False, True])
def test_planner_goal_mode_through_doorways(building, noise):
    pl = Planner(building, C, "goal")
    assert pl.add_goal(7.0, 5.0) == (True, "accepted")
    ok, why = pl.add_goal(3.5, -8.0)
    assert ok and why == "queued"
    rng = np.random.default_rng(1) if noise else None
    pose, steps, coll, _ = run(pl, building, (-8.0, 0.0, 0.0), 3000, rng, lambda p, _: p.goals_reached == 2)
    assert pl.goals_reached == 2, pl.status
    assert coll == 0
    assert math.hypot(pose[0] - 3.5, pose[1] + 8.0) < 0.2
    fwd, ang, _ = pl.step(pose)  # nothing left: zero commands
    assert (fwd, ang) == (0.0, 0.0) and pl.status.startswith("goal reached")


def test_planner_rejects_and_reports(building):
    pl = Planner(building, C, "goal")
    ok, why = pl.add_goal(12.0, 0.0)
    assert not ok and "off the map" in why
    ok, why = pl.add_goal(-9.5, 0.0)  # on the outer wall
    assert not ok and "obstacle" in why
    flood = [pl.add_goal(3.0, -7.0) for _ in range(MAX_QUEUED_GOALS + 5)]  # a bounded queue
    assert all(ok for ok, _ in flood[:MAX_QUEUED_GOALS]) and len(pl.queue) == MAX_QUEUED_GOALS
    assert flood[-1] == (False, f"{MAX_QUEUED_GOALS} goals are queued already")
    pl.queue.clear()
    # A goal in a closed-off pocket: accepted (free) but unreachable -> zero commands and a reason.
    g = OccupancyGrid(building.raw.copy(), building.inflated.copy(), building.bound)
    r, c = g.world_to_cell(7.0, 5.0)
    g.inflated[r - 3:r + 4, c - 3:c + 4] = True
    g.inflated[r, c] = False
    pl = Planner(g, C, "goal")
    assert pl.add_goal(*g.cell_to_world(r, c))[0]
    fwd, ang, _ = pl.step(np.array([-8.0, 0.0, 0.0]))
    assert (fwd, ang) == (0.0, 0.0) and "unreachable" in pl.status and pl.goal is None


def test_planner_starts_from_nearest_free_cell(building):
    pl = Planner(building, C, "goal")
    pl.add_goal(-6.0, 0.0)
    pose = np.array([-9.2, 0.0, 0.0])  # inside the inflated zone of the outer wall
    assert building.is_occupied(pose[0], pose[1], inflated=True)
    pose, _, coll, _ = run(pl, building, pose, 500, stop=lambda p, _: p.goals_reached == 1)
    assert pl.goals_reached == 1 and coll == 0


def test_planner_auto_and_direct(building):
    pl = Planner(building, C, "auto", rng=np.random.default_rng(4))
    assert not pl.add_goal(0.0, 0.0)[0]
    _, _, coll, _ = run(pl, building, (-8.0, 0.0, 0.0), 2500, stop=lambda p, _: p.goals_reached == 3)
    assert pl.goals_reached == 3 and coll == 0
    pd = Planner(None, C, "direct")
    assert pd.add_goal(2.0, -3.0)[0]
    assert not pd.add_goal(0.0, 11.0)[0]
    pose, _, _, _ = run(pd, OccupancyGrid.blank(), (0.0, 0.0, 0.0), 500,
                        stop=lambda p, _: p.goals_reached == 1)
    assert pd.goals_reached == 1 and math.hypot(pose[0] - 2.0, pose[1] + 3.0) < 0.2
    assert len(pd.path) == 0


def test_track_map_and_landmarks():
    grid = OccupancyGrid.from_image(OUR_MAPS / "track.png")
    lms = load_csv(OUR_MAPS / "track_landmarks.csv")
    header = (OUR_MAPS / "track_landmarks.csv").read_text().splitlines()[0]
    x, y, yaw = (float(v) for v in header.split(":")[1].split())
    assert (x, y, yaw) == pytest.approx(maps.TRACK_START)
    assert not grid.is_occupied(x, y, inflated=True)
    pts = lms.xy
    assert np.allclose(pts, maps.track_landmarks(), atol=1e-3)
    assert 30 <= len(pts) <= 40
    assert all(grid.is_occupied(px, py, inflated=True) for px, py in pts)  # never in the driving corridor


def test_local_mode_laps_the_track():
    grid = OccupancyGrid.from_image(OUR_MAPS / "track.png")
    lms = maps.track_landmarks()
    pl = Planner(grid, C, "local", params=PlannerParams())
    state = {"turn": 0.0, "prev": math.atan2(maps.TRACK_START[1], maps.TRACK_START[0])}

    def lapped(_, pose):
        a = math.atan2(pose[1], pose[0])
        state["turn"] += (a - state["prev"] + math.pi) % (2 * math.pi) - math.pi
        state["prev"] = a
        return state["turn"] >= 2 * math.pi

    _, steps, coll, poses = run(pl, grid, maps.TRACK_START, 5000, stop=lapped)
    assert state["turn"] >= 2 * math.pi and steps < 5000
    assert coll == 0
    # The 3 m / +-90 deg sensor always sees a barrel, and at least two almost all along the lap.
    d = poses[:, None, :2] - lms[None]
    rng_ = np.hypot(d[..., 0], d[..., 1])
    bearing = (np.arctan2(-d[..., 1], -d[..., 0]) - poses[:, 2:3] + np.pi) % (2 * np.pi) - np.pi
    seen = ((rng_ <= 3.0) & (np.abs(bearing) <= 1.57)).sum(axis=1)
    assert seen.min() >= 1 and (seen >= 2).mean() >= 0.95
