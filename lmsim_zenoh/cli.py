"""The ``lmsim`` command: one subcommand per node, plus the supervisor and tools.

A user mistake (bad flag, missing file, bad value) is reported as one line on
stderr with exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from lmsim_zenoh import __version__
from lmsim_zenoh.bus import Shutdown, UsageError, add_bus_args, bus_config_from_args, install_signal_handlers
from lmsim_zenoh.config import ConfigError
from lmsim_zenoh.session import SessionError, exit_process, install_stop_deadline

# subcommand -> (module, help); modules live in nodes/ (processes) and are imported lazily.
COMMANDS: tuple[tuple[str, str, str], ...] = (
    ("sim", "nodes.sim", "run the simulator"),
    ("trajectory", "nodes.trajectory", "publish the nearest-neighbour landmark tour on sim/cmd"),
    ("filter", "nodes.filter", "run one or more filters (ekf_slam, naive, ekf_loc, ekf_map)"),
    ("planner", "nodes.planner", "goal pursuit: A* + pure pursuit, autonomous or local planning"),
    ("goal", "nodes.goal", "send a goal point to the planner (plan/goal)"),
    ("viewer", "nodes.viewer", "Rerun live viewer of truth and estimates"),
    ("demo", "nodes.demo", "launch a set of nodes from a launch file (the supervisor)"),
    ("router", "nodes.router", "run a Zenoh router so nodes on other machines can join"),
    ("echo", "nodes.echo", "print decoded payloads of a key as JSON lines"),
    ("nodes", "nodes.list_nodes", "list the running nodes (liveliness)"),
)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one clear line, exit 2
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, object]]:
    p = _Parser(prog="lmsim", description="lmsim-zenoh: a distributed 2D landmark-SLAM simulator over Zenoh.")
    p.add_argument("--version", action="version", version=f"lmsim-zenoh {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    modules: dict[str, object] = {}
    for name, modname, help_ in COMMANDS:
        try:
            mod = importlib.import_module(modname)
        except ModuleNotFoundError as e:
            if e.name == modname:
                continue  # a node not built yet
            raise
        doc = (mod.__doc__ or help_).strip()
        sp = sub.add_parser(name, help=help_, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
        mod.add_arguments(sp)
        if getattr(mod, "USES_BUS", True):
            add_bus_args(sp)
        sp.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"),
                        help="log verbosity; default %(default)s")
        modules[name] = mod
    return p, modules


def main(argv: list[str] | None = None) -> int:
    parser, modules = build_parser()
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help(sys.stderr)
        return 2
    logging.basicConfig(level=getattr(logging, args.log_level.upper()), stream=sys.stderr,
                        format="%(asctime)s.%(msecs)03d %(levelname)-7s %(name)s: %(message)s", datefmt="%H:%M:%S")
    install_signal_handlers()
    try:
        if getattr(modules[args.command], "USES_BUS", True):
            bus_config_from_args(args)  # reject bad endpoints and names before the node does any work
        return int(modules[args.command].run(args) or 0)
    except (UsageError, ConfigError, FileNotFoundError) as e:
        print(f"lmsim {args.command}: error: {e}", file=sys.stderr)
        return 2
    except SessionError as e:  # no router, or it refused us
        print(f"lmsim {args.command}: error: {e}", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, Shutdown):
        return 0


def entry() -> None:
    """The ``lmsim`` program: :func:`main`, stopping within a deadline once signalled, then ``os._exit``
    (interpreter teardown with Zenoh objects alive can hang; see :mod:`lmsim_zenoh.session`)."""
    install_stop_deadline()
    exit_process(main())
