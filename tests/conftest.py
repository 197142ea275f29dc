"""Shared test helpers: start lmsim processes (stopped by PID), schemas, a raw Zenoh session."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest

# One BLAS thread in the test process too, as in every lmsim process (see the module), before anything imports
# numpy: the in-process filter tests work on small matrices, where OpenBLAS's worker threads only spin for work
# (on 2 shared cores, 7.8 s -> 0.7 s for test_association's 240-state EKF).
import lmsim_zenoh.runtime.blas_threads  # noqa: F401  (isort: skip)

ROOT = Path(__file__).resolve().parent.parent
# MRCLAM Dataset 6, next to the project (../shared/datasets), or where LMSIM_MRCLAM6 says; tests skip without it.
DATASET6 = Path(os.environ.get("LMSIM_MRCLAM6") or ROOT.parent / "shared" / "datasets" / "mrclam6")
SCHEMAS = ROOT / "schemas"
# The demos of a test advertise their router in a run directory of the test session's own, so a tool a test
# starts without --connect never finds a demo someone else runs on this machine (lmsim_zenoh.runtime.runfile).
# Each pytest-xdist worker has one of its own: a tool of one worker's test must not find the other's demo.
os.environ.setdefault("LMSIM_RUN_DIR", tempfile.mkdtemp(prefix="lmsim-test-run-"))
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.makedirs(os.environ["LMSIM_RUN_DIR"], mode=0o700, exist_ok=True)
    os.environ["LMSIM_RUN_DIR"] = tempfile.mkdtemp(prefix=f"{os.environ['PYTEST_XDIST_WORKER']}-",
                                                   dir=os.environ["LMSIM_RUN_DIR"])


class LogicCtx:
    """The context a node logic gets from the bus adapter, for driving a logic directly in a test: every
    output is matched, warnings are counted by topic."""

    log = logging.getLogger("test.logic")

    def __init__(self) -> None:
        self.warnings: Counter[str] = Counter()

    def matched(self, key: str) -> bool:
        return True

    def warn(self, topic: str, msg: str) -> None:
        self.warnings[topic] += 1


def free_port() -> int:
    from lmsim_zenoh.runtime.bus import free_tcp_port

    return free_tcp_port()


class Procs:
    """Starts ``python -m lmsim_zenoh ...`` processes and kills them by PID at teardown."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: list[tuple[subprocess.Popen, Path]] = []

    def start(self, *args: str, name: str | None = None) -> subprocess.Popen:
        log = self.tmp / f"{name or args[0]}-{len(self.procs)}.log"
        fh = open(log, "w")
        p = subprocess.Popen([sys.executable, "-m", "lmsim_zenoh", *args], stdout=fh, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, start_new_session=True, cwd=self.tmp,
                             env={**os.environ, "PYTHONUNBUFFERED": "1"})
        fh.close()
        self.procs.append((p, log))
        return p

    def log(self, p: subprocess.Popen) -> str:
        return next(log.read_text() for q, log in self.procs if q is p)

    def stop(self, p: subprocess.Popen, timeout: float = 5.0) -> int:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)
        return p.returncode

    def close(self) -> None:
        for p, _ in self.procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait(5)


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    pr = Procs(tmp_path)
    yield pr
    pr.close()


@pytest.fixture
def router(procs: Procs) -> str:
    """A running `lmsim router` on a free loopback port; returns its endpoint."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    procs.start("router", "--listen", ep, name="router")
    wait_port(port)
    return ep


def wait_port(port: int, timeout: float = 10.0) -> None:
    import socket

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise TimeoutError(f"nothing listens on port {port}")


def wait_for(cond, timeout: float = 10.0, what: str = "condition") -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.05)
    raise TimeoutError(f"timed out waiting for {what}")


def schema_for(rel_key: str) -> dict:
    from lmsim_zenoh.wire import protocol as P

    return json.loads((SCHEMAS / P.key_spec(rel_key).schema).read_text())


def raw_session(endpoint: str):
    """A raw Zenoh client session on ``endpoint`` (for publishing garbage and capturing payloads); close it."""
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(c)


@pytest.fixture
def zsession(router: str):
    """A raw Zenoh client session on the test router."""
    s = raw_session(router)
    try:
        yield s
    finally:
        s.close()
