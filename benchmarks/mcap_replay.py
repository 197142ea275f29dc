"""Recording and replay figures, in one run: MCAP size, recording overhead, replay speed, bit-identity.

For each repeat (seeds S, S+1, ...), alternately:

* ``lmsim demo --headless --steps N`` without and with ``--mcap FILE``: steps/s of each (the baseline
  and the recording's cost), the file's size per 1000 steps, and the same messages written without
  the msgpack channels (what ``lmsim record --json-only`` keeps);
* ``lmsim replay FILE --fast --keys 'sim/**'`` into one fresh ``lmsim filter --type ekf_slam`` on a
  router of its own: steps/s from the replay's start to the filter's state of the last step, and
  whether every state equals the recorded one byte for byte.

Prints the medians, the ratios against the live headless run of the same repeat, and the ``mcap``
package's summary of the last recording.

    python benchmarks/mcap_replay.py --repeats 3 --steps 2000
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from lmsim_zenoh.runtime.bus import free_tcp_port
from lmsim_zenoh.tools import mcap_io as M
from lmsim_zenoh.wire import protocol as P

log = logging.getLogger("bench.mcap")
LMSIM = [sys.executable, "-m", "lmsim_zenoh"]


def demo(steps: int, seed: int, out: Path, mcap: Path | None, timeout: float) -> dict:
    argv = [*LMSIM, "demo", "--headless", "--steps", str(steps), "--seed", str(seed), "--out", str(out),
            "--log-level", "warning"] + (["--mcap", str(mcap)] if mcap else [])
    p = subprocess.run(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=timeout)
    if p.returncode != 0:
        raise RuntimeError(f"demo failed ({p.returncode}):\n{p.stdout[-2000:]}")
    return json.loads((out / "summary.json").read_text())


def _wait_line(path: Path, needle: str, timeout: float) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if path.exists() and needle in path.read_text(errors="replace"):
            return
        time.sleep(0.02)
    raise RuntimeError(f"timed out waiting for {needle!r} in {path}")


def _wait_port(port: int, timeout: float) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise RuntimeError(f"nothing listens on port {port}")


class States:
    """filter/state/ekf_slam payloads as they arrive (a raw client session on the router)."""

    def __init__(self, endpoint: str) -> None:
        c = zenoh.Config()
        c.insert_json5("mode", '"client"')
        c.insert_json5("connect/endpoints", json.dumps([endpoint]))
        c.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(c)
        self.lock = threading.Lock()
        self.payloads: dict[int, bytes] = {}
        self.t_first: float | None = None  # step 1's state
        self.t_last: float | None = None
        self.steps = 0
        self.sub = self.session.declare_subscriber("filter/state/ekf_slam", self._cb)

    def _cb(self, sample) -> None:
        b = sample.payload.to_bytes()
        step = P.decode("filter/state/ekf_slam", b).step
        with self.lock:
            self.payloads[step] = b
            if step == 1:
                self.t_first = time.monotonic()
            if step >= self.steps:
                self.t_last = time.monotonic()

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def replay_into_filter(mcap: Path, steps: int, tmp: Path, timeout: float) -> tuple[float, float, int, int]:
    """(steps/s from step 1 to the last, the same from the replay's launch, states equal to the recording's,
    states recorded) of one replay --fast into a new filter."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    procs: list[subprocess.Popen] = []

    def start(name: str, *args: str) -> Path:
        logf = tmp / f"{name}.log"
        with open(logf, "w") as fh:
            procs.append(subprocess.Popen([*LMSIM, *args], stdout=fh, stderr=subprocess.STDOUT,
                                          stdin=subprocess.DEVNULL, start_new_session=True))
        return logf

    states = None
    try:
        start("router", "router", "--listen", endpoint)
        _wait_port(int(endpoint.rsplit(":", 1)[1]), timeout)
        states = States(endpoint)
        states.steps = steps
        flog = start("filter", "filter", "--type", "ekf_slam", "--connect", endpoint)
        _wait_line(flog, "waiting for sim/truth/init", timeout)
        time.sleep(0.5)  # the subscriptions reach the router
        t0 = time.monotonic()
        start("replay", "replay", str(mcap), "--fast", "--keys", "sim/**", "--linger", "30", "--connect", endpoint)
        end = t0 + timeout
        while states.t_last is None and time.monotonic() < end:
            time.sleep(0.005)
        if states.t_last is None:
            raise RuntimeError("the filter did not reach the last step")
        rate = (steps - 1) / (states.t_last - states.t_first)
        launch_rate = steps / (states.t_last - t0)
        recorded = {P.decode(r.key, r.payload).step: r.payload for r in M.read_messages(mcap)
                    if r.key == "filter/state/ekf_slam"}
        with states.lock:
            same = sum(states.payloads.get(s) == p for s, p in recorded.items())
        return rate, launch_rate, same, len(recorded)
    finally:
        if states is not None:
            states.close()
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=120.0)
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    fig: dict[str, list[float]] = {"live": [], "live_mcap": [], "replay": [], "replay_launch": [], "kb_per_1000": [],
                                   "kb_per_1000_json_only": []}
    identical = []
    with tempfile.TemporaryDirectory(prefix="lmsim-mcap-bench-") as tmpd:
        tmp = Path(tmpd)
        for i in range(a.repeats):
            seed = a.seed + i
            plain = demo(a.steps, seed, tmp / f"plain{i}", None, a.timeout)
            mcap = tmp / f"rec{i}" / "run.mcap"
            (tmp / f"rec{i}").mkdir()
            rec = demo(a.steps, seed, tmp / f"rec{i}", mcap, a.timeout)
            json_only = tmp / f"rec{i}" / "json_only.mcap"
            with M.McapWriter(json_only, keep_msgpack=False, flush_s=None) as w:
                for r in M.read_messages(mcap):
                    w.write(r.key, r.payload, recv_ns=r.log_time)
            rdir = tmp / f"replay{i}"
            rdir.mkdir()
            rate, launch_rate, same, total = replay_into_filter(mcap, a.steps, rdir, a.timeout)
            fig["replay_launch"].append(launch_rate)
            fig["live"].append(plain["steps_per_s"])
            fig["live_mcap"].append(rec["steps_per_s"])
            fig["replay"].append(rate)
            fig["kb_per_1000"].append(mcap.stat().st_size / 1024 / a.steps * 1000)
            fig["kb_per_1000_json_only"].append(json_only.stat().st_size / 1024 / a.steps * 1000)
            identical.append((same, total))
            log.info("seed %d: live %.0f steps/s, live recording %.0f, replay --fast into ekf_slam %.0f; "
                     "%.0f KiB per 1000 steps (JSON only %.0f); %d/%d states bit-identical", seed, plain["steps_per_s"],
                     rec["steps_per_s"], rate, fig["kb_per_1000"][-1], fig["kb_per_1000_json_only"][-1], same, total)
        s = M.summarize(mcap)
    med = {k: statistics.median(v) for k, v in fig.items()}
    log.info("medians over %d runs of %d steps: live %.0f steps/s, with --mcap %.0f (ratio %.2f), replay --fast "
             "into one filter %.0f from step 1 (ratio to live %.2f; %.0f counting the replay's start-up); "
             "%.0f KiB per 1000 steps, %.0f without the msgpack channels",
             a.repeats, a.steps, med["live"], med["live_mcap"], med["live_mcap"] / med["live"], med["replay"],
             med["replay"] / med["live"], med["replay_launch"], med["kb_per_1000"], med["kb_per_1000_json_only"])
    log.info("bit-identical filter/state/ekf_slam: %s", ", ".join(f"{x}/{n}" for x, n in identical))
    log.info("mcap summary of the last recording: %d messages, %d chunks, %d channels", s.messages, s.chunks,
             len(s.channels))
    for topic, enc, schema, n in s.channels:
        log.info("  %-32s %-8s %-28s %6d", topic, enc, schema, n)
    return 0 if all(x == n for x, n in identical) else 1


if __name__ == "__main__":
    sys.exit(main())
