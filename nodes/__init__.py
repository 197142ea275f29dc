"""One thin module per process or tool; ``lmsim <command>`` runs it (see lmsim_zenoh/cli.py).

A pipeline node's module declares ``NODE`` (a :class:`~lmsim_zenoh.runtime.node.NodeDef`: options, input
and output keys, step logic), run on the bus by the one adapter (lmsim_zenoh/runtime/adapter.py) or
in-process by :class:`~lmsim_zenoh.runtime.node.LocalBus`. A tool's module declares ``TOOL`` (options
and a ``run``). Add a command by adding its module here and its name to COMMANDS; the package finds
them through :mod:`lmsim_zenoh.runtime.registry` (which also takes commands of other installed packages).
"""

from __future__ import annotations

# command -> module in this package, in the order `lmsim --help` lists them
COMMANDS: dict[str, str] = {
    "sim": "sim", "fleet": "fleet_sim", "dataset": "dataset", "trajectory": "trajectory", "filter": "filter",
    "planner": "planner",
    "goal": "goal", "viewer": "viewer", "demo": "demo", "batch": "batch", "router": "router", "echo": "echo",
    "hz": "hz", "record": "record", "replay": "replay", "foxglove": "foxglove", "nodes": "list_nodes",
    "configs": "configs",
    "compose": "compose",
}
