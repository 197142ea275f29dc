"""Launch files: a node's options from a launch file's ``args`` words and ``options`` table."""

from __future__ import annotations

from typing import Any

from lmsim_zenoh.core.options import OptionError, from_table, parse_argv, specs, word_value
from lmsim_zenoh.runtime import registry
from lmsim_zenoh.runtime.node import NodeDef


def launch_options(command: str, args: list[str], table: dict[str, Any], words: bool = False) -> Any:
    """A launch-file node's options: its ``args`` words, then its ``options`` table over them. With ``words``
    the table's values are command-line words (``lmsim demo --set``), read in each option's type."""
    if command not in registry.commands():
        raise OptionError(f"unknown command {command!r} (commands: {', '.join(registry.commands())})")
    d = registry.definition(command)
    if not isinstance(d, NodeDef):
        raise OptionError(f"{command!r} is not a node a launch file can start")
    given = {**dict.fromkeys(a[2:].split("=")[0].replace("-", "_") for a in args if a.startswith("--")), **table}
    if "type" not in table and "--type" in args:  # the filter's kinds decide its options
        given["type"] = args[args.index("--type") + 1] if args.index("--type") + 1 < len(args) else ""
    cls = d.options_type(given)
    if words:
        by_name = {s.name: s for s in specs(cls)}
        table = {k: word_value(by_name.get(k), v) for k, v in table.items()}
    return from_table(cls, table, base=parse_argv(cls, args, prog=command))
