"""The simulator's journal: the commands it executed, one line per step, so a restarted sim rebuilds
the same run (its state is a pure function of the seed, the scenario and these commands).

File format (text, append-only, flushed per step)::

    {"journal": 1, "run": "3fa2...", "config": "<digest of the scenario>"}
    0.1 0.0546
    0.1 -0.02
    ...

Each step line is the executed (clipped) command as ``repr`` floats, which round-trip exactly.
A line cut short by a crash (no trailing newline) is dropped on reopening. No Zenoh here.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import IO

from lmsim_zenoh.config import ConfigError

VERSION = 1


def config_digest(cfg: object) -> str:
    """A digest of a scenario (its dataclass repr): a journal only resumes the same world."""
    return hashlib.sha256(repr(cfg).encode()).hexdigest()[:16]


class Journal:
    """Open (or create) ``path`` for the run ``digest``; ``commands`` are the steps already executed."""

    def __init__(self, path: str | Path, digest: str, run: str) -> None:
        self.path = Path(path)
        self.commands: list[tuple[float, float]] = []
        self.run = run
        if self.path.exists() and self.path.stat().st_size > 0:
            self._read(digest)
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.path, "w") as fh:
                fh.write(json.dumps({"journal": VERSION, "run": run, "config": digest}) + "\n")
        self._fh: IO[str] = open(self.path, "a")  # noqa: SIM115 - kept open for the run, closed in close()

    def _read(self, digest: str) -> None:
        data = self.path.read_bytes()
        complete = data[: data.rfind(b"\n") + 1]  # a line cut short by a crash is dropped
        if len(complete) < len(data):
            with open(self.path, "r+b") as fh:
                fh.truncate(len(complete))
        lines = complete.decode("utf-8", errors="replace").splitlines()
        try:
            head = json.loads(lines[0])
            if head.get("journal") != VERSION:
                raise ValueError("unknown journal version")
            self.commands = [(float(a), float(b)) for a, b in (ln.split() for ln in lines[1:])]
        except (ValueError, IndexError, AttributeError, TypeError) as e:
            raise ConfigError(f"journal {self.path}: not a simulator journal ({e})") from None
        if head.get("config") != digest:
            raise ConfigError(f"journal {self.path} belongs to another scenario or seed; remove it or give "
                              "another --journal")
        self.run = str(head.get("run") or self.run)

    def append(self, fwd: float, ang: float) -> None:
        """Record one executed step (written through to the OS at once: a kill -9 loses nothing)."""
        self._fh.write(f"{fwd!r} {ang!r}\n")
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()

    def __len__(self) -> int:
        return len(self.commands)

