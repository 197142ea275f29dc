"""A filter process written from schemas/ alone: no import of lmsim_zenoh.

It is dead reckoning with covariance propagation (the same model as the
``naive`` filter), but it could be anything, in any language with a Zenoh
binding and msgpack. Run it next to a simulation:

    python docs/examples/foreign_filter.py --connect tcp/127.0.0.1:7447 --name foreign

On another machine, ``--connect tcp/A:7447`` (A runs ``lmsim router --listen tcp/0.0.0.0:7447`` or
``lmsim demo --listen tcp/0.0.0.0:7447``). Like the ``lmsim`` nodes it is a Zenoh peer when the
endpoint is on this machine and a client of the router otherwise: Zenoh routers do not relay between
peers, and a peer listening on loopback only meets the peers of its own machine.

What it relies on (see schemas/):
  * NS/sim/truth/init  (latched: ask for history) -> initial pose, dt, noise sigmas
  * NS/sim/meas        -> one message per step: step, t, cmd = [fwd, ang] executed
  * publishes NS/filter/state/<name> with step, t, filter, pose, pose_cov (9),
    ids, landmarks, landmark_cov (empty here), "v": 1
  * a liveliness token NS/lmsim/nodes/<name>/<host>/<pid>, so `lmsim nodes`
    lists it and launch files can wait for it.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import math
import os
import queue
import signal
import socket
import sys
import time

import msgpack
import zenoh
import zenoh.ext as zx


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--connect", default=os.environ.get("LMSIM_CONNECT", "tcp/127.0.0.1:7447"))
    ap.add_argument("--namespace", default=os.environ.get("LMSIM_NAMESPACE", ""))
    ap.add_argument("--name", default=os.environ.get("LMSIM_NODE_NAME", "foreign"))
    ap.add_argument("--mode", choices=("peer", "client"), default=os.environ.get("LMSIM_MODE") or None,
                    help="default: peer when --connect is on this machine, else client")
    ap.add_argument("--listen", default=os.environ.get("LMSIM_LISTEN") or None,
                    help="peer: endpoint to listen on (default tcp/127.0.0.1:0, loopback only)")
    a = ap.parse_args()
    ns = a.namespace.strip("/")
    key = (lambda k: f"{ns}/{k}") if ns else (lambda k: k)
    mode = a.mode or ("peer" if a.listen or is_local(a.connect) else "client")

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("connect/endpoints", json.dumps([a.connect]))
    if mode == "peer":
        conf.insert_json5("listen/endpoints", json.dumps([a.listen or "tcp/127.0.0.1:0"]))
    else:
        conf.insert_json5("connect/timeout_ms", "2000")  # wait for the router, in bounded attempts
    conf.insert_json5("scouting/multicast/enabled", "false")
    inbox: queue.Queue = queue.Queue()
    stopping = []
    signal.signal(signal.SIGTERM, lambda *_: (stopping.append(1), inbox.put(None)))

    while True:  # a client whose router is not up yet retries, saying so
        try:
            session = zenoh.open(conf)
            break
        except zenoh.ZError as e:
            if stopping:
                return 0
            print(f"foreign_filter: cannot reach {a.connect} ({e}); retrying", file=sys.stderr, flush=True)
            time.sleep(3.0)
    with session as s:
        init_sub = zx.declare_advanced_subscriber(
            s, key("sim/truth/init"), lambda smp: inbox.put(("init", smp.payload.to_bytes())),
            history=zx.HistoryConfig(detect_late_publishers=True, max_samples=1))
        meas_sub = s.declare_subscriber(key("sim/meas"), lambda smp: inbox.put(("meas", smp.payload.to_bytes())))
        pub = s.declare_publisher(key(f"filter/state/{a.name}"), congestion_control=zenoh.CongestionControl.BLOCK)
        token = s.liveliness().declare_token(key(f"lmsim/nodes/{a.name}/{socket.gethostname()}/{os.getpid()}"))
        x = P = None
        sf = sa = 0.0
        try:
            while (item := inbox.get()) is not None:
                kind, payload = item
                try:
                    d = msgpack.unpackb(payload)
                except Exception:
                    continue  # not ours to crash on
                if not isinstance(d, dict) or d.get("v") != 1:
                    continue
                if kind == "init" and x is None:
                    x = [float(v) for v in d["pose"]]
                    P = [[0.0] * 3 for _ in range(3)]
                    noise = d.get("noise") or {"sigma_fwd": 0.01, "sigma_ang": 0.001}
                    sf, sa = noise["sigma_fwd"], noise["sigma_ang"]
                    publish(pub, a.name, 0, 0.0, x, P)
                elif kind == "meas" and x is not None:
                    fwd, ang = d["cmd"]
                    if fwd == 0 and ang == 0:  # a stop: the vehicle stood still, no process noise
                        publish(pub, a.name, d["step"], d["t"], x, P)
                        continue
                    c, s_ = math.cos(x[2]), math.sin(x[2])
                    F = [[1, 0, -fwd * s_], [0, 1, fwd * c], [0, 0, 1]]
                    G = [[c, 0], [s_, 0], [0, 1]]
                    V = [[sf * sf, 0], [0, sa * sa]]
                    P = add(mul(mul(F, P), tr(F)), mul(mul(G, V), tr(G)))
                    x = [x[0] + fwd * c, x[1] + fwd * s_, (x[2] + ang + math.pi) % (2 * math.pi) - math.pi]
                    publish(pub, a.name, d["step"], d["t"], x, P)
        except KeyboardInterrupt:
            pass
        token.undeclare()
        meas_sub.undeclare()
        init_sub.undeclare()
    return 0


def is_local(endpoint: str) -> bool:
    """tcp/127.0.0.1:7447, tcp/localhost:7447, tcp/[::1]:7447, tcp/0.0.0.0:7447: an endpoint on this machine."""
    host = endpoint.split("/", 1)[-1].split("#")[0].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return False  # a host name: assume another machine
    return ip.is_loopback or ip.is_unspecified


def publish(pub, name, step, t, x, P) -> None:
    pub.put(msgpack.packb({"v": 1, "step": step, "t": t, "filter": name, "pose": x,
                           "pose_cov": [v for row in P for v in row], "ids": [], "landmarks": [],
                           "landmark_cov": []}))


def mul(A, B):
    return [[sum(A[i][k] * B[k][j] for k in range(len(B))) for j in range(len(B[0]))] for i in range(len(A))]


def tr(A):
    return [list(r) for r in zip(*A, strict=True)]


def add(A, B):
    return [[a + b for a, b in zip(ra, rb, strict=True)] for ra, rb in zip(A, B, strict=True)]


if __name__ == "__main__":
    raise SystemExit(main())
