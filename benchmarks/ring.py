"""The transport limit: a bare ring of three Python processes passing one msgpack message around with
Zenoh (each subscribes to its key and publishes to the next; one message in flight).

    python benchmarks/ring.py --loops 3000            # peer links, then every hop through a router
    python benchmarks/ring.py --cpu 1                 # the three members on CPU 1 only

Prints loops/s and the time per hop for each topology; ``loops_per_s(routed)`` is importable.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import msgpack
import zenoh

from lmsim_zenoh.bus import free_tcp_port


def _conf(mode: str, connect: list[str], listen: list[str]) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("listen/endpoints", json.dumps(listen))
    return c


def member(i: int, router: str, routed: bool, loops: int, cpu: int | None = None) -> None:
    """Ring member i: takes ring/i, puts ring/(i+1)%3; member 0 starts and times the loops. With ``cpu``, the
    member runs on that CPU only (set before Zenoh starts its threads, which inherit it)."""
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})
    with zenoh.open(_conf("client" if routed else "peer", [router], [] if routed else ["tcp/127.0.0.1:0"])) as s:
        pub = s.declare_publisher(f"ring/{(i + 1) % 3}", congestion_control=zenoh.CongestionControl.BLOCK)
        done = []
        t = {}

        def cb(sample: zenoh.Sample) -> None:
            m = msgpack.unpackb(sample.payload.to_bytes())
            if i == 0:
                if m["n"] == 10:
                    t["0"] = time.perf_counter()
                if m["n"] >= loops + 10:
                    done.append(time.perf_counter())
                    return
                m["n"] += 1
            pub.put(msgpack.packb(m))

        sub = s.declare_subscriber(f"ring/{i}", cb)
        if i == 0:
            while not pub.matching_status.matching:
                time.sleep(0.01)
            time.sleep(0.5)  # the others' subscriptions propagate
            pub.put(msgpack.packb({"v": 1, "n": 0, "pad": [0.0] * 8}))
            while not done:
                time.sleep(0.005)
            print(json.dumps({"loops_per_s": loops / (done[0] - t["0"])}), flush=True)
        else:
            sys.stdin.read()  # until member 0's parent closes our stdin
        sub.undeclare()


def loops_per_s(routed: bool, loops: int = 3000, cpu: int | None = None) -> float:
    """Loops/s of the ring (through the router or peer links), its members on CPU ``cpu`` only if given."""
    port = free_tcp_port()
    pin = [] if cpu is None else ["--cpu", str(cpu)]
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
            return json.loads(r.stdout.strip().splitlines()[-1])["loops_per_s"]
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
    a = ap.parse_args()
    if a.member is not None:
        member(a.member, a.router, a.routed, a.loops, a.cpu)
        return 0
    for routed in (False, True):
        lps = loops_per_s(routed, a.loops, a.cpu)
        where = "" if a.cpu is None else f", members on CPU {a.cpu}"
        print(f"ring {'through the router' if routed else 'peer links'}{where}: {lps:.0f} loops/s, "
              f"{1e6 / lps / 3:.0f} us per hop")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
