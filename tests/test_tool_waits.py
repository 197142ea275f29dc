"""No silent waits: a key no one could publish is an error, a key no one publishes says so, a refused connection
fails at once, and the tools find the demo they join (and say which) through its run file."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import free_port, wait_for

from lmsim_zenoh.runtime import runfile
from lmsim_zenoh.runtime.bus import BusConfig, _find_router


def lmsim(*args: str, cwd: Path, env: dict | None = None, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "lmsim_zenoh", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd, env=env)


@pytest.mark.parametrize("cmd,key,close", [("echo", "sim/mesa", "sim/meas"), ("hz", "filtr/state/ekf", "filter/state"),
                                           ("echo", "plan/goals", "plan/goal")])
def test_a_key_that_is_no_protocol_key_is_an_error_with_the_closest(tmp_path, cmd, key, close):
    r = lmsim(cmd, key, "--connect", f"tcp/127.0.0.1:{free_port()}", cwd=tmp_path)
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "matches no key of the protocol" in r.stderr and f"did you mean {close}" in r.stderr, r.stderr


def test_a_valid_key_without_publisher_says_so(procs, router, tmp_path):
    p = procs.start("echo", "sim/meas", "--connect", router, name="echo")
    wait_for(lambda: "sim/meas: no messages yet" in procs.log(p), 30, "echo to say it has nothing")
    other = procs.start("echo", "other/app/key", "--any-key", "--connect", router, name="any")  # no check
    wait_for(lambda: "no messages yet" in procs.log(other), 30, "echo --any-key to run")


@pytest.mark.parametrize("args", [("nodes",), ("echo", "sim/meas"), ("goal", "1", "1")])
def test_a_refused_connection_fails_at_once_for_one_shot_tools(tmp_path, args):
    ep = f"tcp/127.0.0.1:{free_port()}"  # nothing listens there
    quick = lmsim(*args, "--connect", ep, cwd=tmp_path)
    assert quick.returncode == 1 and quick.stderr.count("\n") == 1, quick.stderr
    assert f"cannot reach a Zenoh router at {ep}: connection refused" in quick.stderr, quick.stderr
    slow = lmsim(*args, "--connect", ep, "--connect-timeout", "3", cwd=tmp_path)  # asked to wait: it waits
    assert slow.returncode == 1 and "gave up after 3 s" in slow.stderr, slow.stderr


def test_the_refusal_takes_well_under_a_second():
    from lmsim_zenoh.runtime.bus import zenoh_config
    from lmsim_zenoh.runtime.session import SessionError, open_session

    conf = zenoh_config(BusConfig(connect=(f"tcp/127.0.0.1:{free_port()}",)))
    t0 = time.monotonic()
    with pytest.raises(SessionError, match="connection refused"):
        open_session(conf, 10.0, fail_if_refused=True)
    assert time.monotonic() - t0 < 0.5


def test_tools_find_the_demo_off_the_default_port_and_say_so(tmp_path):
    port = free_port()
    env = {**os.environ, "LMSIM_RUN_DIR": str(tmp_path / "run")}
    demo = subprocess.Popen([sys.executable, "-m", "lmsim_zenoh", "demo", "--headless", "--steps", "1000000",
                             "--out", str(tmp_path / "o"), "--listen", f"tcp/127.0.0.1:{port}"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path, env=env,
                            start_new_session=True)
    try:
        wait_for(lambda: list((tmp_path / "run").glob("demo-*.json")), 60, "the run file")
        run = json.loads(next((tmp_path / "run").glob("demo-*.json")).read_text())
        assert run["pid"] == demo.pid and run["endpoint"] == f"tcp/127.0.0.1:{port}"
        wait_for(lambda: "sim" in lmsim("nodes", cwd=tmp_path, env=env).stdout, 60, "the demo's nodes")
        r = lmsim("nodes", cwd=tmp_path, env=env)  # no --connect
        assert r.returncode == 0 and "demo" in r.stdout.split(), r.stdout
        assert f"joined the lmsim demo of ekf_demo.toml (pid {demo.pid}) at tcp/127.0.0.1:{port}" in r.stderr
    finally:
        os.killpg(demo.pid, 2)
        demo.wait(30)
    assert not list((tmp_path / "run").glob("demo-*.json"))  # removed at exit


def test_a_stale_run_file_is_removed_and_no_demo_means_the_default_router_said(tmp_path, monkeypatch):
    monkeypatch.setenv(runfile.RUN_DIR_ENV, str(tmp_path))
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    (tmp_path / "demo-1.json").write_text(json.dumps({"pid": int(dead.stdout), "endpoint": "tcp/127.0.0.1:1"}))
    bc, said = _find_router(BusConfig())
    assert bc.connect == () and "joined the Zenoh router at tcp/127.0.0.1:7447 (no lmsim demo" in said
    assert not (tmp_path / "demo-1.json").exists()
    assert _find_router(BusConfig(connect=("tcp/127.0.0.1:9",)))[1] == ""  # chosen: nothing to say
