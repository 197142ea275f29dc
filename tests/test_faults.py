"""Faults on one machine, each against an uninterrupted run of the same seed: kill -9 of the filter, of
the sim and of the router mid-run, a filter restarted past the end of the history, kill -9 of the
supervisor itself."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import msgpack
import pytest
from conftest import free_port, raw_session, wait_for

from lmsim_zenoh.core.config import resolve_path

STEPS = 4000


class Demo:
    """``lmsim demo --headless`` on a fixed loopback port, with the PIDs of the nodes it starts."""

    def __init__(self, tmp: Path, name: str, *args: str) -> None:
        self.port = free_port()
        self.out = tmp / name
        self.log: list[str] = []
        self.pids: dict[str, int] = {}
        self.p = subprocess.Popen([sys.executable, "-m", "lmsim_zenoh", "demo", "--headless", "--out", str(self.out),
                                   "--listen", f"tcp/127.0.0.1:{self.port}", *args],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
                                  text=True, cwd=tmp, start_new_session=True)
        self._t = threading.Thread(target=self._pump, daemon=True)
        self._t.start()

    def _pump(self) -> None:
        for line in self.p.stderr:
            self.log.append(line)
            m = re.search(r"started (\S+) \(pid (\d+)\)", line)
            if m:
                self.pids[m.group(1)] = int(m.group(2))

    def text(self) -> str:
        return "".join(self.log)

    def wait(self, timeout: float = 240) -> int:
        rc = self.p.wait(timeout)
        self._t.join(5)
        return rc

    def summary(self) -> dict:
        return json.loads((self.out / "summary.json").read_text())

    def kill(self) -> None:
        if self.p.poll() is None:
            os.killpg(self.p.pid, signal.SIGKILL)
            self.p.wait(10)


class StepWatch:
    """A raw client session on the demo's router that calls ``at_step`` once a key reaches a step."""

    def __init__(self, endpoint: str, key: str, step: int, at_step) -> None:

        self.session = raw_session(endpoint)
        self.fired = threading.Event()

        def cb(sample) -> None:
            if not self.fired.is_set() and msgpack.unpackb(sample.payload.to_bytes())["step"] >= step:
                self.fired.set()
                at_step()

        self.sub = self.session.declare_subscriber(key, cb)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    """The uninterrupted run every fault is compared with."""
    tmp = tmp_path_factory.mktemp("clean")
    d = Demo(tmp, "clean", "--steps", str(STEPS), "--seed", "3")
    assert d.wait() == 0, d.text()[-3000:]
    return d.out


def kill_at(tmp: Path, name: str, node: str, key: str, step: int, started: str, *args: str) -> Demo:
    """A headless demo (``args``) whose ``node`` gets kill -9 once ``key`` reaches ``step`` (after the demo
    logged ``started``); returns it after it ended with exit status 0."""
    d = Demo(tmp, name, *args)
    try:
        wait_for(lambda: started in d.text(), 60, f"the demo to log {started!r}")
        w = StepWatch(f"tcp/127.0.0.1:{d.port}", key, step, lambda: os.kill(d.pids[node], signal.SIGKILL))
        try:
            assert d.wait() == 0, d.text()[-3000:]
            assert w.fired.is_set()
        finally:
            w.close()
    finally:
        d.kill()
    return d


def process_of(node: str, launch: str = "ekf_demo.toml") -> str:
    """The OS process a node of a launch file runs in: its own, or the composed process it is part of."""
    nodes = tomllib.loads(resolve_path(launch).read_text())["node"]
    return next(nd.get("process") or nd["name"] for nd in nodes if nd["name"] == node)


def separate_launch(tmp: Path, name: str = "ekf_demo.toml", commands: tuple[str, ...] | None = None) -> Path:
    """A built-in launch file with every node in its own process (its ``process`` lines dropped), or only the
    nodes running one of ``commands`` (``("sim",)``: the closed loop's filter and planner stay composed)."""
    blocks = resolve_path(name).read_text().split("[[node]]")
    keep = [b if commands is not None and not any(f'command = "{c}"' in b for c in commands) else
            "\n".join(ln for ln in b.splitlines() if not ln.startswith("process")) + "\n" for b in blocks]
    out = tmp / f"separate_{'_'.join(commands or ())}{name}"
    out.write_text("[[node]]".join(keep))
    return out


def _kill_at(tmp: Path, node: str, step: int, launch: str = "ekf_demo.toml", *args: str) -> Demo:
    # The sim is killed at its own step (the filters may lag far behind it: killed at theirs, the sim could
    # be done already and the run end before its restart says anything). The watch starts once the tour's
    # process has started (before that no step is taken).
    key = "sim/truth/pose" if node == process_of("sim", launch) else "filter/state/ekf_slam"
    return kill_at(tmp, f"kill-{node}", node, key, step, f"started {process_of('trajectory', launch)}",
                   "--config", launch, "--steps", str(STEPS), "--seed", "3", *args)


def _same_tum(a: Path, b: Path) -> None:
    for name in ("truth", "ekf_slam", "naive"):
        x, y = (a / f"{name}.tum").read_bytes(), (b / f"{name}.tum").read_bytes()
        assert len(x.splitlines()) == STEPS and x == y, name


@pytest.mark.parametrize("node,alone", [("filters", False), ("sim", False), ("sim", True)],
                         ids=["filters", "sim-and-trajectory", "sim-alone"])
def test_kill_9_of_a_node_mid_run_ends_bit_identical(tmp_path, clean, node, alone):
    """``sim-and-trajectory``: the default demo runs the tour in the sim's process, so both die and both
    restart (the sim replays its journal, the tour resumes at the sim's step); ``sim-alone``: the same
    launch file with every node in its own process, the trajectory re-sends what the dead sim lost."""
    launch = str(separate_launch(tmp_path)) if alone else "ekf_demo.toml"
    proc = process_of(node, launch)
    d = _kill_at(tmp_path, proc, 1200, launch)
    assert f"{proc} failed (exit -9); restart 1/" in d.text(), d.text()[-4000:]
    _same_tum(clean, d.out)
    s = d.summary()
    assert s["nodes"][proc]["restarts"] == 1
    for name in ("ekf_slam", "naive"):
        f = s["filters"][name]
        assert f["steps"] == STEPS and f["missing_steps"] == 0 and not f["lost"], f
    if node == "sim":
        assert "resuming run" in d.text() and "replaying" in d.text()


def test_a_filter_restarted_past_the_history_marks_itself_lost(tmp_path):
    launch = tmp_path / "short_history.toml"
    launch.write_text('scenario = "scenarios/default.toml"\n'
                      '[[node]]\nname = "sim"\ncommand = "sim"\noptions = { history = 300 }\n'
                      '[[node]]\nname = "filters"\ncommand = "filter"\nargs = ["--type", "ekf_slam,naive"]\n'
                      'restart = "on-failure"\n'
                      '[[node]]\nname = "trajectory"\ncommand = "trajectory"\nwait_for = ["sim", "filters"]\n')
    # --best-effort: the steps the filter skipped are missing for good, which is otherwise exit status 3.
    d = _kill_at(tmp_path, "filters", 1500, str(launch), "--best-effort")
    assert "incomplete outputs: ekf_slam misses" in d.text(), d.text()[-3000:]
    s = d.summary()
    assert s["nodes"]["filters"]["restarts"] == 1
    for name in ("ekf_slam", "naive"):
        f = s["filters"][name]
        assert f["lost"] and f["lost_from_step"] > 1500 and f["lost_steps"] > 0, f
        assert f["missing_steps"] > 0 and f["steps"] + f["missing_steps"] == STEPS, f


def test_kill_9_of_the_demo_leaves_no_process(tmp_path):
    d = Demo(tmp_path, "orphans", "--steps", "200000", "--seed", "1")
    try:
        procs = {process_of(n) for n in ("sim", "filters", "trajectory")}
        wait_for(lambda: procs <= set(d.pids), 60, "the nodes to start")
        children = dict(d.pids)
        os.kill(d.p.pid, signal.SIGKILL)
        end = time.monotonic() + 5.0
        alive = set(children)
        while alive and time.monotonic() < end:
            alive = {n for n in alive if _alive(children[n])}
            time.sleep(0.05)
        assert not alive, f"left running: {alive}"
    finally:
        d.kill()
        for pid in d.pids.values():
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is gone for our purpose
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def _client_pipeline(procs, ep: str, steps: int, kill_router_at: int | None, router_down_s: float = 5.0):
    """Router, sim, filter and trajectory, all clients of one standalone router; optionally kill -9 the
    router when the filter reaches a step and start it again ``router_down_s`` later. Returns the final
    ekf_slam state (without its run id), the filter's log, and how long after the router's return
    (its port answering) the first new state came."""
    from conftest import wait_port
    from test_nodes import without_run

    port = int(ep.rsplit(":", 1)[1])
    client = ["--mode", "client", "--connect", ep]
    router = procs.start("router", "--listen", ep, name="router")
    wait_port(port)
    procs.start("sim", *client, "--seed", "2", name="sim")
    filt = procs.start("filter", *client, "--type", "ekf_slam,naive", name="filter")
    states: dict[int, tuple[float, bytes]] = {}
    lock = threading.Lock()

    def on_state(step: int, payload: bytes) -> None:
        with lock:
            states.setdefault(step, (time.monotonic(), payload))

    w = _Watch(ep, "filter/state/ekf_slam", on_state)
    try:
        wait_for(lambda: 0 in states, 30, "the filter's initial state")
        traj = procs.start("trajectory", *client, "--steps", str(steps), "--fast", "--seed", "2", name="traj")
        t_back = None
        if kill_router_at is not None:
            wait_for(lambda: max(states) >= kill_router_at, 60, f"step {kill_router_at}")
            os.kill(router.pid, signal.SIGKILL)
            router.wait(5)
            time.sleep(router_down_s)  # the outage itself (not a wait for an event)
            procs.start("router", "--listen", ep, name="router2")
            wait_port(port)
            t_back = time.monotonic()
        assert traj.wait(120) == 0, procs.log(traj)
        wait_for(lambda: steps in states, 30, "the final state")
        with lock:
            after = min((t for t, _ in states.values() if t_back is not None and t > t_back), default=None)
            final = without_run(states[steps][1])
        assert procs.stop(filt) == 0  # its last line reports the steps processed and the gaps
        return final, procs.log(filt), (after - t_back) if t_back is not None and after is not None else None
    finally:
        w.close()


class _Watch:
    """Every new filter state (step, payload) on a client session that reconnects quickly."""

    def __init__(self, ep: str, key: str, on_state) -> None:
        import zenoh
        import zenoh.ext as zx

        c = zenoh.Config()
        c.insert_json5("mode", '"client"')
        c.insert_json5("connect/endpoints", json.dumps([ep]))
        c.insert_json5("connect/timeout_ms", "-1")
        c.insert_json5("connect/retry", json.dumps({"period_init_ms": 250, "period_max_ms": 1000}))
        c.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(c)
        self.sub = zx.declare_advanced_subscriber(
            self.session, key, lambda s: on_state(msgpack.unpackb(s.payload.to_bytes())["step"], s.payload.to_bytes()),
            history=zx.HistoryConfig(detect_late_publishers=True, max_samples=1),
            recovery=zx.RecoveryConfig(heartbeat=True), subscriber_detection=True)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def test_router_kill_9_and_restart_all_clients(procs):
    steps = 2500
    clean, _, _ = _client_pipeline(procs, f"tcp/127.0.0.1:{free_port()}", steps, None)
    procs.close()
    final, log, resumed = _client_pipeline(procs, f"tcp/127.0.0.1:{free_port()}", steps, 700)
    assert final == clean  # the same final estimate as without the fault
    assert f"processed {steps} steps" in log and "0 gap(s)" in log.split(f"processed {steps} steps")[-1][:40], log
    assert resumed is not None and resumed < 2.0, resumed
    print(f"--- router killed at filter step 700 of {steps}, back 5 s later: the run resumed {resumed:.2f} s after "
          "its port answered, 0 gaps")


@pytest.mark.parametrize("fast", [False, True], ids=["real-time", "fast"])
def test_kill_9_of_the_tour_alone_while_its_sim_runs_on(procs, router, tmp_path, fast):
    """Sim and tour in separate processes (the README's manual recipe): kill -9 of the tour mid-run and a new
    one started against the sim that ran on. The new tour goes on from the sim's step (it neither stalls nor
    repeats), so the sim executes the same commands as in an uninterrupted run: the two journals (the
    executed command of every step, as exact floats) are identical."""
    steps = 2000 if fast else 120
    common = ["--connect", router, "--seed", "5"]
    tour = [*common, "--steps", str(steps), *(["--fast", "--window", "2"] if fast else [])]
    journals = {}
    for run in ("clean", "killed"):
        journals[run] = tmp_path / f"{run}.journal"
        ns = ["--namespace", run]
        sim = procs.start("sim", *common, *ns, "--journal", str(journals[run]), name=f"sim-{run}")
        traj = procs.start("trajectory", *tour, *ns, name=f"traj-{run}")
        if run == "killed":
            wait_for(lambda: journals["killed"].exists() and len(journals["killed"].read_text().splitlines()) > 40,
                     60, "40 steps executed")
            os.kill(traj.pid, signal.SIGKILL)
            traj.wait(10)
            at = len(journals["killed"].read_text().splitlines()) - 1
            traj = procs.start("trajectory", *tour, *ns, name="traj-again")
        assert traj.wait(120) == 0, procs.log(traj)
        assert procs.stop(sim) == 0
    clean, killed = (journals[r].read_text().splitlines() for r in ("clean", "killed"))
    assert len(clean) == steps + 1 and killed[1:] == clean[1:]  # the same command at every step
    # The new tour either went on from the sim's step, or (when the sim's history reached it after its map)
    # followed that history's measurements, re-sending what the sim had done; either way it never waited.
    print(f"--- tour killed at step {at} of {steps}: " + next(
        (ln.split("lmsim.trajectory: ")[1] for ln in procs.log(traj).splitlines() if "goes on from" in ln),
        "followed the sim's history"))
