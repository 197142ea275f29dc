"""One world, N robots (lmsim_zenoh.core.fleet): determinism, robot 0 = today's simulator, the geometry of robot
sightings, the scenario's robot table, and the optional ``robots`` field of sim/meas."""

from __future__ import annotations

import math
from dataclasses import replace

import msgpack
import numpy as np
import pytest

from lmsim_zenoh.core.config import NOISE_PROFILES, ConfigError, NoiseProfile, SimConfig, WorldConfig
from lmsim_zenoh.core.fleet import Fleet, RobotSpec, robot_specs, robot_tours, tour_commands
from lmsim_zenoh.core.motion import Constraints
from lmsim_zenoh.core.sensing import SensorLimits, range_bearing, range_bearing_many
from lmsim_zenoh.core.simulator import Simulator
from lmsim_zenoh.core.tour import Tour, TourConfig
from lmsim_zenoh.wire import protocol as P

STEPS = 300


def _run(fleet: Fleet, steps: int = STEPS) -> list[list]:
    tours = robot_tours(fleet, TourConfig(num_iterations=steps), seed=fleet.cfg.seed)
    return [fleet.step(tour_commands(tours)) for _ in range(steps)]


def _same(a, b) -> bool:
    ra, rb = a.result, b.result
    return (np.array_equal(ra.pose, rb.pose) and np.array_equal(ra.ids, rb.ids)
            and np.array_equal(ra.ranges, rb.ranges) and np.array_equal(ra.bearings, rb.bearings)
            and ra.cmd == rb.cmd)


@pytest.mark.parametrize("world", ["random", "demo"])
def test_robot_0_is_todays_simulator(world: str) -> None:
    """Robot 0 of a fleet of one, and of a fleet of four, gives the single-robot simulator's truth and landmark
    readings bit for bit, for the same seed and commands (the map, drawn from the seed, too)."""
    cfg = SimConfig(world=WorldConfig(kind=world), seed=11, init_pose=(1.0, -2.0, 0.3))
    sim = Simulator(cfg)
    tour = Tour(sim.landmarks.xy, np.array(cfg.init_pose), cfg.constraints, TourConfig(num_iterations=STEPS),
                np.random.default_rng(5))
    one, four = Fleet(cfg, 1), Fleet(cfg, 4)
    assert np.array_equal(one.landmarks.xy, sim.landmarks.xy) and np.array_equal(four.landmarks.xy, sim.landmarks.xy)
    seen = 0
    for fwd, ang in tour:
        want = sim.step(fwd, ang)
        for fleet in (one, four):
            got = fleet.step([(fwd, ang)] * len(fleet))[0].result
            assert got.step == want.step and got.t == want.t and got.cmd == want.cmd
            assert np.array_equal(got.pose, want.pose)
            assert np.array_equal(got.ids, want.ids) and np.array_equal(got.ranges, want.ranges)
            assert np.array_equal(got.bearings, want.bearings)
        seen += want.ids.size
    assert seen > 100  # the comparison covered readings, not only poses
    assert one.step([(0.1, 0.0)])[0].robots.shape == (0, 3)  # alone, it sights nobody


def test_same_seed_same_fleet_and_robots_independent_of_fleet_size() -> None:
    cfg = SimConfig(seed=3, noise=NOISE_PROFILES["high"])
    a, b = _run(Fleet(cfg, 5)), _run(Fleet(cfg, 5))
    assert all(_same(x, y) and np.array_equal(x.robots, y.robots) for sa, sb in zip(a, b, strict=True) for x, y in
               zip(sa, sb, strict=True))
    # robot k's truth and landmark readings depend on the seed and k, not on how many robots there are
    three = _run(Fleet(cfg, 3))
    assert all(_same(sa[k], s3[k]) for sa, s3 in zip(a, three, strict=True) for k in range(3))
    # ... and another seed gives other noise
    other = _run(Fleet(replace(cfg, seed=4), 5), 20)
    assert not np.array_equal(other[-1][1].result.pose, a[19][1].result.pose)
    assert sum(r.robots.shape[0] for s in a for r in s) > 50  # the robots did see each other
    # the step's all-pairs geometry is bit for bit each robot's own range_bearing
    fleet = Fleet(cfg, 5)
    tours = robot_tours(fleet, TourConfig(num_iterations=100), seed=3)
    for _ in range(100):
        fleet.step(tour_commands(tours))
    poses = fleet.poses
    R, B = range_bearing_many(poses, poses[:, :2])
    for k in range(5):
        others = [j for j in range(5) if j != k]
        r, b = range_bearing(poses[k], poses[others, :2])
        assert np.array_equal(R[k, others], r) and np.array_equal(B[k, others], b)


def test_robot_sighting_geometry() -> None:
    """Exact range and bearing of the others' centres, inside each robot's own range and field of view
    (strict edges, as for landmarks), with that robot's sensor noise."""
    tiny = NoiseProfile(1e-12, 1e-12, 1e-12, 1e-12)
    specs = [RobotSpec(0, (0.0, 0.0, 0.0), Constraints(), tiny, SensorLimits(3.0, -1.57, 1.57)),
             RobotSpec(1, (2.0, 0.0, math.pi), Constraints(), tiny, SensorLimits(3.0, -1.57, 1.57)),
             RobotSpec(2, (0.0, 2.0, 0.0), Constraints(), tiny, SensorLimits(3.0, -1.57, 1.57)),
             RobotSpec(3, (0.0, -1.0, 0.0), Constraints(), tiny, SensorLimits(0.5, -math.pi, math.pi))]
    out = Fleet(SimConfig(world=WorldConfig(kind="demo")), specs).step([(0.0, 0.0)] * 4)  # stops: nobody moves
    got = {k: {int(i): (r, b) for i, r, b in s.robots.tolist()} for k, s in enumerate(out)}
    # robot 0 sees robot 1 ahead at 2 m; robot 2 is at +pi/2, outside the open (-1.57, 1.57); robot 3 at -pi/2 too
    assert set(got[0]) == {1}
    assert got[0][1] == pytest.approx((2.0, 0.0), abs=1e-9)
    # robot 1 faces robot 0 (ahead, 2 m) and sees robot 2 at 2.83 m, bearing -pi/4 (heading pi); robot 3 at
    # (dx, dy) = (-2, -1): 2.24 m, bearing atan2(-1, -2) - pi wrapped = atan(1/2)
    assert set(got[1]) == {0, 2, 3}
    assert got[1][0] == pytest.approx((2.0, 0.0), abs=1e-9)
    assert got[1][2] == pytest.approx((math.sqrt(8), -math.pi / 4), abs=1e-9)
    assert got[1][3] == pytest.approx((math.sqrt(5), math.atan(0.5)), abs=1e-9)
    assert got[2] == {1: pytest.approx((math.sqrt(8), -math.pi / 4), abs=1e-9)}
    assert got[3] == {}  # everyone is beyond its 0.5 m range, though its field of view is all around
    # the noise is the sighting robot's own sensor noise: about sigma_range over many draws
    noisy = Fleet(SimConfig(world=WorldConfig(kind="demo"), noise=NoiseProfile(0.01, 0.001, 0.2, 0.05)),
                  [{"init_pose": [0, 0, 0]}, {"init_pose": [2, 0, 0]}])
    r = np.array([noisy.step([(0.0, 0.0)] * 2)[0].robots[0, 1] for _ in range(2000)])
    assert abs(r.std() - 0.2) < 0.02 and abs(r.mean() - 2.0) < 0.02
    assert noisy.sighting_count == [2000, 0]  # robot 1 looks away from robot 0


def test_robot_table() -> None:
    cfg = SimConfig(init_pose=(1.0, 2.0, math.pi / 2))
    count = robot_specs(cfg, 3)
    assert np.allclose([s.init_pose for s in count], [(1.0, 2.0, math.pi / 2), (0.0, 2.0, math.pi / 2),
                                                      (-1.0, 2.0, math.pi / 2)])  # side by side, to the left
    rows = robot_specs(cfg, [{}, {"init_pose": [3, 4, 0.5], "noise": "high", "sensor": {"range_max": 5},
                                  "constraints": {"d_max": 0.2}}, {"noise": {"sigma_range": 0.3}}])
    assert rows[0] == RobotSpec(0, cfg.init_pose, cfg.constraints, cfg.noise, cfg.sensor)
    assert rows[1].init_pose == (3.0, 4.0, 0.5) and rows[1].noise == NOISE_PROFILES["high"]
    assert rows[1].sensor.range_max == 5.0 and rows[1].sensor.fov_min == cfg.sensor.fov_min
    assert rows[1].constraints.d_max == 0.2
    assert rows[2].noise == replace(cfg.noise, sigma_range=0.3)
    toured = robot_specs(cfg, [{}, {"tour": {"num_iterations": 7, "visitation_threshold": 1}}])
    assert toured[0].tour is None and toured[1].tour == TourConfig(0.2, 1.0, 7)
    tours = robot_tours(Fleet(cfg, toured), TourConfig(num_iterations=3), seed=0)
    assert [len(list(t)) for t in tours] == [3, 7]  # a robot's own tour settings replace the fleet's
    for bad, says in [(0, "count"), (True, "count or a list"), ([{"colour": 1}], r"robots\[0\]: unknown key"),
                      ([{}, {"init_pose": [0, 0]}], r"robots\[1\]: init_pose"), ([{"noise": "loud"}], "unknown noise"),
                      ([{"sensor": {"range_max": -1}}], r"robots\[0\]\.sensor: range_max"),
                      ([{"noise": {"sigma_fwd": "x"}}], "must be numbers"), (["x"], "expected a table"),
                      ([{"tour": {"num_iterations": -1}}], "num_iterations"),
                      ([{"tour": {"speed": 1}}], "tour: unknown"),
                      ([{"tour": {"landmark_noise": "a"}}], "landmark_noise")]:
        with pytest.raises(ConfigError, match=says):
            robot_specs(cfg, bad)
    with pytest.raises(ValueError, match="one command per robot"):
        Fleet(cfg, 2).step([(0.1, 0.0)])
    with pytest.raises(ValueError, match="ids 0, 1"):
        Fleet(cfg, [replace(count[1], id=1)])


def test_meas_robots_field() -> None:
    """Without robot sightings sim/meas is byte for byte today's payload; with them it round-trips; a bad
    ``robots`` field is a DecodeError (a node drops the payload)."""
    m = P.Meas(3, 0.15, (0.1, 0.0), np.array([1, 4]), np.array([1.0, 2.0]), np.array([0.1, -0.2]), "ab12")
    today = msgpack.packb({"v": 1, "step": 3, "t": 0.15, "cmd": [0.1, 0.0], "ids": [1, 4], "ranges": [1.0, 2.0],
                           "bearings": [0.1, -0.2], "run": "ab12"}, use_bin_type=True)
    assert P.encode(m) == today
    assert P.decode(P.MEAS, today).robots is None
    rows = np.array([[2.0, 1.5, 0.25], [7.0, 0.0, -3.0]])
    back = P.decode(P.MEAS, P.encode(replace(m, robots=rows)))
    assert np.array_equal(back.robots, rows) and np.array_equal(back.ids, m.ids)
    assert P.decode(P.MEAS, P.encode(replace(m, robots=np.zeros((0, 3))))).robots.shape == (0, 3)
    base = m.to_wire()
    for bad in [[[1.0, 1.0, 0.0]], [[-1, 1.0, 0.0]], [[1, -0.5, 0.0]], [[1, 1.0, float("nan")]], [[1, 1.0]],
                [[True, 1.0, 0.0]], "robots", [[1, "a", 0.0]], [[2**53, 1.0, 0.0]]]:
        with pytest.raises(P.DecodeError, match="robots"):
            P.decode(P.MEAS, msgpack.packb({**base, "robots": bad}, use_bin_type=True))
