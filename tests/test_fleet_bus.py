"""A fleet on the bus (issue 29): the per-robot key table, the --robot mapping of any node, the fleet sim, and a
fleet of robots whose tours and filters are separate processes giving what the same fleet gives in-process."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest
from conftest import ROOT, wait_for
from test_nodes import Capture

from lmsim_zenoh.core.config import NOISE_PROFILES
from lmsim_zenoh.core.options import UsageError, from_table
from lmsim_zenoh.runtime.keys import check_key
from lmsim_zenoh.runtime.node import LocalBus, LogicBase, Port, RobotLogic, robot_ports
from lmsim_zenoh.runtime.registry import definition
from lmsim_zenoh.wire import protocol as P

SEED, STEPS = 3, 500


def test_the_key_table_puts_a_robots_own_keys_under_its_prefix_and_shares_the_world():
    assert P.robot_key(P.MEAS, 0) == P.MEAS  # robot 0: today's keys
    assert P.robot_key(P.MEAS, 3) == "robot/3/sim/meas"
    assert P.robot_key("filter/state/ekf", 2) == "robot/2/filter/state/ekf"
    assert P.robot_key(P.TRUTH_INIT, 2) == "robot/2/sim/truth/init"  # the robot's start pose, noise and sensor
    for shared in (P.TRUTH_LANDMARKS, P.GRID, f"{P.NODES}/sim/h/1"):
        assert P.robot_key(shared, 5) == shared
    assert P.split_robot("robot/3/sim/meas") == (3, P.MEAS)
    assert P.split_robot(P.MEAS) == (0, P.MEAS)
    for odd in ("robot/0/sim/meas", "robot/03/sim/meas", "robot/x/sim/meas", "robot/3/sim/grid", "robot/9999/sim/meas"):
        assert P.split_robot(odd) == (0, odd)  # not a robot's key: no codec either
        with pytest.raises(KeyError):
            P.key_spec(odd)
    assert P.is_latched("robot/2/sim/truth/init") and P.history_of("robot/2/sim/meas") == "full"
    assert P.stored("robot/2/filter/state/ekf") and P.history_of("robot/2/filter/state/*") == "last"


def test_a_robots_filter_state_names_its_key_as_a_single_robots_does():
    s = P.FilterState(step=1, t=0.1, pose=np.zeros(3), pose_cov=np.eye(3), ids=np.zeros(0, dtype=np.int64),
                      landmarks=np.zeros((0, 2)), landmark_cov=np.zeros((0, 2, 2)), filter="ekf")
    payload = P.encode(s)
    assert P.decode("robot/4/filter/state/ekf", payload).filter == "ekf"
    with pytest.raises(P.DecodeError):
        P.decode("robot/4/filter/state/naive", payload)  # forged: another filter's key


def test_echo_and_hz_accept_a_robots_keys():
    for key in ("robot/3/sim/meas", "robot/3/filter/state/ekf_slam", "robot/*/sim/truth/pose", "robot/12/plan/path"):
        check_key(key, any_key=False)
    with pytest.raises(UsageError, match="robot/\\*/sim/meas"):
        check_key("robot/3/sim/mesa", any_key=False)


class _Echo(LogicBase):
    """Answers every input with a command and a history fetch of sim/meas, as a tour and a filter do."""

    def __init__(self) -> None:
        self.seen: list[str] = []

    def start(self, ctx, now):
        super().start(ctx, now)
        self.matched = ctx.matched(P.CMD)
        return [(P.CMD, P.Cmd(0.1, 0.0, 1))]

    def handle(self, key, msg, now):
        self.seen.append(key)
        return [(P.CMD, msg), (P.FETCH, P.Fetch(P.MEAS, 1, 2))]

    def on_fetched(self, key, fetched, now):
        self.seen.append(f"fetched {key}")
        return []


def test_robot_logic_maps_inputs_outputs_and_fetches_and_leaves_the_shared_keys():
    class Ctx:
        log = None
        asked: list[str] = []

        def matched(self, key):
            self.asked.append(key)
            return True

    inner = _Echo()
    rl = RobotLogic(inner, 2)
    assert rl.start(Ctx(), 0.0)[0][0] == "robot/2/sim/cmd" and Ctx.asked == ["robot/2/sim/cmd"]
    out = rl.handle("robot/2/sim/meas", "m", 0.0)
    assert out[0] == ("robot/2/sim/cmd", "m") and out[1][1].key == "robot/2/sim/meas"
    assert rl.handle(P.TRUTH_LANDMARKS, "lm", 0.0)[0][0] == "robot/2/sim/cmd"
    rl.on_fetched("robot/2/sim/meas", P.Fetched(1, 2, 0), 0.0)
    assert inner.seen == [P.MEAS, P.TRUTH_LANDMARKS, f"fetched {P.MEAS}"]
    ports = robot_ports((Port(P.MEAS), Port(P.TRUTH_LANDMARKS), Port("filter/state/*", observe=True)), 2)
    assert [p.key for p in ports] == ["robot/2/sim/meas", P.TRUTH_LANDMARKS, "robot/2/filter/state/*"]
    assert ports[2].observe


def _node(cmd: str, table: dict):
    d = definition(cmd)
    return d, from_table(d.options_type(table), table)


def _states_inproc(robots: int | None, steps: int = STEPS) -> dict[int, list[P.FilterState]]:
    """Each robot's ekf_slam states of the fleet (robots None: the single-robot sim) run on a LocalBus."""
    bus = LocalBus()
    n = robots or 1
    states: dict[int, list[P.FilterState]] = {k: [] for k in range(n)}
    keys = {P.robot_key(f"{P.FILTER_STATE}/ekf_slam", k): k for k in range(n)}
    bus.taps.append(lambda key, m: states[keys[key]].append(m) if key in keys else None)
    bus.add_node(*(_node("fleet", {"robots": robots, "seed": SEED}) if robots else _node("sim", {"seed": SEED})))
    for k in range(n):
        bus.add_node(*_node("filter", {"type": "ekf_slam", "robot": k}))
        bus.add_node(*_node("trajectory", {"steps": steps, "fast": True, "seed": SEED, "robot": k}))
    bus.run(until=lambda: all(s and s[-1].step >= steps for s in states.values()))
    assert not bus.failed()
    return states


def _same(a: P.FilterState, b: P.FilterState) -> bool:
    return (a.step == b.step and a.pose.tobytes() == b.pose.tobytes() and a.pose_cov.tobytes() == b.pose_cov.tobytes()
            and np.array_equal(a.ids, b.ids) and a.landmarks.tobytes() == b.landmarks.tobytes()
            and a.landmark_cov.tobytes() == b.landmark_cov.tobytes())


def test_robot_0_of_a_fleet_is_todays_single_robot_and_the_others_drive_their_own_tours():
    single = _states_inproc(None, 200)[0]
    fleet = _states_inproc(3, 200)
    assert len(single) == len(fleet[0]) == 201
    assert all(_same(a, b) for a, b in zip(single, fleet[0], strict=True))
    # each robot from its own start on its own tour (its own stream of the seed): no two estimates alike
    tracks = [np.array([s.pose for s in fleet[k]]) for k in range(3)]
    assert all(np.abs(tracks[i] - tracks[j]).max() > 0.5 for i in range(3) for j in range(i))


def test_a_bad_robot_id_is_one_line_and_exit_status_2():
    for args in (["filter", "--robot", "-1"], ["trajectory", "--robot", "5000"], ["fleet", "--robots", "0"]):
        r = subprocess.run([sys.executable, "-m", "lmsim_zenoh", *args], capture_output=True, text=True, timeout=60,
                           cwd=ROOT)
        assert r.returncode == 2, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_a_fleet_over_the_bus_equals_the_fleet_in_process_and_a_late_robot_filter_catches_up(procs, router, zsession):
    """Three robots: the fleet sim, and per robot its tour and its filter, each a process of its own, 500 steps
    --fast with each tour paced by its robot's filter (--follow, --lead). Every robot's states are bit for bit the
    in-process fleet's; a filter of robot 2 started after the run catches up from robot 2's history alone."""
    n = 3
    cap = Capture(zsession, "**/filter/state/*")
    want = _states_inproc(n)
    sim = procs.start("fleet", "--connect", router, "--robots", str(n), "--seed", str(SEED), name="fleet")
    filters = [procs.start("filter", "--connect", router, "--type", "ekf_slam", "--robot", str(k), name=f"filter{k}")
               for k in range(n)]
    keys = [P.robot_key(f"{P.FILTER_STATE}/ekf_slam", k) for k in range(n)]
    for k in range(n):
        wait_for(lambda k=k: cap.steps(keys[k]), 60, f"robot {k}'s filter to start")
    tours = [procs.start("trajectory", "--connect", router, "--robot", str(k), "--steps", str(STEPS), "--fast",
                         "--seed", str(SEED), "--follow", "ekf_slam", "--lead", "20", name=f"tour{k}")
             for k in range(n)]
    for t in tours:
        assert t.wait(300) == 0, procs.log(t)
    for k in range(n):
        wait_for(lambda k=k: STEPS in cap.steps(keys[k]), 120, f"robot {k}'s filter to reach step {STEPS}")
    for k in range(n):
        got = {s.step: s for s in (P.decode(keys[k], p) for p in cap.by_key(keys[k]))}
        assert sorted(got) == list(range(STEPS + 1)), k
        assert all(_same(got[s.step], s) for s in want[k]), f"robot {k} differs from the in-process fleet"
    late_key = P.robot_key(f"{P.FILTER_STATE}/late", 2)
    late = procs.start("filter", "--connect", router, "--type", "ekf_slam", "--name", "late", "--robot", "2",
                       name="late")
    wait_for(lambda: STEPS in cap.steps(late_key), 120, "robot 2's late filter to catch up")
    got = {s.step: s for s in (P.decode(late_key, p) for p in cap.by_key(late_key))}
    assert all(_same(got[s.step], s) for s in want[2] if s.step in got) and STEPS in got
    for p in (late, *filters, sim):
        assert procs.stop(p) == 0, procs.log(p)
    log = procs.log(late)
    assert "initialised at pose [0.0, 2.0, 0.0]" in log and f"processed {STEPS} steps" in log  # robot 2's start
    assert "3 robots" in procs.log(sim)
    cap.close()


def test_kill_9_of_one_robots_filter_holds_the_others_no_longer_than_its_tours_lead(procs, router, zsession):
    """Robot 1's filter gets kill -9 at its step 300. Its tour stops following it (FOLLOW_S), so the world goes on:
    robot 0's filter passes step 300 + lead + window while robot 1's is dead. Restarted, it catches up on robot 1's
    keys, and every robot's states are bit for bit the uninterrupted in-process fleet's."""
    n, steps, kill_step, lead = 3, 1200, 300, 50
    want = _states_inproc(n, steps)
    keys = [P.robot_key(f"{P.FILTER_STATE}/ekf_slam", k) for k in range(n)]
    cap = Capture(zsession, "**/filter/state/*")
    sim = procs.start("fleet", "--connect", router, "--robots", str(n), "--seed", str(SEED), name="fleet")
    filters = [procs.start("filter", "--connect", router, "--type", "ekf_slam", "--robot", str(k), name=f"filter{k}")
               for k in range(n)]
    for k in range(n):
        wait_for(lambda k=k: cap.steps(keys[k]), 60, f"robot {k}'s filter to start")
    fired = threading.Event()

    def kill_at(sample) -> None:
        if not fired.is_set() and P.decode(keys[1], sample.payload.to_bytes()).step >= kill_step:
            fired.set()
            os.killpg(filters[1].pid, signal.SIGKILL)

    watch = zsession.declare_subscriber(keys[1], kill_at)
    tours = [procs.start("trajectory", "--connect", router, "--robot", str(k), "--steps", str(steps), "--fast",
                         "--seed", str(SEED), "--follow", "ekf_slam", "--lead", str(lead), name=f"tour{k}")
             for k in range(n)]
    wait_for(fired.is_set, 120, "robot 1's filter to reach the kill step")
    assert filters[1].wait(30) == -signal.SIGKILL
    watch.undeclare()
    # On a loaded machine the callback that kills may run well after the filter passed kill_step: measure from
    # where it really died (its states still in flight arrive within the margin)
    dead_at = max(cap.steps(keys[1]))
    passed = dead_at + lead + 8 + 50  # beyond anything robot 1's dead filter could allow through its tour's lead
    wait_for(lambda: max(cap.steps(keys[0])) >= passed, 120, "robot 0 to go on while robot 1's filter is dead")
    assert max(cap.steps(keys[1])) < passed  # (robot 1's filter was dead meanwhile)
    again = procs.start("filter", "--connect", router, "--type", "ekf_slam", "--robot", "1", name="filter1-again")
    for t in tours:
        assert t.wait(300) == 0, procs.log(t)
    for k in range(n):
        wait_for(lambda k=k: steps in cap.steps(keys[k]), 180, f"robot {k}'s filter to reach step {steps}")
    for k in range(n):
        got: dict[int, list[P.FilterState]] = {}
        for p in cap.by_key(keys[k]):
            s = P.decode(keys[k], p)
            got.setdefault(s.step, []).append(s)
        assert sorted(got) == list(range(steps + 1)), k
        assert all(_same(g, w) for w in want[k] for g in got[w.step]), f"robot {k} differs from the in-process fleet"
        if k == 1:  # the restarted filter went through the whole run again, from robot 1's history
            assert len(got[1]) == 2 and len(got[steps]) == 1
    for p in (again, filters[0], filters[2], sim):
        assert procs.stop(p) == 0, procs.log(p)
    cap.close()


def test_the_scenarios_robot_table_gives_each_robot_its_start_noise_and_sensor(tmp_path):
    scenario = tmp_path / "fleet.toml"
    scenario.write_text('[[robots]]\n[[robots]]\ninit_pose = [2.0, -3.0, 0.5]\nnoise = "high"\n'
                        '[[robots]]\nsensor = { range_max = 4.0 }\n')
    bus = LocalBus()
    seen: dict[str, object] = {}
    bus.taps.append(lambda key, m: seen.setdefault(key, m))
    bus.add_node(*_node("fleet", {"scenario": str(scenario), "seed": SEED}))
    bus.add_node(*_node("filter", {"type": "ekf_loc", "robot": 1}))
    bus.add_node(*_node("trajectory", {"steps": 5, "fast": True, "robot": 1}))
    bus.add_node(*_node("trajectory", {"steps": 5, "fast": True, "robot": 0}))
    bus.add_node(*_node("trajectory", {"steps": 5, "fast": True, "robot": 2}))
    bus.run(until=lambda: "robot/1/filter/state/ekf_loc" in seen and P.robot_key(P.MEAS, 2) in seen)
    init1, init2 = seen["robot/1/sim/truth/init"], seen["robot/2/sim/truth/init"]
    assert init1.pose.tolist() == [2.0, -3.0, 0.5] and init1.noise.sigma_range == NOISE_PROFILES["high"].sigma_range
    assert init2.sensor.range_max == 4.0 and seen[P.TRUTH_INIT].pose.tolist() != [2.0, -3.0, 0.5]
    assert seen["robot/1/filter/state/ekf_loc"].pose.tolist() == [2.0, -3.0, 0.5]  # its filter starts there
    assert "robot/3/sim/truth/init" not in seen  # three robots, as the table says
    bad = tmp_path / "bad.toml"
    bad.write_text('[[robots]]\n[[robots]]\ninit_pose = "here"\n')
    r = subprocess.run([sys.executable, "-m", "lmsim_zenoh", "fleet", "--scenario", str(bad)], capture_output=True,
                       text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2 and "robots[1]: init_pose" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_a_fleet_composed_in_one_process_equals_the_fleet_in_process(procs, router, zsession):
    """The fleet sim, two robots' filters and tours in one `lmsim compose` process (direct calls between them,
    every key still on the bus): each robot's states as the bus sees them are the in-process fleet's, and the
    nodes keep apart by their robot names."""
    n, steps = 2, 300
    want = _states_inproc(n, steps)
    cap = Capture(zsession, "**/filter/state/*")
    words = [f"fleet --robots {n} --seed {SEED}"]
    for k in range(n):
        words += [f"filter --type ekf_slam --robot {k}",
                  f"trajectory --robot {k} --steps {steps} --fast --seed {SEED} --follow ekf_slam"]
    p = procs.start("compose", *words, "--connect", router, name="compose")
    keys = [P.robot_key(f"{P.FILTER_STATE}/ekf_slam", k) for k in range(n)]
    for k in range(n):
        wait_for(lambda k=k: steps in cap.steps(keys[k]), 120, f"robot {k}'s filter to reach step {steps}")
    for k in range(n):
        got = {s.step: s for s in (P.decode(keys[k], b) for b in cap.by_key(keys[k]))}
        assert sorted(got) == list(range(steps + 1)) and all(_same(got[w.step], w) for w in want[k]), k
    assert procs.stop(p) == 0, procs.log(p)
    assert "robot1.trajectory: sent 300/300 commands" in procs.log(p)
    cap.close()
