"""``lmsim configs``: the built-in launch files, scenarios, maps and Zenoh configs, and any one of them.

    lmsim configs                          # list them, launch files with their description
    lmsim configs track_demo.toml > my.toml   # print one, to copy and edit
    lmsim demo --config my.toml            # run the edited copy

They ship inside the package (``lmsim_zenoh/data/configs`` in a wheel, ``configs/`` in a checkout),
so ``lmsim demo --config NAME`` finds them from any working directory.
"""

from __future__ import annotations

import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

from lmsim_zenoh.core.config import CONFIG_DIR
from lmsim_zenoh.core.options import UsageError, opt
from lmsim_zenoh.runtime.node import Tool

KINDS = (("launch files (lmsim demo --config NAME)", "*.toml"), ("scenarios (launch files' scenario = ...)",
         "scenarios/*"), ("maps", "maps/*"), ("Zenoh configs (--zenoh-config)", "zenoh/*"),
         ("sweeps (lmsim batch NAME)", "sweeps/*"))


@dataclass(frozen=True)
class ConfigsOptions:
    name: str | None = opt(None, "a built-in file to print (e.g. track_demo.toml, scenarios/track.toml)",
                           positional=True)


def _description(path: Path) -> str:
    try:
        return str(tomllib.loads(path.read_text()).get("description", ""))
    except (OSError, tomllib.TOMLDecodeError):
        return ""


def run(o: ConfigsOptions, bc: object) -> int:
    if o.name:
        p = (CONFIG_DIR / o.name).resolve()
        if CONFIG_DIR.resolve() not in p.parents or not p.is_file():
            raise UsageError(f"no built-in config {o.name!r} (see `lmsim configs`)")
        data = p.read_bytes()
        if p.suffix in (".png", ".jpg"):
            sys.stdout.buffer.write(data)
        else:
            sys.stdout.write(data.decode())
        return 0
    print(f"built-in configs in {CONFIG_DIR}:")
    for title, pattern in KINDS:
        files = sorted(f for f in CONFIG_DIR.glob(pattern) if f.is_file())
        if not files:
            continue
        print(f"\n{title}:")
        for f in files:
            rel = f.relative_to(CONFIG_DIR).as_posix()
            desc = _description(f) if f.suffix == ".toml" and f.parent in (CONFIG_DIR, CONFIG_DIR / "sweeps") else ""
            print(f"  {rel:28s} {desc}".rstrip())
    return 0


TOOL = Tool("configs", "list the built-in launch files, scenarios and maps, or print one", ConfigsOptions, run,
            bus_flags=False)
