"""Locked-down setups and "never hang", end to end with real processes on free loopback ports.

Uses the shipped configs/zenoh files verbatim: each test copies them into its temporary
directory (the nodes' working directory), because their paths are relative to where nodes run.
Run with ``-s`` to see the measured times.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT, free_port, wait_for, wait_port

from lmsim_zenoh.runtime.session import STOP_DEADLINE_S

STOP_LIMIT_S = 2.0


def lmsim(*args: str, cwd: Path, timeout: float = 40) -> tuple[int, str, float]:
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "lmsim_zenoh", *args], capture_output=True, text=True,
                       timeout=timeout, cwd=cwd, stdin=subprocess.DEVNULL)
    return r.returncode, r.stderr, time.monotonic() - t0


def error_lines(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ": error: " in ln]


@pytest.fixture
def zdir(tmp_path: Path) -> Path:
    """The working directory, holding a copy of configs/zenoh (what the configs' paths expect)."""
    shutil.copytree(ROOT / "configs" / "zenoh", tmp_path / "configs" / "zenoh",
                    ignore=shutil.ignore_patterns("certs"))
    return tmp_path


def start_router(procs, config: str, scheme: str = "tcp") -> str:
    port = free_port()
    ep = f"{scheme}/127.0.0.1:{port}"
    procs.start("router", "--zenoh-config", f"configs/zenoh/{config}", "--listen", ep, name="router")
    wait_port(port)
    return ep


def sigterm_timed(p: subprocess.Popen) -> tuple[int, float]:
    t0 = time.monotonic()
    os.killpg(p.pid, signal.SIGTERM)
    try:
        rc = p.wait(10)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait(5)
        return -9, float("inf")
    return rc, time.monotonic() - t0


def echo_steps(procs, p) -> list[int]:
    import json

    out = []
    for ln in procs.log(p).splitlines():
        if ln.startswith("{"):
            out.append(json.loads(ln)["step"])
    return out


def test_no_or_wrong_credentials_refused_with_one_line_and_exit_1(procs, zdir):
    ep = start_router(procs, "router-acl.json5")
    wrong = zdir / "wrong.json5"
    wrong.write_text((zdir / "configs/zenoh/driver.json5").read_text().replace("change-me-drive", "nope"))
    cases = [
        ("client, no credentials", ["nodes", "--mode", "client"], "requires a user and password"),
        ("client, wrong password", ["nodes", "--zenoh-config", str(wrong)], "refused the session of user 'driver'"),
        ("peer, no credentials", ["sim"], "requires a user and password"),  # before its 10 s
    ]
    for what, argv, needle in cases:
        rc, err, dt = lmsim(*argv, "--connect", ep, cwd=zdir)
        print(f"refused ({what}): exit {rc} after {dt:.2f} s")
        assert rc == 1, err
        assert len(error_lines(err)) == 1 and needle in error_lines(err)[0] and ep in err, err
        assert "Traceback" not in err
        assert dt < (10.0 + 2.5 if "peer" in what else 5.0)  # within the default --connect-timeout
    rc, out_err, _ = lmsim("nodes", "--zenoh-config", "configs/zenoh/observer.json5", "--connect", ep, cwd=zdir)
    assert rc == 0, out_err  # the right password gets in
    # Run from elsewhere, the relative paths in the files do not resolve: said plainly, exit 2.
    (zdir / "elsewhere").mkdir()
    rc, err, _ = lmsim("router", "--zenoh-config", str(zdir / "configs/zenoh/router-acl.json5"),
                       "--listen", f"tcp/127.0.0.1:{free_port()}", cwd=zdir / "elsewhere")
    assert rc == 2 and "dictionary_file: no such file: configs/zenoh/users.txt (relative to the working" in err, err


def test_unreachable_router_exits_1_within_connect_timeout_and_a_late_router_is_awaited(procs, zdir):
    dead = f"tcp/127.0.0.1:{free_port()}"
    for mode in ("client", "peer"):
        # The process's own start-up (interpreter, imports) measured now, on this machine as loaded as it is:
        # the connect timeout is what the command adds to it.
        startup = min(lmsim("echo", "--help", cwd=zdir)[2] for _ in range(2))
        rc, err, dt = lmsim("echo", "sim/truth/pose", "--mode", mode, "--connect", dead, "--connect-timeout", "4",
                            cwd=zdir)
        print(f"unreachable ({mode}): exit {rc} after {dt:.2f} s (--connect-timeout 4, start-up {startup:.2f} s)")
        assert rc == 1 and "cannot reach a Zenoh router at " + dead in err, err
        assert "still waiting for " + dead in err and len(error_lines(err)) == 1, err
        assert 4.0 <= dt < 4.0 + 1.5 + 2 * startup
    # A client started before its router waits for it, then works.
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    nodes = subprocess.Popen([sys.executable, "-m", "lmsim_zenoh", "nodes", "--mode", "client", "--connect", ep,
                              "--connect-timeout", "30"], cwd=zdir, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, start_new_session=True)
    try:
        time.sleep(1.0)
        assert nodes.poll() is None
        procs.start("router", "--listen", ep, name="router")
        out, err = nodes.communicate(timeout=30)
    finally:
        if nodes.poll() is None:
            os.killpg(nodes.pid, signal.SIGKILL)
            nodes.wait(5)
    assert nodes.returncode == 0 and "router" in out, err
    assert "waiting for " + ep in err


def test_sigterm_stops_nodes_within_2s_connecting_idle_and_busy(procs, zdir):
    times: dict[str, dict[str, float]] = {}

    def stop_all(state: str, ps: dict[str, subprocess.Popen]) -> None:
        for name, p in ps.items():  # one at a time, each measured from its own signal
            rc, dt = sigterm_timed(p)
            times.setdefault(name, {})[state] = dt
            assert rc == 0, f"{name} ({state}) exit {rc}:\n{procs.log(p)}"

    # connecting: no router there
    dead = f"tcp/127.0.0.1:{free_port()}"
    common = ("--mode", "client", "--connect", dead, "--connect-timeout", "60")
    ps = {"sim": procs.start("sim", *common), "trajectory": procs.start("trajectory", *common),
          "filter": procs.start("filter", *common), "echo": procs.start("echo", "sim/**", *common)}
    for p in ps.values():
        wait_for(lambda p=p: "waiting for " + dead in procs.log(p), 20, "a node waiting for its router")
    stop_all("connecting", ps)

    # idle: up and waiting (no commands; the trajectory in a namespace without a simulator)
    ep = start_router(procs, "router-acl.json5")
    drv = ("--zenoh-config", "configs/zenoh/driver.json5", "--connect", ep)
    ps = {"sim": procs.start("sim", *drv), "filter": procs.start("filter", *drv),
          "echo": procs.start("echo", "sim/truth/pose", *drv, "--log-level", "debug"),
          "trajectory": procs.start("trajectory", *drv, "--namespace", "nosim")}
    wait_for(lambda: "Zenoh session open" in procs.log(ps["echo"]), 20, "echo to connect")
    wait_for(lambda: "initialised at pose" in procs.log(ps["filter"]), 20, "the filter to get sim/truth/init")

    def listed() -> str:
        return subprocess.run([sys.executable, "-m", "lmsim_zenoh", "nodes", *drv, "--all-namespaces"], cwd=zdir,
                              capture_output=True, text=True, timeout=30).stdout

    wait_for(lambda: all(n in listed() for n in ("sim", "filter", "trajectory")), 30, "all nodes up")
    stop_all("idle", ps)

    # busy: a closed loop running as fast as it goes
    ps = {"sim": procs.start("sim", *drv), "filter": procs.start("filter", *drv),
          "echo": procs.start("echo", "sim/truth/pose", *drv)}
    wait_for(lambda: "initialised at pose" in procs.log(ps["filter"]), 20, "the filter to get sim/truth/init")
    ps["trajectory"] = procs.start("trajectory", *drv, "--fast", "--steps", "1000000")
    wait_for(lambda: len(echo_steps(procs, ps["echo"])) >= 300, 30, "the loop to run 300 steps")
    # SIGTERM to all at once: each is busy when it gets it
    t0 = time.monotonic()
    for p in ps.values():
        os.killpg(p.pid, signal.SIGTERM)
    for name, p in ps.items():
        rc = p.wait(10)
        times.setdefault(name, {})["busy"] = time.monotonic() - t0
        assert rc == 0, f"{name} (busy) exit {rc}:\n{procs.log(p)}"
    # the router, just after its clients went away
    router = next(p for p, log in procs.procs if log.name.startswith("router"))
    rc, dt = sigterm_timed(router)
    times["router"] = {"clients just left": dt}
    assert rc == 0

    for name, t in times.items():
        print(f"SIGTERM -> exit, {name:10s} " + ", ".join(f"{s}: {v:.3f} s" for s, v in t.items()))
    slow = {(n, s): v for n, t in times.items() for s, v in t.items() if v > STOP_LIMIT_S}
    assert not slow, slow


def test_router_stops_on_sigterm_soon_after_a_client_left_every_time(procs, zdir):
    worst = 0.0
    for _ in range(6):
        ep = start_router(procs, "router-acl.json5")
        router = procs.procs[-1][0]
        rc, err, _ = lmsim("nodes", "--zenoh-config", "configs/zenoh/observer.json5", "--connect", ep,
                           "--timeout", "1", cwd=zdir)
        assert rc == 0, err
        rc, dt = sigterm_timed(router)
        assert rc == 0 and dt < STOP_LIMIT_S, (rc, dt)
        worst = max(worst, dt)
    print(f"router SIGTERM right after a client left, 6 runs: worst {worst:.3f} s")


def test_acl_observer_cannot_drive_but_driver_can(procs, zdir):
    ep = start_router(procs, "router-acl.json5")
    drv = ("--zenoh-config", "configs/zenoh/driver.json5", "--connect", ep)
    obs = ("--zenoh-config", "configs/zenoh/observer.json5", "--connect", ep)
    procs.start("sim", *drv)
    echo = procs.start("echo", "sim/truth/pose", *obs)  # the observer may read
    traj = procs.start("trajectory", *obs, "--fast", "--steps", "50")
    # It gets the world (reads are allowed) and sends commands; they are dropped at the router.
    wait_for(lambda: "no sim/meas for 5 s (last step 0)" in procs.log(traj), 30, "the observer's commands to fail")
    assert echo_steps(procs, echo) == []
    procs.stop(traj)
    rc, err, _ = lmsim("trajectory", *drv, "--fast", "--steps", "50", cwd=zdir)
    assert rc == 0, err
    wait_for(lambda: 50 in echo_steps(procs, echo), 20, "the observer to see the driver's step 50")
    assert echo_steps(procs, echo)[:3] == [1, 2, 3]


def test_tls_router_and_nodes_run_a_pipeline(procs, zdir):
    if not shutil.which("openssl"):
        pytest.skip("needs the openssl command")
    r = subprocess.run(["sh", "configs/zenoh/make-certs.sh"], cwd=zdir, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    ep = start_router(procs, "router-tls.json5", scheme="tls")
    drv = ("--zenoh-config", "configs/zenoh/driver-tls.json5", "--connect", ep)
    procs.start("sim", *drv)
    filt = procs.start("filter", *drv)
    echo = procs.start("echo", "filter/state/ekf_slam", "--no-bytes", "--zenoh-config",
                       "configs/zenoh/observer-tls.json5", "--connect", ep)
    wait_for(lambda: "initialised at pose" in procs.log(filt), 20, "the filter to get sim/truth/init over TLS")
    rc, err, _ = lmsim("trajectory", *drv, "--fast", "--steps", "50", cwd=zdir)
    assert rc == 0, err
    wait_for(lambda: 50 in echo_steps(procs, echo), 20, "the filter's step 50 over TLS")
    # Without the CA a node does not accept the router, and says so in one line.
    rc, err, _ = lmsim("nodes", "--zenoh-config", "configs/zenoh/driver.json5", "--connect", ep, cwd=zdir)
    assert rc == 1 and "TLS certificate problem" in err and len(error_lines(err)) == 1, err


STUCK = """
import json, zenoh
from lmsim_zenoh.runtime.bus import install_signal_handlers
from lmsim_zenoh.runtime.session import install_stop_deadline
install_signal_handlers(); install_stop_deadline()
c = zenoh.Config()
c.insert_json5("mode", '"client"'); c.insert_json5("connect/endpoints", json.dumps([%r]))
c.insert_json5("scouting/multicast/enabled", "false"); c.insert_json5("connect/timeout_ms", "-1")
print("stuck in zenoh.open on the main thread", flush=True)
zenoh.open(c)  # in Rust, GIL released, never runs Python signal handlers
"""


def test_stop_deadline_ends_a_process_whose_main_thread_is_stuck_in_zenoh(tmp_path):
    p = subprocess.Popen([sys.executable, "-c", STUCK % f"tcp/127.0.0.1:{free_port()}"], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        assert "stuck" in p.stdout.readline()
        time.sleep(1.0)  # into zenoh.open (nothing to wait for: it prints nothing)
        rc, dt = sigterm_timed(p)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(5)
    print(f"main thread stuck in zenoh.open: SIGTERM -> exit {rc} after {dt:.3f} s")
    err = p.stderr.read()
    assert rc == 0 and 1.4 < dt < STOP_LIMIT_S, (rc, dt, err)
    assert "still stopping 1.5 s after the signal" in err


def test_demo_gives_its_node_config_to_every_child(zdir, tmp_path):
    """lmsim demo with the locked-down router: the children authenticate with --node-zenoh-config; with the
    router's file alone they have no password and the demo fails with the refusal, not a hang."""
    cwd = zdir
    rc, err, took = lmsim("demo", "--headless", "--steps", "100", "--out", str(tmp_path / "ok"), "--zenoh-config",
                          "configs/zenoh/router-acl.json5", "--node-zenoh-config", "configs/zenoh/driver.json5",
                          cwd=cwd, timeout=120)
    assert rc == 0, err[-3000:]
    assert (tmp_path / "ok" / "ekf_slam.tum").read_text().count("\n") == 100
    rc, err, took = lmsim("demo", "--headless", "--steps", "100", "--out", str(tmp_path / "no"), "--zenoh-config",
                          "configs/zenoh/router-acl.json5", cwd=cwd, timeout=120)
    assert rc == 1 and "refused" in err and took < 60, err[-3000:]


def test_tls_setup_runs_a_demo_that_remote_nodes_join_over_tls(zdir, tmp_path):
    """lmsim demo with the TLS router file: its own nodes authenticate (loopback), and an observer joins over
    TLS from the outside (the --listen tls/... endpoint) and sees the filter's states."""
    if not shutil.which("openssl"):
        pytest.skip("needs the openssl command")
    r = subprocess.run(["sh", "configs/zenoh/make-certs.sh"], cwd=zdir, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    port = free_port()
    demo = subprocess.Popen([sys.executable, "-m", "lmsim_zenoh", "demo", "--headless", "--steps", "20000", "--out",
                             str(tmp_path / "tls"), "--zenoh-config", "configs/zenoh/router-tls.json5",
                             "--node-zenoh-config", "configs/zenoh/driver-tls.json5", "--listen",
                             f"tls/127.0.0.1:{port}"], cwd=zdir, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        rc, out, _ = lmsim("echo", "filter/state/ekf_slam", "-n", "1", "--no-bytes", "--zenoh-config",
                           "configs/zenoh/observer-tls.json5", "--connect", f"tls/127.0.0.1:{port}",
                           "--connect-timeout", "60", cwd=zdir, timeout=120)
        assert rc == 0, out
    finally:
        os.killpg(demo.pid, signal.SIGTERM)
        try:
            err = demo.communicate(timeout=20)[1]
        except subprocess.TimeoutExpired:
            os.killpg(demo.pid, signal.SIGKILL)
            err = demo.communicate(timeout=5)[1]
    assert "refused" not in err and "Traceback" not in err, err[-3000:]


@pytest.mark.parametrize("argv,seconds", [
    (["demo", "--config", "missing.toml"], 8.0),  # the supervisor stops its nodes within 5 s first
    (["batch", "no-such-sweep.toml", "--out", "x"], 30.0),
    (["nodes", "--connect", "localhost:7447"], STOP_DEADLINE_S),  # a bad endpoint: exit 2 after the parse
])
def test_each_command_gets_the_stop_deadline_it_declares(argv, seconds):
    """main() sets the deadline install_stop_deadline returned (here a stand-in without its watcher) to what
    the command declares. In a child: main() installs signal handlers and logging."""
    code = ("import sys; from lmsim_zenoh.cli import main\n"
            "class Deadline: seconds = -1.0\n"
            "d = Deadline(); rc = main(sys.argv[1:], stop=d); print(rc, d.seconds)")
    r = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.stdout.split() == ["2", str(seconds)], r.stderr
