"""Does a paused Zenoh session get its producers back? (docs/faults.md#a-loaded-machine)

A router, two publishers (peers, 20 kB samples put blocking at ~500 Hz, so queues fill at once) and a
subscriber in peer or client mode, each its own process on loopback. The subscriber is stopped (SIGSTOP) for
``--pause`` s, long enough for the publishers' blocked links to it to be closed (``wait_before_close`` 2 s
here), then continued; the trial measures how long until it receives from both publishers again (or LOST
after ``--window`` s). Trials of the variants are interleaved so they share the machine's load.

    python benchmarks/peer_pause.py --trials 10 --variants peer client
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import statistics
import struct
import subprocess
import sys
import time
from pathlib import Path

BLOCK_CLOSE_US = 2_000_000


def _conf(mode: str, connect: list[str], listen: list[str]):
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close", str(BLOCK_CLOSE_US))
    c.insert_json5("connect/retry", json.dumps({"period_init_ms": 250, "period_max_ms": 1000,
                                                "period_increase_factor": 2}))
    return c


def member(role: str, endpoint: str, mode: str, out: str) -> None:
    """One process of a trial: ``router``, ``pub1``/``pub2`` or ``sub`` (writes to ``out`` the newest send time
    it received from each publisher)."""
    import zenoh

    if role == "router":
        with zenoh.open(_conf("router", [], [endpoint])):
            signal.sigwait({signal.SIGTERM})
        return
    if role.startswith("pub"):
        with zenoh.open(_conf("peer", [endpoint], ["tcp/127.0.0.1:0"])) as s:
            pub = s.declare_publisher(f"pause/{role}", congestion_control=zenoh.CongestionControl.BLOCK)
            pad = b"x" * 20_000
            while True:
                pub.put(struct.pack("<d", time.time()) + pad)  # when it was sent: what came after the pause
                time.sleep(0.002)
    got = {"pause/pub1": 0.0, "pause/pub2": 0.0}  # the newest send time received from each

    def on_sample(sample) -> None:
        k = str(sample.key_expr)
        got[k] = max(got[k], struct.unpack_from("<d", sample.payload.to_bytes())[0])

    with zenoh.open(_conf(mode, [endpoint], ["tcp/127.0.0.1:0"] if mode == "peer" else [])) as s:
        s.declare_subscriber("pause/*", on_sample)
        while True:
            time.sleep(0.2)
            tmp = out + ".tmp"
            Path(tmp).write_text(json.dumps(got))
            os.replace(tmp, out)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _counts(path: Path) -> dict[str, float] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _wait(cond, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.1)
    return False


def trial(mode: str, pause: float, window: float, tmp: Path) -> float | None:
    """Seconds from SIGCONT until the subscriber receives, from each publisher, a sample sent after it; None: not
    within ``window``."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    out = tmp / f"sub-{mode}-{time.monotonic_ns()}.json"

    def start(role: str) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, __file__, "--member", role, endpoint, mode, str(out)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)

    procs = [start("router")]
    try:
        time.sleep(1.0)  # the router listens (a peer that connects earlier retries, but not for this trial)
        sub = start("sub")
        procs += [sub, start("pub1"), start("pub2")]
        if not _wait(lambda: (c := _counts(out)) is not None and min(c.values()) > 0, 60):
            raise RuntimeError("the subscriber never received from both publishers")
        time.sleep(3.0)  # running for a while first, as a node would be (its links settled)
        os.kill(sub.pid, signal.SIGSTOP)
        time.sleep(pause)  # the pause under test, not a wait for an event
        t_cont = time.time()
        os.kill(sub.pid, signal.SIGCONT)
        t0 = time.monotonic()
        ok = _wait(lambda: min((_counts(out) or {"": 0.0}).values()) > t_cont, window)
        return time.monotonic() - t0 if ok else None
    finally:
        for p in procs:
            try:
                os.killpg(p.pid, signal.SIGCONT)
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait()
        out.unlink(missing_ok=True)


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--member":
        member(*sys.argv[2:6])
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--variants", nargs="+", choices=("peer", "client"), default=["peer", "client"])
    ap.add_argument("--pause", type=float, default=7.0, help="seconds stopped (> the 2 s before a blocked link closes)")
    ap.add_argument("--window", type=float, default=8.0, help="seconds after SIGCONT to get both publishers back")
    a = ap.parse_args()
    tmp = Path(os.environ.get("TMPDIR", "/tmp"))
    res: dict[str, list[float | None]] = {v: [] for v in a.variants}
    for i in range(a.trials):
        for v in a.variants:  # interleaved: the variants share the machine's load
            r = trial(v, a.pause, a.window, tmp)
            res[v].append(r)
            print(f"trial {i + 1} {v}: " + (f"back in {r:.1f} s" if r is not None else f"LOST ({a.window:.0f} s)"),
                  flush=True)
    for v, rs in res.items():
        back = [r for r in rs if r is not None]
        med = f", median {statistics.median(back):.1f} s" if back else ""
        print(f"{v}: back within {a.window:.0f} s in {len(back)} of {len(rs)}{med}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
