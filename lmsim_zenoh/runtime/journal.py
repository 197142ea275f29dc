"""Journals: what a node took in, one line per event, so a restarted node rebuilds its state exactly.

:class:`Journal`, the simulator's: the commands it executed, one line per step, so a restarted sim
rebuilds the same run (its state is a pure function of the seed, the scenario and these commands).
:class:`PlannerJournal`, the planner's: the goals it was given and the pose it answered each step with
(its state is a pure function of its options, the run's map and these).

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

from lmsim_zenoh.core.config import ConfigError

VERSION = 1


def config_digest(cfg: object) -> str:
    """A digest of a scenario (its dataclass repr): a journal only resumes the same world."""
    return hashlib.sha256(repr(cfg).encode()).hexdigest()[:16]


def complete_lines(path: Path) -> list[str]:
    """The lines of ``path``; a last line cut short by a crash (no newline) is dropped from the file too."""
    data = path.read_bytes()
    complete = data[: data.rfind(b"\n") + 1]
    if len(complete) < len(data):
        with open(path, "r+b") as fh:
            fh.truncate(len(complete))
    return complete.decode("utf-8", errors="replace").splitlines()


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
        self._fh: IO[str] = open(self.path, "a")

    def _read(self, digest: str) -> None:
        lines = complete_lines(self.path)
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


PLANNER_VERSION = 1


class PlannerJournal:
    """The planner's journal at ``path``, for the planner options of digest ``digest``::

        {"planner_journal": 1, "run": "3fa2...", "options": "<digest of the options>"}
        f ekf_slam                  the filter it follows (when it chose the first one seen)
        g 3.0 -7.0 5e1f-1           a goal the planner core accepted, with its token if any
        s 412 1.25 -0.5 0.0312      the state of step 412 answered, with this pose

    ``records`` are those of an existing file (the header's run in ``run``); :meth:`begin` starts writing,
    on top of them for the same run, afresh for another. Every record reaches the OS before the node
    publishes what it decided (a kill -9 loses nothing that anyone saw)."""

    def __init__(self, path: str | Path, digest: str) -> None:
        self.path = Path(path)
        self.digest = digest
        self.run: str | None = None
        self.records: list[tuple] = []
        self._fh: IO[str] | None = None
        if self.path.exists() and self.path.stat().st_size > 0:
            self._read()

    def _read(self) -> None:
        lines = complete_lines(self.path)
        if not lines:
            return  # killed while writing the header: nothing to replay
        try:
            head = json.loads(lines[0])
            if head.get("planner_journal") != PLANNER_VERSION:
                raise ValueError("unknown journal version")
            for ln in lines[1:]:
                kind, *f = ln.split()
                if kind == "s":
                    self.records.append(("s", int(f[0]), float(f[1]), float(f[2]), float(f[3])))
                elif kind == "g" and len(f) in (2, 3):
                    self.records.append(("g", float(f[0]), float(f[1]), f[2] if len(f) == 3 else None))
                elif kind == "f" and len(f) == 1:
                    self.records.append(("f", f[0]))
                else:
                    raise ValueError(f"unknown line {ln[:40]!r}")
        except (ValueError, IndexError, AttributeError, TypeError) as e:
            raise ConfigError(f"journal {self.path}: not a planner journal ({e})") from None
        if head.get("options") != self.digest:
            raise ConfigError(f"journal {self.path} was written by a planner with other options; remove it or give "
                              "another --journal")
        self.run = str(head.get("run"))

    def begin(self, run: str) -> list[tuple]:
        """Open for writing in the run ``run``; returns the records to replay (none from another run)."""
        replay = self.records if self.run == run else []
        if not replay:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.path, "w") as fh:
                fh.write(json.dumps({"planner_journal": PLANNER_VERSION, "run": run, "options": self.digest}) + "\n")
        self.run = run
        self._fh = open(self.path, "a")
        return replay

    def _write(self, line: str) -> None:
        if self._fh is not None:
            self._fh.write(line)
            self._fh.flush()

    def follow(self, name: str) -> None:
        self._write(f"f {name}\n")

    def goal(self, x: float, y: float, token: str | None = None) -> None:
        self._write(f"g {x!r} {y!r}{'' if token is None else ' ' + token}\n")

    def state(self, step: int, x: float, y: float, th: float) -> None:
        self._write(f"s {step} {x!r} {y!r} {th!r}\n")

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None
