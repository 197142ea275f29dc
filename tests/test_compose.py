"""Composed nodes: the built-in closed-loop launch files run sim, filter and planner in one process
(``process = "loop"``), and the filter and the planner alone can share one with the sim apart. Every key
is still on the bus, nothing is delivered twice, and the closed loop's TUM files are bit-identical to
separate processes and to the same logics on LocalBus."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from collections import Counter
from pathlib import Path

import msgpack
import pytest
from conftest import wait_for
from test_faults import Demo, kill_at, separate_launch

from lmsim_zenoh.core.options import from_table
from lmsim_zenoh.runtime.node import LocalBus
from lmsim_zenoh.runtime.registry import definition
from lmsim_zenoh.runtime.trace import read_traces
from lmsim_zenoh.tools.scoring import Recorder

STEPS, SEED = 400, 2
STATE = "filter/state/ekf_slam"
MEAS, CMD = "sim/meas", "sim/cmd"


def demo(tmp: Path, out: str, config: str, *extra: str, env: dict | None = None, steps: int = STEPS) -> Path:
    r = subprocess.run([sys.executable, "-m", "lmsim_zenoh", "demo", "--config", config, "--headless", "--steps",
                        str(steps), "--seed", str(SEED), "--out", str(tmp / out), *extra], capture_output=True,
                       text=True, timeout=180, cwd=tmp, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    return tmp / out


def inproc(tmp: Path, scenario: str, planner: dict) -> Path:
    out = tmp / "inproc"
    bus = LocalBus()
    rec = Recorder(out, STEPS)
    bus.taps.append(rec.on_message)
    for command, table in (("sim", {"seed": SEED, "scenario": scenario}), ("filter", {"type": "ekf_slam"}),
                           ("planner", {"steps": STEPS, "fast": True, "filter": "ekf_slam", **planner})):
        d = definition(command)
        bus.add_node(d, from_table(d.options_type(table), table))
    bus.run()
    assert rec.complete(STEPS, 1)
    rec.write(out, STEPS, SEED)
    return out


def filter_and_planner(tmp: Path, name: str) -> Path:
    """A built-in closed-loop launch file with only the filter and the planner composed."""
    return separate_launch(tmp, name, commands=("sim",))


def on_one_cpu(launch: Path) -> Path:
    """Launch file ``launch`` with the loop's nodes (sim, filter, planner) on one CPU (``cpus``)."""
    cpu = max(os.sched_getaffinity(0))
    lines = []
    for ln in launch.read_text().splitlines():
        lines.append(ln)
        if ln.strip() in ('command = "sim"', 'command = "filter"', 'command = "planner"'):
            lines.append(f"cpus = [{cpu}]")
    out = launch.with_name("one_cpu_" + launch.name)
    out.write_text("\n".join(lines) + "\n")
    return out


def same_tum(a: Path, b: Path) -> None:
    for name in ("truth", "ekf_slam"):
        x, y = (a / f"{name}.tum").read_bytes(), (b / f"{name}.tum").read_bytes()
        assert len(x.splitlines()) == STEPS and x == y, (name, a, b)


@pytest.fixture(scope="module")
def track_separate_and_inproc(tmp_path_factory) -> tuple[Path, Path]:
    """The track run with every node in its own process, and on LocalBus: what each arrangement must equal."""
    tmp = tmp_path_factory.mktemp("track")
    return (demo(tmp, "separate", str(separate_launch(tmp, "track_demo.toml"))),
            inproc(tmp, "scenarios/track.toml", {"plan_mode": "local"}))


@pytest.mark.parametrize("arrangement", ["all-three", "filter-and-planner"])
def test_track_composed_equals_separate_and_inproc_and_delivers_once(tmp_path, arrangement, track_separate_and_inproc):
    traces = tmp_path / "trace"
    launch = "track_demo.toml" if arrangement == "all-three" else str(filter_and_planner(tmp_path, "track_demo.toml"))
    composed = demo(tmp_path, "composed", launch, env={**os.environ, "LMSIM_TRACE": str(traces)})
    separate, in_process = track_separate_and_inproc
    same_tum(composed, separate)
    same_tum(composed, in_process)
    loop = [evs for name, evs in read_traces(traces).items() if name.startswith("loop-")]
    assert len(loop) == 1
    local = [STATE] + ([MEAS, CMD] if arrangement == "all-three" else [])  # handed over by direct calls
    for key in local:
        calls = Counter((k, s) for _, e, k, s in loop[0] if e == "locked" and k == key)
        assert len(calls) >= STEPS and set(calls.values()) == {1}, key  # every message handed over once
        assert not [1 for _, e, k, _ in loop[0] if e == "wake" and k == key], key  # never back from the bus
    demo_trace = [evs for name, evs in read_traces(traces).items() if name.startswith("demo-")][0]
    for key in (STATE, "sim/truth/pose"):  # the recorder (another process) saw every step of its keys on the bus
        seen = {s for _, e, k, s in demo_trace if e == "decoded" and k == key}
        assert set(range(1, STEPS + 1)) <= seen, key


def test_goal_composed_equals_separate(tmp_path):
    goal = ("--goal", "8", "-8", "--after-goals", "run")  # reached at ~306: on to --steps, standing still
    separate = demo(tmp_path, "separate", str(separate_launch(tmp_path, "goal_demo.toml")), *goal)
    same_tum(demo(tmp_path, "composed", "goal_demo.toml", *goal), separate)
    same_tum(demo(tmp_path, "nav", str(filter_and_planner(tmp_path, "goal_demo.toml")), *goal), separate)
    pinned = on_one_cpu(separate_launch(tmp_path, "goal_demo.toml"))
    assert pinned.read_text().count("cpus = [") == 3
    same_tum(demo(tmp_path, "pinned", str(pinned), *goal), separate)  # where a process runs changes nothing


def test_outside_subscriber_sees_every_key_of_the_composed_process(tmp_path):
    d = Demo(tmp_path, "watched", "--config", "track_demo.toml", "--steps",
             str(STEPS), "--seed", str(SEED))
    got: Counter[str] = Counter()
    steps: dict[str, set[int]] = {}
    try:
        from conftest import wait_for

        # Subscribed as soon as the demo's router is up, before its nodes start (the composed loop runs 400
        # steps in a fraction of a second); the first steps may still be missed, every later one must come.
        wait_for(lambda: "router on" in d.text(), 60, "the demo's router")

        import json

        import zenoh
        c = zenoh.Config()
        c.insert_json5("mode", '"client"')
        c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{d.port}"]))
        c.insert_json5("scouting/multicast/enabled", "false")
        with zenoh.open(c) as s:
            def cb(sample) -> None:
                k = str(sample.key_expr)
                got[k] += 1
                steps.setdefault(k, set()).add(msgpack.unpackb(sample.payload.to_bytes())["step"])
            subs = [s.declare_subscriber(k, cb) for k in ("sim/cmd", "sim/meas", STATE, "plan/path")]
            assert d.wait() == 0, d.text()[-3000:]
            for sub in subs:
                sub.undeclare()
    finally:
        d.kill()
    top = {k: max(v) for k, v in steps.items()}
    assert top["sim/cmd"] == STEPS and top[STATE] == STEPS and top["sim/meas"] == STEPS, top
    for k in ("sim/cmd", STATE):  # from the first step seen, every step once
        assert got[k] == len(steps[k]) == top[k] - min(steps[k]) + 1, k
    assert got["plan/path"] >= 1


@pytest.mark.parametrize("arrangement", ["filter-alone", "filter-and-planner", "all-three"])
def test_kill_9_of_the_filter_in_the_closed_loop_changes_nothing(tmp_path, arrangement):
    """The filter that the planner follows is killed mid-run and the supervisor restarts it: alone, it
    replays the run from the history and the loop goes on; composed with the planner, both die, the
    filter's replay reaches the new planner state by state and the planner answers each step again as the
    first one did (the sim drops the commands it already executed); composed with the planner and the sim
    (the built-in track_demo.toml), all three die and the sim resumes from its journal, replaying every
    step to the new filter by direct calls."""
    launch = {"filter-alone": lambda: str(separate_launch(tmp_path, "track_demo.toml")),
              "filter-and-planner": lambda: str(filter_and_planner(tmp_path, "track_demo.toml")),
              "all-three": lambda: "track_demo.toml"}[arrangement]()
    proc = "ekf_slam" if arrangement == "filter-alone" else "loop"
    steps = 4000 if arrangement == "all-three" else 1500  # the one-process loop is fast: room after step 600
    clean = demo(tmp_path, "clean", launch, steps=steps)
    d = kill_at(tmp_path, "killed", proc, STATE, 600, f"started {proc}", "--config", launch,
                "--steps", str(steps), "--seed", str(SEED))
    assert re.search(rf"{proc} failed \(exit -9\); restart 1/", d.text())
    for name in ("truth", "ekf_slam"):
        assert (clean / f"{name}.tum").read_bytes() == (d.out / f"{name}.tum").read_bytes(), name


def test_composed_outputs_leave_the_process_as_they_are_made(tmp_path):
    """The sim and its tour (the built-in ekf_demo.toml) feed each other by direct calls: each measurement
    is put on the bus right after the tour took it, not after the whole tour ran in the process."""
    traces = tmp_path / "trace"
    demo(tmp_path, "world", "ekf_demo.toml", env={**os.environ, "LMSIM_TRACE": str(traces)})
    world = [evs for name, evs in read_traces(traces).items() if name.startswith("world-")]
    assert len(world) == 1
    first = {}
    for t, e, k, s in world[0]:
        first.setdefault((e, k, s), t)
    assert first[("put", "sim/meas", 1)] < first[("local", "sim/meas", STEPS)]
    # Per key the bus order is the order of the outputs.
    puts = [s for _, e, k, s in world[0] if e == "put" and k == "sim/meas"]
    assert puts == sorted(puts) and len(puts) == STEPS


def test_a_fast_tour_composed_with_the_sim_keeps_within_its_lead_of_the_filters(tmp_path):
    """The sim and the tour run far faster than the filters; the tour waits for the slowest filter that keeps
    up (``--lead``), so the sim never piles up more than that ahead of them (a backlog the transport would
    end by closing the link)."""
    traces, lead, steps = tmp_path / "trace", 40, 1500
    demo(tmp_path, "paced", "ekf_demo.toml", "--set", f"trajectory.lead={lead}",
         env={**os.environ, "LMSIM_TRACE": str(traces)}, steps=steps)
    tr = read_traces(traces)
    world = next(evs for name, evs in tr.items() if name.startswith("world-"))
    filters = next(evs for name, evs in tr.items() if name.startswith("filters-"))
    states = sorted((t, s) for t, e, k, s in filters if e == "put" and k == STATE)
    meas = sorted((t, s) for t, e, k, s in world if e == "put" and k == "sim/meas")
    assert len(meas) == steps and states[-1][1] == steps
    i, done, ahead = 0, 0, []
    for t, s in meas:
        while i < len(states) and states[i][0] <= t:
            done = max(done, states[i][1])
            i += 1
        ahead.append(s - done)
    # A filter that comes after the first commands (its sim/truth/init can come late) is paced from where it
    # is and the gap closes; from the first time it is within the lead, the tour keeps it there, with some
    # slack: it learns of the filters' progress with a delay (observed every few outputs).
    paced = ahead[next(i for i, a in enumerate(ahead) if a <= lead and i > 0 and ahead[i - 1] > lead) if
                  max(ahead) > lead + 100 else 0:]
    assert len(paced) > steps // 2 and max(paced) <= lead + 100, (max(ahead), len(paced))


def test_a_trace_is_written_even_when_the_session_close_hangs(tmp_path):
    """The trace files are written before the session closes: a close that hangs past the process's stop
    deadline (see docs/security.md) would otherwise lose the process's trace."""
    import threading

    from lmsim_zenoh.runtime.bus import Bus, BusConfig
    from lmsim_zenoh.runtime.trace import Tracer

    release = threading.Event()

    class HangingSession:
        def close(self) -> None:
            release.wait(30)

    bus = Bus(BusConfig(), "n")
    bus.trace = Tracer(tmp_path, "n")
    bus.trace.mark("put", "sim/cmd", 7)
    bus._session = HangingSession()
    t = threading.Thread(target=bus.close, daemon=True)
    t.start()
    try:
        wait_for(lambda: any(read_traces(tmp_path).values()), 10, "the trace while close() still hangs")
        assert [e[1:] for e in next(iter(read_traces(tmp_path).values()))] == [("put", "sim/cmd", 7)]
    finally:
        release.set()
        t.join(10)


@pytest.mark.parametrize("launch,goals", [("track_demo.toml", ()),
                                          ("goal_demo.toml", ("--goal", "-4", "0", "--goal", "8", "-8"))],
                         ids=["track", "goal"])
def test_kill_9_of_the_planner_alone_changes_nothing(tmp_path, launch, goals):
    """The planner in its own process is killed mid-run (in goal_demo, past both its goals: reached at steps
    ~56 and ~313) and the supervisor restarts it: it replays its journal and sends the next command as the
    first one would have. Before the journal, the new planner drove to both goals again."""
    sep = separate_launch(tmp_path, launch)
    assert 'command = "planner"\nrestart = "on-failure"' in sep.read_text()
    steps = 1500
    goals = (*goals, "--after-goals", "run")  # past both goals: the run goes on to --steps
    clean = demo(tmp_path, "clean", str(sep), *goals, steps=steps)
    d = kill_at(tmp_path, "killed", "planner", STATE, 600, "started planner", "--config", str(sep),
                "--steps", str(steps), "--seed", str(SEED), *goals)
    assert re.search(r"planner failed \(exit -9\); restart 1/", d.text())
    resumed = re.search(r"planner: resuming from .*: \d+ goals and (\d+) steps replayed", d.text())
    assert resumed and 600 <= int(resumed.group(1)) < steps, d.text()[-3000:]
    for name in ("truth", "ekf_slam"):
        assert (clean / f"{name}.tum").read_bytes() == (d.out / f"{name}.tum").read_bytes(), name


def test_a_fast_loop_in_one_process_is_listed_and_takes_goals_while_it_runs(tmp_path):
    """goal_demo headless: sim, filter and planner in one process run the whole --fast loop as one chain of
    direct calls. Its nodes are on the bus while it runs (they were declared only once the chain ended: `lmsim
    nodes` did not list them and `lmsim goal` found no planner), and a goal reaches the planner mid-run."""
    d = Demo(tmp_path, "fast", "--config", "goal_demo.toml", "--steps", "1000000", "--seed", str(SEED),
             "--after-goals", "run")  # no --goal: the goals come from `lmsim goal`
    try:
        wait_for(lambda: "idle: waiting for a goal" in d.text(), 60, "the loop to run")
        bus = ["--connect", f"tcp/127.0.0.1:{d.port}"]
        lmsim = lambda *a: subprocess.run([sys.executable, "-m", "lmsim_zenoh", *a, *bus],  # noqa: E731
                                          capture_output=True, text=True, timeout=60, cwd=tmp_path)
        listed = {ln.split()[0] for ln in lmsim("nodes").stdout.splitlines() if ln.strip()}
        assert {"sim", "ekf_slam", "planner"} <= listed, listed
        r = lmsim("goal", "3", "-7")
        assert r.returncode == 0 and "the planner took goal (3.00, -7.00): accepted" in r.stderr, r.stderr
        wait_for(lambda: "goal reached (1 so far)" in d.text(), 60, "the planner to reach the goal")
        step = int(re.search(r"step (\d+): following a \d+-point path to \(3\.00, -7\.00\)", d.text()).group(1))
        assert step > 0  # taken mid-run
        os.kill(d.p.pid, signal.SIGINT)  # the demo stops its nodes: the chain ends at the stop, cleanly
        d.wait(60)
        assert re.search(r"planner: sent \d+ commands; goals reached 1", d.text()), d.text()[-2000:]
    finally:
        d.kill()
