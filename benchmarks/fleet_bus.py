"""A fleet over the bus: robot-steps per second of ``lmsim fleet`` with one tour and one filter process per robot.

    python benchmarks/fleet_bus.py [--robots 4 8] [--steps 1000] [--filter ekf_slam] [--port 23100]

Per fleet size: a router on ``--port`` (loopback), ``lmsim fleet --robots N``, N ``lmsim filter --robot K``
processes, and once every filter is up N ``lmsim trajectory --robot K --fast --follow <filter>`` processes. The
clock runs from the first state past step 0 any filter publishes to the last robot's state of the last step (as
a raw Zenoh subscriber in this process sees them): robot-steps/s = N * (steps - 1) / that time. Every robot's
states are then checked bit for bit against the same fleet run in-process (LocalBus), so the figure counts only
complete, correct runs. All processes are stopped by PID.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from lmsim_zenoh.core.options import from_table
from lmsim_zenoh.runtime.node import LocalBus
from lmsim_zenoh.runtime.registry import definition
from lmsim_zenoh.wire import protocol as P


def _node(cmd: str, table: dict):
    d = definition(cmd)
    return d, from_table(d.options_type(table), table)


def in_process(n: int, steps: int, seed: int, kind: str) -> dict[int, list[P.FilterState]]:
    """Every robot's states of the same fleet, tours and filters on a LocalBus."""
    bus = LocalBus()
    keys = {P.robot_key(f"{P.FILTER_STATE}/{kind}", k): k for k in range(n)}
    states: dict[int, list[P.FilterState]] = {k: [] for k in range(n)}
    bus.taps.append(lambda key, m: states[keys[key]].append(m) if key in keys else None)
    bus.add_node(*_node("fleet", {"robots": n, "seed": seed}))
    for k in range(n):
        bus.add_node(*_node("filter", {"type": kind, "robot": k}))
        bus.add_node(*_node("trajectory", {"steps": steps, "fast": True, "seed": seed, "robot": k}))
    bus.run(until=lambda: all(s and s[-1].step >= steps for s in states.values()))
    return states


def same(a: P.FilterState, b: P.FilterState) -> bool:
    return (a.step == b.step and a.pose.tobytes() == b.pose.tobytes() and a.pose_cov.tobytes() == b.pose_cov.tobytes()
            and a.landmarks.tobytes() == b.landmarks.tobytes() and a.landmark_cov.tobytes() == b.landmark_cov.tobytes())


class Procs:
    def __init__(self, tmp: Path) -> None:
        self.tmp, self.procs = tmp, []

    def start(self, name: str, *args: str) -> subprocess.Popen:
        with open(self.tmp / f"{name}.log", "w") as fh:
            p = subprocess.Popen([sys.executable, "-m", "lmsim_zenoh", *args], stdout=fh, stderr=subprocess.STDOUT,
                                 stdin=subprocess.DEVNULL, start_new_session=True)
        self.procs.append(p)
        return p

    def stop_all(self) -> None:
        for p in self.procs:  # only the processes started here, by PID
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)


def wait_port(port: int, timeout: float = 20.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise TimeoutError(f"nothing listens on port {port}")


def until(cond, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise TimeoutError(f"timed out waiting for {what}")
        time.sleep(0.05)


def one_fleet(n: int, steps: int, seed: int, kind: str, port: int, tmp: Path) -> dict:
    ep = f"tcp/127.0.0.1:{port}"
    procs = Procs(tmp)
    keys = [P.robot_key(f"{P.FILTER_STATE}/{kind}", k) for k in range(n)]
    lock = threading.Lock()
    got: dict[str, list[tuple[float, bytes]]] = {k: [] for k in keys}

    def on_sample(sample: zenoh.Sample) -> None:
        k = str(sample.key_expr)
        if k in got:
            with lock:
                got[k].append((time.monotonic(), sample.payload.to_bytes()))

    def last_step(k: str) -> int:
        with lock:
            tail = got[k][-1][1] if got[k] else None
        return P.decode(k, tail).step if tail is not None else -1

    try:
        procs.start("router", "router", "--listen", ep)
        wait_port(port)
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([ep]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        session = zenoh.open(conf)
        sub = session.declare_subscriber("**/filter/state/*", on_sample)
        procs.start("fleet", "fleet", "--connect", ep, "--robots", str(n), "--seed", str(seed))
        for k in range(n):
            procs.start(f"filter{k}", "filter", "--connect", ep, "--type", kind, "--robot", str(k))
        until(lambda: all(last_step(k) >= 0 for k in keys), 120, "every filter's first state")
        tours = [procs.start(f"tour{k}", "trajectory", "--connect", ep, "--robot", str(k), "--steps", str(steps),
                             "--fast", "--seed", str(seed), "--follow", kind) for k in range(n)]
        until(lambda: all(last_step(k) >= steps for k in keys), 600, "every filter's last step")
        codes = [t.wait(60) for t in tours]
        sub.undeclare()
        session.close()
    finally:
        procs.stop_all()
    states = {k: [(t, P.decode(k, p)) for t, p in got[k]] for k in keys}
    t0 = min(t for k in keys for t, s in states[k] if s.step >= 1)
    t1 = max(min(t for t, s in states[k] if s.step == steps) for k in keys)
    want = in_process(n, steps, seed, kind)
    identical = True
    for r in range(n):
        by_step = {s.step: s for _, s in states[keys[r]]}
        identical &= sorted(by_step) == list(range(steps + 1)) and all(same(by_step[w.step], w) for w in want[r])
    return {"robots": n, "steps": steps, "wall_s": t1 - t0, "robot_steps_per_s": n * (steps - 1) / (t1 - t0),
            "tours_exit": codes, "bit_identical_to_inproc": identical}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, nargs="+", default=[4, 8])
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--filter", default="ekf_slam")
    ap.add_argument("--port", type=int, default=23100, help="the router's port (one per fleet size, upwards)")
    a = ap.parse_args(argv)
    print(f"load average before: {os.getloadavg()[0]:.1f}", flush=True)
    for i, n in enumerate(a.robots):
        with tempfile.TemporaryDirectory(prefix="lmsim-fleet-bus-") as tmp:
            r = one_fleet(n, a.steps, a.seed, a.filter, a.port + i, Path(tmp))
        print(json.dumps({**r, "load_avg_1min": round(os.getloadavg()[0], 1)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
