"""``lmsim nodes``: list the running nodes from their liveliness tokens.

Each line is ``NAME HOST PID`` (and the namespace with --all-namespaces).
"""

from __future__ import annotations

import argparse
import logging

from lmsim_zenoh import protocol as P
from lmsim_zenoh.bus import Bus, bus_config_from_args

log = logging.getLogger("lmsim.nodes")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--timeout", type=float, default=1.0, help="seconds to wait for answers; default %(default)s")
    p.add_argument("--all-namespaces", action="store_true", help="list nodes in every namespace")


def run(args: argparse.Namespace) -> int:
    with Bus(bus_config_from_args(args), "nodes", log) as bus:
        import time

        time.sleep(min(0.5, args.timeout))  # let the session learn its neighbours' tokens
        keys = bus.list_nodes(args.timeout, args.all_namespaces)
    rows = []
    for k in keys:
        head, _, tail = k.partition(P.NODES + "/")
        parts = tail.split("/")
        if len(parts) >= 3:
            ns = head.rstrip("/") or "-"
            rows.append((ns, "/".join(parts[:-2]), parts[-2], parts[-1]))
    if not rows:
        print("no nodes found")
        return 1
    for ns, name, host, pid in sorted(rows):
        print(f"{name:24s} {host:20s} {pid:>8s}" + (f"  {ns}" if args.all_namespaces else ""))
    return 0
