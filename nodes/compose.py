"""``lmsim compose``: several nodes in one OS process (as a ROS 2 component container).

    lmsim compose "filter --type ekf_slam --node-name ekf_slam" "planner --plan-mode local --filter ekf_slam"

Each word is one node's command line (its command, its options, optionally ``--node-name NAME``); the
Zenoh flags are the process's. The nodes share one Zenoh session: what one publishes reaches the
others by a direct call, in publication order, without serialisation or a network hop, and goes on the
bus as well, so every other process (the recorder, the viewer, a remote filter) still sees every key.
Each node keeps its own liveliness name. A launch file composes nodes with ``process = "NAME"``.
"""

from __future__ import annotations

import shlex
from dataclasses import dataclass

from lmsim_zenoh.core.options import WORDS, OptionError, opt, parse_argv
from lmsim_zenoh.runtime.node import NodeDef, Tool
from lmsim_zenoh.wire.protocol import NAME_CHARS, valid_name


@dataclass(frozen=True)
class ComposeOptions:
    nodes: WORDS = opt((), "one quoted command line per node, e.g. \"filter --type ekf_slam --node-name ekf_slam\"",
                       positional=True, metavar="NODE")

    def check(self) -> None:
        if not self.nodes:
            raise ValueError("give at least one node command line")


def members(o: ComposeOptions) -> list[tuple[NodeDef, object, str | None]]:
    """The nodes of the process: (definition, options, liveliness name or None)."""
    from lmsim_zenoh.runtime.registry import commands, definition

    out = []
    for line in o.nodes:
        words = shlex.split(line)
        if not words or words[0] not in commands():
            raise OptionError(f"compose: {line!r}: expected a node command first ({', '.join(commands())})")
        d = definition(words[0])
        if not isinstance(d, NodeDef):
            raise OptionError(f"compose: {words[0]!r} is not a node (a tool cannot be composed)")
        args, name = words[1:], None
        if "--node-name" in args:
            i = args.index("--node-name")
            if i + 1 >= len(args):
                raise OptionError(f"compose: {line!r}: --node-name needs a name")
            name = args[i + 1]
            args = args[:i] + args[i + 2:]
            if not valid_name(name):
                raise OptionError(f"compose: bad --node-name {name!r}: use {NAME_CHARS}")
        out.append((d, parse_argv(d.options_type(args), args, prog=words[0]), name))
    names = [n or d.default_name(op) for d, op, n in out]  # robot k's nodes: robot<k>.<name>
    if len(set(names)) != len(names):
        raise OptionError(f"compose: node names must be unique (got {', '.join(names)}); give --node-name")
    return out


def run(o: ComposeOptions, bc) -> int:
    from lmsim_zenoh.runtime.adapter import run_nodes

    return run_nodes(members(o), bc)


TOOL = Tool("compose", "run several nodes in one process (one Zenoh session, direct in-process delivery)",
            ComposeOptions, run)
