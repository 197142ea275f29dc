"""Where commands and filter kinds come from: the built-in node modules and other installed packages.

The built-in nodes live in the repository's top-level ``nodes/`` folder, one module per command; a wheel
installs that folder as ``lmsim_zenoh.nodes``. In a plain checkout (no install, the repository on
``PYTHONPATH``) the same folder is loaded under the same name on first use, so nothing depends on how the
package was installed, and no module of the package imports the node modules at import time.

Another installed package adds a command or a filter kind through entry points (as ``pytest11`` plugins do)::

    [project.entry-points."lmsim.nodes"]
    my_node = "my_pkg.my_node"           # a module that declares NODE (or TOOL)

A filter kind comes the same way (group ``lmsim.filters``, see :mod:`lmsim_zenoh.filters.registry`). A plug-in
cannot replace a built-in command (that entry is ignored with a warning).
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
import sys
from functools import cache
from importlib.metadata import entry_points
from pathlib import Path
from types import ModuleType
from typing import Any

NODES_PACKAGE = "lmsim_zenoh.nodes"
NODE_GROUP = "lmsim.nodes"
log = logging.getLogger("lmsim.registry")


def nodes_package() -> ModuleType:
    """The built-in node package: installed as ``lmsim_zenoh.nodes``, or the checkout's ``nodes/`` folder."""
    try:
        return importlib.import_module(NODES_PACKAGE)
    except ModuleNotFoundError as e:
        if e.name != NODES_PACKAGE:
            raise
    init = Path(__file__).resolve().parents[2] / "nodes" / "__init__.py"
    if not init.is_file():
        raise ModuleNotFoundError(f"no node modules: neither {NODES_PACKAGE} nor {init.parent} exists",
                                  name=NODES_PACKAGE)
    spec = importlib.util.spec_from_file_location(NODES_PACKAGE, init, submodule_search_locations=[str(init.parent)])
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[NODES_PACKAGE] = module  # its submodules import each other by this name
    spec.loader.exec_module(module)
    return module


def node_module(name: str) -> ModuleType:
    """A built-in node module by its file name (``click_goal``)."""
    return importlib.import_module(f"{nodes_package().__name__}.{name}")


def commands() -> dict[str, str]:
    """command -> module that declares it, built-ins first in the order ``lmsim --help`` lists them."""
    builtin = {c: f"{NODES_PACKAGE}.{m}" for c, m in nodes_package().COMMANDS.items()}
    return {**builtin, **_plugin_commands(frozenset(builtin))}


@cache  # read once per process: the installed distributions do not change while it runs (and it warns once)
def _plugin_commands(builtin: frozenset[str]) -> dict[str, str]:
    out = {}
    for ep in entry_points(group=NODE_GROUP):
        if ep.name in builtin:
            log.warning("ignoring the %s entry point %r of %s: a built-in command has that name", NODE_GROUP,
                        ep.name, ep.dist.name if ep.dist else "?")
        else:
            out[ep.name] = ep.value.split(":")[0]
    return out


def definition(command: str) -> Any:
    """The declaration (``NODE`` or ``TOOL``) of ``command``; KeyError for an unknown one."""
    module = importlib.import_module(commands()[command])
    found = getattr(module, "NODE", None) or getattr(module, "TOOL", None)
    if found is None:
        raise KeyError(f"{module.__name__} declares neither NODE nor TOOL")
    return found


def module_doc(command: str) -> str:
    return importlib.import_module(commands()[command]).__doc__ or ""
