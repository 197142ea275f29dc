"""The ``lmsim`` command: one subcommand per node or tool, each built from its declaration.

A node's flags come from its options dataclass (:mod:`lmsim_zenoh.core.options`); every command also
takes the Zenoh flags. A user mistake (bad flag, missing file, bad value) is reported as one
line on stderr with exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import ctypes
import logging
import os
import re
import sys

import lmsim_zenoh.runtime.blas_threads  # noqa: F401  (first of the package's imports: before anything imports numpy)
from lmsim_zenoh import __version__
from lmsim_zenoh.core.options import OptionError, add_to_parser, from_namespace
from lmsim_zenoh.runtime.bus import Shutdown, add_bus_args, bus_config_from_args, install_signal_handlers
from lmsim_zenoh.runtime.node import USER_ERRORS
from lmsim_zenoh.runtime.session import STOP_DEADLINE_S, SessionError, StopDeadline, exit_process, install_stop_deadline
from lmsim_zenoh.wire.protocol import printable


class OneLineRecords(logging.Filter):
    """Every log record is one line of printable text, whoever formatted a key or a name off the wire into it:
    a newline, an ESC (ANSI colours, OSC titles) or any other control character in a message is written as its
    escape (:func:`~lmsim_zenoh.wire.protocol.printable`), so a forged key cannot start a line of its own or
    drive the terminal. (The sites that log an untrusted key also bound its length with ``printable``.) A
    traceback, added by the formatter after the message, keeps its lines."""

    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.getMessage()
        if not msg.isprintable():
            record.msg, record.args = printable(msg, limit=None), None
        return True


ONE_LINE = OneLineRecords()


def plain(text: str) -> str:
    """Help text from a docstring: RST roles and double backticks as the plain backticks a terminal reader
    expects (``:mod:`x.y``` and ````lmsim demo```` -> ```lmsim demo```)."""
    text = re.sub(r":[a-z]+:`~?([^`]+)`", r"`\1`", text)
    return re.sub(r"``([^`]+)``", r"`\1`", text)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one clear line, exit 2
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    """The parser; the options of the invoked command may depend on its words (``filter --type``)."""
    from lmsim_zenoh.runtime import registry

    p = _Parser(prog="lmsim", description="lmsim-zenoh: a distributed 2D landmark-SLAM simulator over Zenoh.")
    p.add_argument("--version", action="version", version=f"lmsim-zenoh {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    invoked = next((a for a in argv if not a.startswith("-")), None)
    commands = registry.commands()
    # Only the invoked command's module is imported (the others and what they import: OpenCV, MCAP, ...);
    # every command's module only for the list of commands (no command, a top-level --help, an unknown one).
    listing = invoked not in commands or argv.index(invoked) > 0
    for command in commands:
        if not listing and command != invoked:
            sub.add_parser(command)
            continue
        d = registry.definition(command)
        sp = sub.add_parser(command, help=plain(d.summary), description=plain(registry.module_doc(command).strip()),
                            formatter_class=argparse.RawDescriptionHelpFormatter)
        cls = d.options_type(argv[argv.index(command) + 1:] if command == invoked else None)
        add_to_parser(sp, cls)
        sp.set_defaults(options_type=cls, definition=d)
        if getattr(d, "bus_flags", True):
            add_bus_args(sp)
        for a in sp._actions:  # option help from the declarations (some quote docstrings)
            if a.help:
                a.help = plain(a.help)
        sp.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"),
                        help="log verbosity; default %(default)s")
    return p


def main(argv: list[str] | None = None, stop: StopDeadline | None = None) -> int:
    """Run one ``lmsim`` command; ``stop``: the process's stop deadline, set to what the command needs."""
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = build_parser(argv).parse_args(argv)
    except OptionError as e:  # raised while deriving a command's options from its words
        command = next((a for a in argv if not a.startswith("-")), "")
        print(f"lmsim {command}: error: {e}", file=sys.stderr)
        return 2
    if not args.command:
        build_parser([]).print_help(sys.stderr)
        return 2
    logging.basicConfig(level=getattr(logging, args.log_level.upper()), stream=sys.stderr,
                        format="%(asctime)s.%(msecs)03d %(levelname)-7s %(name)s: %(message)s", datefmt="%H:%M:%S")
    for h in logging.getLogger().handlers:
        h.addFilter(ONE_LINE)
    install_signal_handlers()
    if stop is not None:
        stop.seconds = getattr(args.definition, "stop_deadline", None) or STOP_DEADLINE_S
    try:
        opts = from_namespace(args.options_type, args)
        bc = bus_config_from_args(args)  # bad endpoints and names are rejected before the node does any work
        d = args.definition
        if hasattr(d, "make"):
            from lmsim_zenoh.runtime.adapter import run_node

            return int(run_node(d, opts, bc) or 0)
        return int(d.run(opts, bc) or 0)
    except USER_ERRORS as e:  # a user mistake: one line, exit status 2
        print(f"lmsim {args.command}: error: {e}", file=sys.stderr)
        return 2
    except SessionError as e:  # no router, or it refused us
        print(f"lmsim {args.command}: error: {e}", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, Shutdown):
        return 0


M_ARENA_MAX = -8  # glibc's mallopt parameter (malloc.h)


def limit_malloc_arenas(n: int = 2) -> None:
    """Cap glibc's malloc arenas before Zenoh starts its threads. With one arena per thread (glibc's
    default: up to 8 per core), the router's and the session's threads fragment memory and RSS grows
    all run long (+24% over 40,000 steps in the demo process); with two it stays flat (+3%), at no
    measurable cost in throughput (benchmarks/soak.py). No-op where the C library is not glibc."""
    try:
        ctypes.CDLL(None).mallopt(M_ARENA_MAX, n)
    except (OSError, AttributeError):
        pass


def entry() -> None:
    """The ``lmsim`` program: :func:`main`, stopping within a deadline once signalled, then ``os._exit``
    (interpreter teardown with Zenoh objects alive can hang; see :mod:`lmsim_zenoh.runtime.session`)."""
    limit_malloc_arenas()
    stop = install_stop_deadline()
    try:
        code = main(stop=stop)
    except BrokenPipeError:  # the reader of our output left (`lmsim configs | head -1`): no traceback
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # the final flush must not raise again
        code = 1  # as Python's own recipe: the output was cut short
    exit_process(code)
