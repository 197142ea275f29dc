"""``lmsim router``: a Zenoh router, the meeting point for nodes on other machines.

Without --listen it listens on tcp/127.0.0.1:7447 (this machine only), where every
node connects by default. For other machines: on machine A
``lmsim router --listen tcp/0.0.0.0:7447``, then anywhere
``lmsim sim --connect tcp/A:7447`` and ``lmsim filter --connect tcp/A:7447``.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, replace

from lmsim_zenoh.runtime.bus import Bus, BusConfig, zenoh_config
from lmsim_zenoh.runtime.endpoints import endpoint_list
from lmsim_zenoh.runtime.node import Tool

log = logging.getLogger("lmsim.router")


@dataclass(frozen=True)
class RouterOptions:
    """Only the Zenoh flags (--listen, --connect, --zenoh-config, ...)."""


def run(o: RouterOptions, bc: BusConfig) -> int:
    bc = replace(bc, mode=bc.mode or "router")
    with Bus(bc, "router", log) as bus:
        bus.announce()
        listen = bc.listen or endpoint_list(json.loads(zenoh_config(bc).get_json("listen/endpoints")), "router")
        log.info("Zenoh router %s listening on %s", bus.session.info.zid(), ", ".join(listen))
        while True:  # until Ctrl-C / SIGTERM; timed, so a signal never waits for a wake-up
            time.sleep(0.5)


TOOL = Tool("router", "run a Zenoh router so nodes on other machines can join", RouterOptions, run)
