"""Where a running ``lmsim demo`` can be reached: its run file.

A demo writes ``demo-<pid>.json`` (its router's endpoint, namespace, launch file, PID) into the run
directory (``$XDG_RUNTIME_DIR/lmsim``, else ``~/.cache/lmsim/run``) once its router listens, and removes
it at exit. A command given no ``--connect`` (and no connect endpoints in a ``--zenoh-config`` file)
looks there first (:func:`find_demo`): it joins the newest demo of its namespace that is alive and
listening (a file whose PID is gone is stale and removed), and says which one;
so the tools find a demo that had to move off the default port 7447, and never join whoever holds 7447
without saying so.
"""

from __future__ import annotations

import json
import logging
import os
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

from lmsim_zenoh.runtime.endpoints import tcp_address

log = logging.getLogger("lmsim.runfile")
RUN_DIR_ENV = "LMSIM_RUN_DIR"  # overrides the run directory (tests; several users of one machine account)


@dataclass(frozen=True)
class DemoRun:
    pid: int
    endpoint: str
    namespace: str = ""
    config: str = ""
    started: float = 0.0  # time.time() at the start

    def describe(self) -> str:
        return f"the lmsim demo of {self.config or '?'} (pid {self.pid}) at {self.endpoint}"


def run_dir() -> Path:
    """The directory of the run files (not created)."""
    if os.environ.get(RUN_DIR_ENV):
        return Path(os.environ[RUN_DIR_ENV])
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    return Path(xdg) / "lmsim" if xdg else Path.home() / ".cache" / "lmsim" / "run"


@contextmanager
def advertised(run: DemoRun) -> Iterator[Path | None]:
    """Write ``run``'s file while the block runs; None when the directory cannot be written (said once)."""
    d = run_dir()
    path = d / f"demo-{run.pid}.json"
    try:
        d.mkdir(parents=True, exist_ok=True, mode=0o700)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(asdict(run)) + "\n")
        tmp.replace(path)  # readers never see half a file
    except OSError as e:
        log.warning("cannot write the run file %s (%s): tools will not find this demo without --connect", path, e)
        yield None
        return
    try:
        yield path
    finally:
        path.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def _listens(endpoint: str) -> bool:
    hp = tcp_address(endpoint)
    if hp is None:
        return True  # not TCP: cannot tell, trust the PID
    try:
        with socket.create_connection(hp, timeout=0.5):
            return True
    except OSError:
        return False


def _read(path: Path) -> DemoRun | None:
    try:
        d = json.loads(path.read_text())
        return DemoRun(int(d["pid"]), str(d["endpoint"]), str(d.get("namespace", "")), str(d.get("config", "")),
                       float(d.get("started", 0.0)))
    except (OSError, ValueError, KeyError, TypeError):
        return None


def live_demos() -> list[DemoRun]:
    """The demos whose run file is there and whose process is alive and listening, newest first. A file
    whose process is gone (killed before it could remove it) is stale and removed; one that does not listen
    where we can reach it (starting, stopping, or in another network namespace) is left alone."""
    found = []
    for path in sorted(run_dir().glob("demo-*.json")):
        run = _read(path)
        if run is None or not _alive(run.pid):
            try:
                path.unlink(missing_ok=True)
                log.debug("removed the stale run file %s", path)
            except OSError:
                pass
            continue
        if _listens(run.endpoint):
            found.append(run)
    return sorted(found, key=lambda r: r.started, reverse=True)


def find_demo(namespace: str) -> tuple[DemoRun | None, list[DemoRun]]:
    """(the newest live demo of ``namespace``, the other live demos of it)."""
    mine = [r for r in live_demos() if r.namespace == namespace and r.pid != os.getpid()]
    return (mine[0], mine[1:]) if mine else (None, [])
