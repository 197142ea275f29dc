"""Two machines (network namespaces joined by a veth pair, see netns.py): the README recipes.

Machine A runs the router (or a demo) and the simulator; machine B runs filters, the viewer,
``lmsim nodes`` and ``lmsim echo`` with ``--connect tcp/<A>:7447``. Every wait is for an event (a
log line, a node listed, a step received), with generous limits.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from netns import ROOT, Host, TwoHosts, two_hosts  # noqa: F401  (two_hosts is the fixture)

STEPS = 150
EXAMPLE = ROOT / "docs" / "examples" / "foreign_filter.py"

# A node on B that records which filter steps it received: subscribes first, then announces itself
# (liveliness), so once `lmsim nodes` lists it, every later state reaches it.
PROBE = r"""
import sys, threading
from lmsim_zenoh.runtime.bus import Bus, bus_config_from_args, add_bus_args
import argparse
ap = argparse.ArgumentParser(); ap.add_argument("steps", type=int); ap.add_argument("names"); add_bus_args(ap)
a = ap.parse_args()
names = a.names.split(",")
seen = {n: set() for n in names}
lock, done = threading.Lock(), threading.Event()
def on_state(key, msg):
    with lock:
        seen[key.rsplit("/", 1)[-1]].add(msg.step)
        if all(set(range(1, a.steps + 1)) <= s for s in seen.values()):
            done.set()
with Bus(bus_config_from_args(a), "probe") as bus:
    for n in names:
        bus.subscribe(f"filter/state/{n}", on_state)
    bus.announce()
    print("probe ready", flush=True)
    done.wait()
    print(f"probe: steps 1..{a.steps} of {a.names} all received", flush=True)
"""


def nodes_rows(out: str) -> set[tuple[str, str]]:
    """``lmsim nodes`` output -> {(name, host)}."""
    return {(p[0], p[1]) for p in (line.split() for line in out.splitlines()) if len(p) == 3}


def wait_listed(host: Host, connect: list[str], expected: set[tuple[str, str]], timeout: float = 30.0) -> str:
    """Run `lmsim nodes` on ``host`` until it lists ``expected``; returns its output."""
    import time

    end, out = time.monotonic() + timeout, ""
    while time.monotonic() < end:
        r = host.run_lmsim("nodes", "--timeout", "1", *connect, timeout=30)
        out = r.stdout + r.stderr
        if expected <= nodes_rows(r.stdout):
            return r.stdout
    raise AssertionError(f"`lmsim nodes` on {host.hostname} never listed {sorted(expected - nodes_rows(out))}:\n{out}")


def probe(host: Host, steps: int, names: str, *bus: str):
    return host.start([sys.executable, "-c", PROBE, str(steps), names, "--node-name", "probe", *bus], "probe")


def modes(variant: str, b: Host) -> tuple[list[str], list[str]]:
    """Extra flags for the nodes on A and on B."""
    if variant == "client":
        return ["--mode", "client"], ["--mode", "client"]
    if variant == "peer":  # peer mode on B too: B's peers listen where A's peers can dial them
        return [], ["--mode", "peer", "--listen", f"tcp/{b.addr}:0"]
    return [], []  # the README as written: peers on A, B's nodes pick client mode for a remote router


@pytest.mark.parametrize("variant", ["default", "client", "peer"])
def test_readme_two_machines(two_hosts: TwoHosts, tmp_path: Path, variant: str) -> None:  # noqa: F811
    A, B = two_hosts.a, two_hosts.b
    fa, fb = modes(variant, B)
    on_a = ["--connect", "tcp/127.0.0.1:7447", *fa]
    on_b = ["--connect", f"tcp/{A.addr}:7447", *fb]

    # B's filter first, as a user might: told to wait for its router, it says it is waiting, then joins it.
    filt = B.lmsim("filter", "--type", "ekf_slam", *on_b, "--connect-timeout", "inf", name="filter")
    if variant == "default":
        filt.wait_log(f"waiting for tcp/{A.addr}:7447: nothing listens there", 20)
    router = A.lmsim("router", "--listen", "tcp/0.0.0.0:7447", name="router")
    router.wait_log("listening on tcp/0.0.0.0:7447", 20)
    filt.wait_log("waiting for sim/truth/init", 30)
    rrd = tmp_path / "b.rrd"
    viewer = B.lmsim("viewer", *on_b, "--save", str(rrd), name="viewer")
    pr = probe(B, STEPS, "ekf_slam", *on_b)
    sim = A.lmsim("sim", *on_a, "--seed", "3", name="sim")
    filt.wait_log("initialised at pose", 30)

    everyone = {("router", "hosta"), ("sim", "hosta"), ("filter-ekf_slam", "hostb"), ("viewer", "hostb"),
                ("probe", "hostb")}
    out_a = wait_listed(A, fa, everyone)
    out_b = wait_listed(B, on_b, everyone)
    print(f"--- {variant}: lmsim nodes on A\n{out_a}--- lmsim nodes on B\n{out_b}")

    e = B.run_lmsim("echo", "sim/truth/init", "-n", "1", "--no-bytes", *on_b, timeout=30)
    assert e.returncode == 0 and e.stdout.startswith('{"key":"sim/truth/init"'), e.stdout + e.stderr
    print(f"--- lmsim echo sim/truth/init -n 1 on B\n{e.stdout[:160]}...")
    # And the other way: A sees the state B's filter publishes (its newest, kept for late joiners).
    e = A.run_lmsim("echo", "filter/state/ekf_slam", "-n", "1", "--no-bytes", *on_a, timeout=30)
    assert e.returncode == 0 and e.stdout.startswith('{"key":"filter/state/ekf_slam"'), e.stdout + e.stderr
    print(f"--- lmsim echo filter/state/ekf_slam -n 1 on A\n{e.stdout[:160]}...")

    traj = A.lmsim("trajectory", *on_a, "--steps", str(STEPS), "--fast", name="trajectory")
    traj.wait_log(f"sent {STEPS} commands", 60)
    pr.wait_log(f"steps 1..{STEPS} of ekf_slam all received", 30)
    assert traj.wait() == 0, traj.log()
    assert viewer.stop() == 0, viewer.log()
    assert "filter states ekf_slam=" in viewer.log() and rrd.stat().st_size > 0, viewer.log()
    for p in (filt, sim, router):
        assert p.alive(), p.log()
        assert "Traceback" not in p.log(), p.log()


def test_peer_mode_on_b_listening_on_loopback_says_it_cannot_work(two_hosts: TwoHosts) -> None:  # noqa: F811
    A, B = two_hosts.a, two_hosts.b
    r = B.run_lmsim("nodes", "--timeout", "0.2", "--mode", "peer", "--connect", f"tcp/{A.addr}:7447", timeout=30)
    lines = [ln for ln in r.stderr.splitlines() if "listening on loopback only" in ln]
    assert len(lines) == 1 and "--mode client" in lines[0], r.stderr


def test_demo_listening_on_all_addresses_with_filters_from_b(two_hosts: TwoHosts, tmp_path: Path) -> None:  # noqa: F811
    """`lmsim demo --listen tcp/0.0.0.0:7447` on A; an lmsim filter and the foreign example join from B."""
    A, B = two_hosts.a, two_hosts.b
    launch = tmp_path / "sim_only.toml"
    launch.write_text('scenario = "scenarios/default.toml"\n[[node]]\nname = "sim"\ncommand = "sim"\n')
    demo = A.lmsim("demo", "--config", str(launch), "--seed", "4", "--listen", "tcp/0.0.0.0:7447", name="demo")
    demo.wait_log("router on tcp/0.0.0.0:7447", 30)
    on_b = ["--connect", f"tcp/{A.addr}:7447"]
    filt = B.lmsim("filter", "--type", "naive", *on_b, name="filter")
    foreign = B.start([sys.executable, str(EXAMPLE), *on_b, "--name", "foreign"], "foreign")
    pr = probe(B, STEPS, "naive,foreign", *on_b)
    filt.wait_log("initialised at pose", 30)

    everyone = {("demo", "hosta"), ("sim", "hosta"), ("filter-naive", "hostb"), ("foreign", "hostb"),
                ("probe", "hostb")}
    out_a = wait_listed(A, [], everyone)
    out_b = wait_listed(B, on_b, everyone)
    print(f"--- demo: lmsim nodes on A\n{out_a}--- lmsim nodes on B\n{out_b}")

    traj = A.lmsim("trajectory", "--steps", str(STEPS), "--fast", name="trajectory")
    traj.wait_log(f"sent {STEPS} commands", 60)
    pr.wait_log(f"steps 1..{STEPS} of naive,foreign all received", 30)
    assert foreign.alive() and "Traceback" not in foreign.log(), foreign.log()
    assert demo.stop(timeout=10) == 0, demo.log()
    assert "Address already in use" not in demo.log()


def test_unreachable_router_is_said_in_one_line_and_sigterm_ends_the_wait(two_hosts: TwoHosts) -> None:  # noqa: F811
    import time

    A, B = two_hosts.a, two_hosts.b
    B.link_down()
    echo = B.lmsim("echo", "sim/truth/init", "-n", "1", "--connect", f"tcp/{A.addr}:7447", name="echo")
    echo.wait_log(f"waiting for tcp/{A.addr}:7447: nothing listens there", 20)
    echo.wait_log(lambda log: log.count("still waiting for") >= 2, 20, "the line repeated")
    t0 = time.monotonic()
    assert echo.stop(timeout=10) == 0, echo.log()
    assert time.monotonic() - t0 < 5
    B.link_up()


# On A: how long the simulation stood still at most (gaps between consecutive true poses), and the
# filter's final state once it reaches the last step (its payload without the run id, as hex).
OBSERVER = r"""
import argparse, dataclasses, sys, threading, time
from lmsim_zenoh.wire import protocol as P
from lmsim_zenoh.runtime.bus import Bus, bus_config_from_args, add_bus_args
ap = argparse.ArgumentParser(); ap.add_argument("steps", type=int); ap.add_argument("name"); add_bus_args(ap)
a = ap.parse_args()
lock, done = threading.Lock(), threading.Event()
last = {"t": None, "gap": 0.0, "step": 0, "final": None}
def on_pose(key, msg):
    with lock:
        now = time.monotonic()
        if last["t"] is not None and msg.step > last["step"]:
            last["gap"] = max(last["gap"], now - last["t"])
        if msg.step > last["step"]:
            last["t"], last["step"] = now, msg.step
def on_state(key, msg):
    if msg.step >= 1 and msg.step % 500 == 0:
        print(f"filter at step {msg.step}", flush=True)
    if msg.step == a.steps:
        last["final"] = P.encode(dataclasses.replace(msg, run=None)).hex()
        done.set()
with Bus(bus_config_from_args(a), "observer") as bus:
    bus.subscribe(P.TRUTH_POSE, on_pose)
    bus.subscribe(f"filter/state/{a.name}", on_state, history="last")
    bus.announce()
    print("observer ready", flush=True)
    done.wait()
    print(f"max stall {last['gap']:.3f} s", flush=True)
    print(f"final {last['final']}", flush=True)
"""


def _partition_run(A: Host, B: Host, steps: int, cut_at: int | None, cut_s: float = 5.0) -> tuple[str, float, str]:
    """Router, sim and trajectory on A, EKF-SLAM on B (a client); optionally B's link down for ``cut_s``
    once the filter reached ``cut_at``. Returns (final state hex, the sim's longest stall, B's filter log)."""
    import time

    router = A.lmsim("router", "--listen", "tcp/0.0.0.0:7447", name="router")
    router.wait_log("listening on", 20)
    on_a = ["--connect", "tcp/127.0.0.1:7447"]
    sim = A.lmsim("sim", *on_a, "--seed", "4", name="sim")
    filt = B.lmsim("filter", "--type", "ekf_slam", "--connect", f"tcp/{A.addr}:7447", name="filter")
    filt.wait_log("initialised at pose", 30)
    obs = A.start([sys.executable, "-c", OBSERVER, str(steps), "ekf_slam", *on_a], "observer")
    obs.wait_log("observer ready", 30)
    traj = A.lmsim("trajectory", *on_a, "--steps", str(steps), "--fast", "--seed", "4", name="trajectory")
    if cut_at is not None:
        obs.wait_log(f"filter at step {cut_at}", 60)
        B.link_down()
        time.sleep(cut_s)  # the partition itself, not a wait for an event
        B.link_up()
    assert traj.wait(120) == 0, traj.log()
    out = obs.wait_log(lambda log: "final " in log, 90, "the filter's last state")
    stall = float(out.split("max stall ")[1].split(" s")[0])
    final = out.split("final ")[1].split()[0]
    for p in (obs, filt, sim, router):
        p.stop()
    return final, stall, filt.log()


def test_a_remote_filter_cut_off_for_5_s_recovers_and_ends_identical(two_hosts: TwoHosts) -> None:  # noqa: F811
    A, B = two_hosts.a, two_hosts.b
    steps = 4000
    clean, _, _ = _partition_run(A, B, steps, None)
    final, stall, log = _partition_run(A, B, steps, 1000)
    print(f"--- partition of B for 5 s: the sim stood still {stall:.2f} s at most")
    assert final == clean, log[-3000:]  # bit-identical final estimate
    assert stall < 1.0, f"the simulation stalled {stall:.2f} s"
    assert f"processed {steps} steps" in log and " 0 gap(s)" in log.split(f"processed {steps} steps")[-1][:30], log


def test_a_goal_from_b_is_answered_by_the_planner_on_a(two_hosts: TwoHosts, tmp_path: Path) -> None:  # noqa: F811
    """goal_demo on A (`--listen tcp/0.0.0.0:7447`), `lmsim goal` on B: the planner's answer crosses back."""
    A, B = two_hosts.a, two_hosts.b
    demo = A.lmsim("demo", "--config", "goal_demo.toml", "--headless", "--steps", "1000000", "--seed", "1",
                   "--after-goals", "run", "--out", str(tmp_path / "goal"), "--listen", "tcp/0.0.0.0:7447", name="demo")
    demo.wait_log("idle: waiting for a goal", 60)
    on_b = ["--connect", f"tcp/{A.addr}:7447"]
    off = B.run_lmsim("goal", "50", "0", *on_b, timeout=60)
    assert off.returncode == 1 and "the planner rejected the goal: goal (50.00, 0.00) is off the map" in off.stderr, \
        off.stderr
    ok = B.run_lmsim("goal", "3", "-7", *on_b, timeout=60)
    assert ok.returncode == 0 and "the planner took goal (3.00, -7.00): accepted" in ok.stderr, ok.stderr
    demo.wait_log("following a", 30)
    assert demo.stop(timeout=10) == 0, demo.log()
