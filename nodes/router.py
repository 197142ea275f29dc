"""``lmsim router``: a Zenoh router, the meeting point for nodes on other machines.

Without --listen it listens on tcp/127.0.0.1:7447 (this machine only), where every
node connects by default. For other machines: on machine A
``lmsim router --listen tcp/0.0.0.0:7447``, then anywhere
``lmsim sim --connect tcp/A:7447`` and ``lmsim filter --connect tcp/A:7447``.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import replace

from lmsim_zenoh.bus import Bus, bus_config_from_args, zenoh_config

log = logging.getLogger("lmsim.router")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.set_defaults(mode="router")


def run(args: argparse.Namespace) -> int:
    cfg = bus_config_from_args(args)
    cfg = replace(cfg, mode=cfg.mode or "router")
    with Bus(cfg, "router", log) as bus:
        bus.announce()
        listen = cfg.listen or _endpoints(json.loads(zenoh_config(cfg).get_json("listen/endpoints")))
        log.info("Zenoh router %s listening on %s", bus.session.info.zid(), ", ".join(listen))
        while True:  # until Ctrl-C / SIGTERM; timed, so a signal never waits for a wake-up
            time.sleep(0.5)
    return 0


def _endpoints(v: object) -> list[str]:
    """Listen endpoints from a config value (a list, or a map per mode)."""
    if isinstance(v, dict):
        v = v.get("router", [])
    return [e for e in v if isinstance(e, str)] if isinstance(v, list) else []
