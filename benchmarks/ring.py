"""The transport limit: a bare ring of three Python processes passing one msgpack message around with
Zenoh (each subscribes to its key and publishes to the next; one message in flight).

    python benchmarks/ring.py --loops 3000            # peer links, then every hop through a router
    python benchmarks/ring.py --cpu 1                 # the three members on CPU 1 only
    python benchmarks/ring.py --touch-mb 4            # each member reads 4 MB before each put (cold caches)
    python benchmarks/ring.py --sized --loops 5000    # the loop's sizes, as the dora-rs ring (dora_ring.py)

Prints loops/s, the time per hop (a loop / 3) and the hop's latency (put -> decoded, p50) for each
topology; ``loops_per_s`` and ``ring_stats`` are importable.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import msgpack
import numpy as np
import zenoh

from lmsim_zenoh.runtime.bus import free_tcp_port

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from dora_ring import ROLES, message, sized_next


def _conf(mode: str, connect: list[str], listen: list[str]) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("listen/endpoints", json.dumps(listen))
    return c


def member(i: int, router: str, routed: bool, loops: int, cpu: int | None = None, touch_mb: float = 0.0,
           sized: bool = False) -> None:
    """Ring member i: takes ring/i, puts ring/(i+1)%3; member 0 starts and times the loops, and the hops it
    receives (the sender's put -> decoded here, one clock per machine). With ``cpu``, the member runs on that
    CPU only (set before Zenoh starts its threads, which inherit it); with ``touch_mb``, it reads that much
    memory before each put (not timed in the hop), as a node's step evicts the caches a hop then runs in. With
    ``sized``, member i puts dora_ring's message of role i (sim, filter, planner: ~60/400/60 bytes)."""
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})
    work = np.ones(int(touch_mb * (1 << 20) / 8)) if touch_mb > 0 else None
    with zenoh.open(_conf("client" if routed else "peer", [router], [] if routed else ["tcp/127.0.0.1:0"])) as s:
        pub = s.declare_publisher(f"ring/{(i + 1) % 3}", congestion_control=zenoh.CongestionControl.BLOCK)
        done = []
        t = {}
        hops: list[int] = []

        def cb(sample: zenoh.Sample) -> None:
            if sized:
                m, nxt = sized_next(ROLES[i], sample.payload.to_bytes())
            else:
                m = msgpack.unpackb(sample.payload.to_bytes())
            t_dec = time.monotonic_ns()
            if i == 0:
                if m["n"] >= 10:
                    hops.append(t_dec - m["ts"])
                if m["n"] == 10:
                    t["0"] = time.perf_counter()
                if m["n"] >= loops + 10:
                    done.append(time.perf_counter())
                    return
                m["n"] += 1
            if work is not None:
                work.sum()
            if sized:
                pub.put(nxt if i else message(ROLES[0], m["n"], time.monotonic_ns()))
                return
            m["ts"] = time.monotonic_ns()
            pub.put(msgpack.packb(m))

        sub = s.declare_subscriber(f"ring/{i}", cb)
        if i == 0:
            while not pub.matching_status.matching:
                time.sleep(0.01)
            time.sleep(0.5)  # the others' subscriptions propagate
            pub.put(message(ROLES[0], 0, time.monotonic_ns()) if sized else
                    msgpack.packb({"v": 1, "n": 0, "ts": time.monotonic_ns(), "pad": [0.0] * 8}))
            while not done:
                time.sleep(0.005)
            print(json.dumps({"loops_per_s": loops / (done[0] - t["0"]), "hop_us": statistics.median(hops) / 1e3}),
                  flush=True)
        else:
            sys.stdin.read()  # until member 0's parent closes our stdin
        sub.undeclare()


def loops_per_s(routed: bool, loops: int = 3000, cpu: int | None = None) -> float:
    """Loops/s of the ring (through the router or peer links), its members on CPU ``cpu`` only if given."""
    return ring_stats(routed, loops, cpu)["loops_per_s"]


def ring_stats(routed: bool, loops: int = 3000, cpu: int | None = None, touch_mb: float = 0.0,
               sized: bool = False) -> dict:
    """``loops_per_s`` and ``hop_us`` (p50 of put -> decoded) of the ring; see :func:`member`."""
    port = free_tcp_port()
    pin = ([] if cpu is None else ["--cpu", str(cpu)]) + (["--touch-mb", str(touch_mb)] if touch_mb else []) \
        + (["--sized"] if sized else [])
    ep = f"tcp/127.0.0.1:{port}"
    with zenoh.open(_conf("router", [], [ep])):
        others = [subprocess.Popen([sys.executable, __file__, "--member", str(i), "--router", ep, "--loops",
                                    str(loops)] + (["--routed"] if routed else []) + pin, stdin=subprocess.PIPE)
                  for i in (1, 2)]
        try:
            time.sleep(0.5)
            r = subprocess.run([sys.executable, __file__, "--member", "0", "--router", ep, "--loops", str(loops)]
                               + (["--routed"] if routed else []) + pin, capture_output=True, text=True,
                               timeout=300)
            return json.loads(r.stdout.strip().splitlines()[-1])
        finally:
            for p in others:
                p.stdin.close()
                p.wait(10)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--member", type=int, default=None)
    ap.add_argument("--router", default="")
    ap.add_argument("--routed", action="store_true")
    ap.add_argument("--loops", type=int, default=3000)
    ap.add_argument("--cpu", type=int, default=None, help="every member on this CPU only")
    ap.add_argument("--touch-mb", type=float, default=0.0, help="each member reads this many MB before each put")
    ap.add_argument("--sized", action="store_true", help="the loop's message sizes (~60/400/60 bytes)")
    a = ap.parse_args()
    if a.member is not None:
        member(a.member, a.router, a.routed, a.loops, a.cpu, a.touch_mb, a.sized)
        return 0
    for routed in (False, True):
        st = ring_stats(routed, a.loops, a.cpu, a.touch_mb, a.sized)
        where = ("" if a.cpu is None else f", members on CPU {a.cpu}") + \
            (f", {a.touch_mb:g} MB read before each put" if a.touch_mb else "")
        print(f"ring {'through the router' if routed else 'peer links'}{where}: {st['loops_per_s']:.0f} loops/s, "
              f"{1e6 / st['loops_per_s'] / 3:.0f} us per loop / 3, hop (put -> decoded) p50 {st['hop_us']:.0f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
