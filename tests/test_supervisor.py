"""The supervisor: launch files, restart policy, stopping, and the headless demo end to end."""

from __future__ import annotations

import io
import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest
from conftest import wait_for

from lmsim_zenoh.core.config import ConfigError
from lmsim_zenoh.core.metrics import read_tum
from lmsim_zenoh.launch.launchfile import NodeSpec, compose, launch_options, load_launch
from lmsim_zenoh.launch.supervisor import Supervisor
from lmsim_zenoh.wire import protocol as P


def _py(code: str) -> list[str]:
    return [sys.executable, "-c", code]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_restart_on_failure_then_fail_for_good():
    out = io.StringIO()
    specs = [NodeSpec("flaky", "x", restart="on-failure", max_restarts=2, required=True),
             NodeSpec("steady", "x", required=False)]
    argv = {"flaky": _py("import sys; print('hello'); sys.exit(3)"), "steady": _py("import time; time.sleep(60)")}
    sup = Supervisor(specs, lambda s: argv[s.name], out=out)
    fatal = None
    end = time.monotonic() + 20
    while fatal is None and time.monotonic() < end:
        fatal = sup.poll()
        time.sleep(0.02)
    steady_pid = sup.pids()["steady"]
    t0 = time.monotonic()
    sup.stop()
    assert time.monotonic() - t0 < 5.0
    assert not _alive(steady_pid)
    text = out.getvalue()
    assert fatal == "required node flaky failed (exit 3)"
    assert text.count("[flaky] hello") == 3  # first run + 2 restarts, output prefixed with the name
    assert "restart 2/2" in text and "failed for good" in text


def test_stop_escalates_to_sigkill_within_5_s():
    out = io.StringIO()
    stubborn = _py("import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('up', flush=True); "
                   "time.sleep(60)")
    sup = Supervisor([NodeSpec("stubborn", "x")], lambda s: stubborn, out=out)
    sup.poll()
    wait_for(lambda: "[stubborn] up" in out.getvalue(), 10, "child up")
    pid = sup.pids()["stubborn"]
    t0 = time.monotonic()
    sup.stop()
    assert time.monotonic() - t0 < 5.0
    assert not _alive(pid)
    assert "SIGKILL" in out.getvalue()


def test_wait_for_orders_start():
    out = io.StringIO()
    ready = {"a": False}
    specs = [NodeSpec("a", "x"), NodeSpec("b", "x", wait_for=("a",))]
    sup = Supervisor(specs, lambda s: _py("import time; time.sleep(30)"),
                     ready=lambda names: all(ready[n] for n in names), out=out)
    sup.poll()
    assert set(sup.pids()) == {"a"}
    ready["a"] = True
    sup.poll()
    assert set(sup.pids()) == {"a", "b"}
    sup.stop()


def test_launch_file_errors(tmp_path):
    f = tmp_path / "l.toml"
    f.write_text('[[node]]\nname = "a"\ncommand = "sim"\nrestart = "always"\n')
    with pytest.raises(ConfigError, match="restart must be"):
        load_launch(f, launch_options)
    f.write_text('[[node]]\nname = "a"\ncommand = "sim"\nwait_for = ["zz"]\n')
    with pytest.raises(ConfigError, match="unknown node"):
        load_launch(f, launch_options)
    f.write_text('[[node]]\nname = "a"\ncommand = "sim"\ncolour = 1\n')
    with pytest.raises(ConfigError, match="unknown key"):
        load_launch(f, launch_options)
    f.write_text('[[node]]\nname = "a"\nexec = ["no-such-program-xyz"]\n')
    with pytest.raises(ConfigError, match="program not found"):
        load_launch(f, launch_options)
    assert [n.name for n in load_launch("ekf_demo.toml", launch_options).nodes] == [
        "sim", "filters", "viewer", "trajectory"]


@pytest.mark.parametrize("node,needle", [
    ('command = "sim"\noptions = { seeed = 3 }', "unknown option(s) seeed"),
    ('command = "sim"\noptions = { seed = "three" }', "option 'seed': expected an integer"),
    ('command = "filter"\nargs = ["--type", "naive"]\noptions = { gate = 4.0 }',
     "--gate is not an option of naive"),
    ('command = "filter"\noptions = { type = "ekf_loc", association = "nearest" }',
     "--association is not an option of ekf_loc"),
    ('command = "trajectory"\noptions = { steps = -4 }', "--steps must be >= 0"),
    ('command = "planner"\nargs = ["--plan-mode", "fly"]', "invalid choice: 'fly'"),
    ('command = "nosuch"', "unknown command 'nosuch'"),
])
def test_launch_file_options_are_checked_by_the_node_declaration(tmp_path, node, needle):
    f = tmp_path / "l.toml"
    f.write_text(f'[[node]]\nname = "a"\n{node}\n')
    with pytest.raises(ConfigError, match=re.escape(needle)):
        load_launch(f, launch_options)


def test_launch_file_options_table_and_args_agree(tmp_path):
    f = tmp_path / "l.toml"
    f.write_text('[[node]]\nname = "a"\ncommand = "filter"\nargs = ["--type", "ekf_slam,naive", "--gate", "5"]\n'
                 '[[node]]\nname = "b"\ncommand = "filter"\noptions = { type = "ekf_slam,naive", gate = 5.0 }\n')
    a, b = load_launch(f, launch_options).nodes
    assert a.options == b.options
    assert a.options.kind_options("ekf_slam", P.TruthInit([0, 0, 0], 0.05)) == {"gate": 5.0}
    assert a.options.kind_options("naive", P.TruthInit([0, 0, 0], 0.05)) == {}


def _demo(*args: str, cwd) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "lmsim_zenoh", "demo", *args], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)


def test_headless_demo_end_to_end(tmp_path):
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "lmsim_zenoh", "demo", "--headless", "--steps", "400", "--seed", "7",
                        "--out", str(out)], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "step 400/400" in r.stderr  # the progress line
    s = json.loads((out / "summary.json").read_text())
    assert s["steps"] == 400 and s["seed"] == 7 and s["steps_per_s"] > 0 and s["wall_s"] > 0
    m = s["filters"]["ekf_slam"]
    for k in ("ate_rmse", "mean_pos_err", "mean_nees", "landmark_rmse", "landmarks_seen"):
        assert m[k] is not None, k
    assert m["ate_rmse"] < 0.3 and 0.2 < m["mean_nees"] < 10
    assert m["landmarks_seen"] == s["true_landmarks_seen"]
    for name in ("truth", "ekf_slam"):
        t, poses = read_tum(out / f"{name}.tum")
        assert len(t) == 400 and t[0] == pytest.approx(0.05) and t[-1] == pytest.approx(20.0)
    # Same seed, same truth: the simulation is reproducible across process runs.
    r2 = subprocess.run([sys.executable, "-m", "lmsim_zenoh", "demo", "--headless", "--steps", "400", "--seed", "7",
                         "--out", str(tmp_path / "run2")], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r2.returncode == 0
    assert (out / "truth.tum").read_text() == (tmp_path / "run2" / "truth.tum").read_text()
    assert (out / "ekf_slam.tum").read_text() == (tmp_path / "run2" / "ekf_slam.tum").read_text()


def test_live_demo_restarts_a_killed_node_and_stops_on_sigterm(tmp_path):
    launch = tmp_path / "live.toml"
    launch.write_text('scenario = "scenarios/default.toml"\n'
                      '[[node]]\nname = "sim"\ncommand = "sim"\nrestart = "on-failure"\nmax_restarts = 2\n'
                      '[[node]]\nname = "ekf_slam"\ncommand = "filter"\n'
                      '[[node]]\nname = "trajectory"\ncommand = "trajectory"\nwait_for = ["sim", "ekf_slam"]\n'
                      'args = ["--steps", "100000"]\n')
    p = _demo("--config", str(launch), cwd=tmp_path)
    lines: list[str] = []
    import threading

    threading.Thread(target=lambda: [lines.append(ln) for ln in p.stdout], daemon=True).start()
    text = lambda: "".join(lines)  # noqa: E731
    wait_for(lambda: "started trajectory" in text(), 30, "all nodes started")
    pids = {m.group(1): int(m.group(2)) for m in re.finditer(r"started (\w+) \(pid (\d+)\)", text())}
    os.kill(pids["sim"], signal.SIGKILL)
    wait_for(lambda: "sim failed (exit -9); restart 1/2" in text(), 10, "restart")
    wait_for(lambda: len(re.findall(r"started sim \(pid", text())) == 2, 10, "sim restarted")
    pids = {m.group(1): int(m.group(2)) for m in re.finditer(r"started (\w+) \(pid (\d+)\)", text())}
    time.sleep(1.0)
    t0 = time.monotonic()
    p.send_signal(signal.SIGTERM)
    p.wait(10)
    assert time.monotonic() - t0 < 5.0
    assert p.returncode == 0
    time.sleep(0.2)
    for name, pid in pids.items():
        assert not _alive(pid), name


def test_wait_for_skips_nodes_left_out_or_failed_for_good():
    out = io.StringIO()
    specs = [NodeSpec("viewer", "x", required=False), NodeSpec("b", "x", wait_for=("viewer", "absent"))]
    argv = {"viewer": _py("import sys; sys.exit(1)"), "b": _py("import time; time.sleep(30)")}
    sup = Supervisor(specs, lambda s: argv[s.name], ready=lambda names: not names, out=out)
    end = time.monotonic() + 10
    while "b" not in sup.pids() and time.monotonic() < end:
        assert sup.poll() is None  # the viewer is not required
        time.sleep(0.02)
    assert "b" in sup.pids() and "viewer failed for good" in out.getvalue()
    sup.stop()


def test_a_composed_process_restarts_as_its_restarting_nodes_say():
    specs = [NodeSpec("sim", "sim", restart="on-failure", max_restarts=2, process="world"),
             NodeSpec("filters", "filter", restart="on-failure", max_restarts=5),
             NodeSpec("trajectory", "trajectory", wait_for=("sim", "filters"), process="world")]
    world, filters = compose(specs)
    assert (world.name, world.command, [m.name for m in world.members]) == ("world", "compose", ["sim", "trajectory"])
    assert (world.restart, world.max_restarts, world.wait_for) == ("on-failure", 2, ("filters",))
    assert filters is specs[1]
    never, = compose([NodeSpec("a", "sim", process="p"), NodeSpec("b", "trajectory", process="p")])
    assert never.restart == "never" and never.max_restarts == 0


def test_launch_file_cpus_are_checked(tmp_path):
    f = tmp_path / "l.toml"
    allowed = sorted(os.sched_getaffinity(0))
    for bad, needle in [('"1"', "cpus must be"), ("[]", "cpus must be"), ("[-1]", "cpus must be"),
                        ("[true]", "cpus must be"), ("[100000]", "no CPU 100000 here")]:
        f.write_text(f'[[node]]\nname = "a"\ncommand = "sim"\ncpus = {bad}\n')
        with pytest.raises(ConfigError, match=re.escape(needle)):
            load_launch(f, launch_options)
    f.write_text(f'[[node]]\nname = "a"\ncommand = "sim"\ncpus = {allowed[-1]}\n'
                 f'[[node]]\nname = "b"\ncommand = "trajectory"\ncpus = [{allowed[-1]}, {allowed[0]}, {allowed[0]}]\n')
    a, b = load_launch(f, launch_options).nodes
    assert a.cpus == (allowed[-1],) and b.cpus == tuple(sorted({allowed[0], allowed[-1]}))
    if len(allowed) > 1:
        f.write_text(f'[[node]]\nname = "a"\ncommand = "sim"\nprocess = "p"\ncpus = [{allowed[0]}]\n'
                     f'[[node]]\nname = "b"\ncommand = "trajectory"\nprocess = "p"\ncpus = [{allowed[1]}]\n')
        with pytest.raises(ConfigError, match="give different cpus"):
            load_launch(f, launch_options)


def test_a_composed_process_runs_on_its_nodes_cpus():
    loop, = compose([NodeSpec("sim", "sim", process="loop"), NodeSpec("f", "filter", process="loop", cpus=(1,))])
    assert loop.cpus == (1,)


def test_a_node_and_every_thread_it_starts_run_on_its_cpus():
    """The guard pins the process before the program runs: its threads inherit the launch file's cpus."""
    out = io.StringIO()
    cpu = max(os.sched_getaffinity(0))
    code = ("import os, threading\n"
            "def show(who): print(who, sorted(os.sched_getaffinity(0)), flush=True)\n"
            "t = threading.Thread(target=show, args=('thread',)); t.start(); t.join(); show('main')\n"
            "import time; time.sleep(30)")
    sup = Supervisor([NodeSpec("pinned", "x", cpus=(cpu,)), NodeSpec("free", "x")], lambda s: _py(code), out=out)
    sup.poll()
    wait_for(lambda: out.getvalue().count("main") == 2, 20, "both children to report")
    text = out.getvalue()
    assert f"[pinned] thread [{cpu}]" in text and f"[pinned] main [{cpu}]" in text
    assert f"[free] main {sorted(os.sched_getaffinity(0))}" in text
    sup.stop()


def test_a_launch_file_with_bad_cpus_is_one_line_and_exit_2(tmp_path):
    f = tmp_path / "l.toml"
    f.write_text('[[node]]\nname = "sim"\ncommand = "sim"\ncpus = [100000]\n')
    r = subprocess.run([sys.executable, "-m", "lmsim_zenoh", "demo", "--config", str(f), "--headless"],
                       capture_output=True, text=True, timeout=60)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "no CPU 100000 here" in lines[0], r.stderr
