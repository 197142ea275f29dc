"""``lmsim nodes``: list the running nodes from their liveliness tokens.

Each line is ``NAME HOST PID`` (and the namespace with --all-namespaces).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

from lmsim_zenoh.core.options import opt
from lmsim_zenoh.runtime.bus import Bus, BusConfig
from lmsim_zenoh.runtime.node import Tool
from lmsim_zenoh.wire import protocol as P

log = logging.getLogger("lmsim.nodes")


@dataclass(frozen=True)
class NodesOptions:
    timeout: float = opt(1.0, "seconds to wait for answers")
    all_namespaces: bool = opt(False, "list nodes in every namespace")


def run(o: NodesOptions, bc: BusConfig) -> int:
    with Bus(bc, "nodes", log) as bus:
        time.sleep(min(0.5, o.timeout))  # let the session learn its neighbours' tokens
        keys = bus.list_nodes(o.timeout, o.all_namespaces)
    rows = []
    for k in keys:
        head, _, tail = k.partition(P.NODES + "/")
        parts = tail.split("/")
        if len(parts) >= 3:  # anyone on the bus can declare a token: its chunks are printed escaped and bounded
            ns = head.rstrip("/") or "-"
            rows.append(tuple(P.printable(x) for x in (ns, "/".join(parts[:-2]), parts[-2], parts[-1])))
    if not rows:
        print("no nodes found")
        return 1
    for ns, name, host, pid in sorted(rows):
        print(f"{name:24s} {host:20s} {pid:>8s}" + (f"  {ns}" if o.all_namespaces else ""))
    return 0


TOOL = Tool("nodes", "list the running nodes (liveliness)", NodesOptions, run, one_shot=True)
