"""Process supervision (like roslaunch's): starts, watches, restarts and stops the processes of a launch
file's nodes (:mod:`lmsim_zenoh.launch.launchfile` reads the file), without Zenoh.

Each node runs as its own OS process (``python -m lmsim_zenoh <command> ...``, or its ``exec`` argv with
LMSIM_CONNECT, LMSIM_NAMESPACE and LMSIM_NODE_NAME in its environment) in its own process group, started
by the guard (:mod:`lmsim_zenoh.runtime.guard`: it dies with the supervisor and runs on the node's
``cpus``); its output lines are prefixed with its name. Nodes with the same ``process`` run composed in
one process (``lmsim compose``, :func:`~lmsim_zenoh.launch.launchfile.compose`): they exchange messages by
direct calls and share one Zenoh session; the process is restarted as a whole, with all its nodes.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import IO

from lmsim_zenoh.launch.launchfile import NodeSpec
from lmsim_zenoh.runtime.guard import argv_cpus

STOP_TIMEOUT_S = 3.0  # SIGTERM, then SIGKILL after this; the whole stop stays within 5 s


@dataclass
class _Proc:
    spec: NodeSpec
    argv: list[str]
    popen: subprocess.Popen | None = None
    restarts: int = 0
    failed: bool = False  # failed for good
    exited_ok: bool = False
    threads: list[threading.Thread] = field(default_factory=list)


class Supervisor:
    """Starts, watches, restarts and stops node processes.

    ``argv_for(spec)`` gives the full command line of a node; ``ready(names)``
    tells whether the nodes a spec waits for are alive (e.g. from liveliness).
    """

    def __init__(self, specs: list[NodeSpec], argv_for: Callable[[NodeSpec], list[str]],
                 ready: Callable[[tuple[str, ...]], bool] = lambda names: True,
                 out: IO[str] | None = None,
                 env: dict[str, str] | Callable[[NodeSpec], dict[str, str]] | None = None) -> None:
        self.procs = [_Proc(s, argv_for(s)) for s in specs]
        self._ready = ready
        self._out = out or sys.stderr
        self._out_lock = threading.Lock()
        self._env = env
        self.stopping = False
        self.events: list[str] = []

    def emit(self, name: str, line: str) -> None:
        with self._out_lock:
            self._out.write(f"[{name}] {line.rstrip()}\n")
            self._out.flush()

    def _start(self, p: _Proc) -> None:
        base = self._env(p.spec) if callable(self._env) else self._env  # per process: its own credentials
        env = dict(os.environ if base is None else base)
        env.setdefault("PYTHONUNBUFFERED", "1")
        env["LMSIM_NODE_NAME"] = p.spec.name
        # The guard arms the parent-death signal, then execs the node: it dies with us, even on kill -9.
        # It also pins the process to the launch file's cpus before the node has a thread.
        cpus = ["--cpus", argv_cpus(p.spec.cpus)] if p.spec.cpus else []
        argv = [sys.executable, "-m", "lmsim_zenoh.runtime.guard", str(os.getpid()), *cpus, *p.argv]
        p.popen = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                   env=env, start_new_session=True, text=True, bufsize=1, errors="replace")
        t = threading.Thread(target=self._pump, args=(p.spec.name, p.popen.stdout), daemon=True)
        t.start()
        p.threads.append(t)
        self.events.append(f"start {p.spec.name} pid {p.popen.pid}")
        self.emit("demo", f"started {p.spec.name} (pid {p.popen.pid})")

    def _pump(self, name: str, stream: IO[str]) -> None:
        for line in stream:
            self.emit(name, line)

    def _waits(self, p: _Proc) -> tuple[str, ...]:
        """The nodes ``p`` still waits for: those of this launch not left out (mode) nor failed for good."""
        live = {n for q in self.procs if not q.failed for n in (q.spec.name, *(m.name for m in q.spec.members))}
        return tuple(n for n in p.spec.wait_for if n in live)

    def pids(self) -> dict[str, int]:
        return {p.spec.name: p.popen.pid for p in self.procs if p.popen is not None and p.popen.poll() is None}

    def poll(self) -> str | None:
        """Start what is ready, reap what exited, restart per policy. Returns a fatal reason or None."""
        fatal = None
        for p in self.procs:
            if p.popen is None:
                if not p.failed and not p.exited_ok and self._ready(self._waits(p)):
                    self._start(p)
                continue
            rc = p.popen.poll()
            if rc is None or self.stopping:
                continue
            for t in p.threads:
                t.join(timeout=1.0)
            p.threads.clear()
            if rc == 0:
                self.emit("demo", f"{p.spec.name} exited normally")
                p.exited_ok = True
                p.popen = None
                continue
            if p.spec.restart == "on-failure" and p.restarts < p.spec.max_restarts:
                p.restarts += 1
                self.events.append(f"restart {p.spec.name}")
                self.emit("demo", f"{p.spec.name} failed (exit {rc}); restart {p.restarts}/{p.spec.max_restarts}")
                p.popen = None
                self._start(p)
                continue
            p.failed = True
            p.popen = None
            self.emit("demo", f"{p.spec.name} failed for good (exit {rc})")
            if p.spec.required:
                fatal = fatal or f"required node {p.spec.name} failed (exit {rc})"
        return fatal

    def restarts(self) -> dict[str, int]:
        """Restarts per node so far."""
        return {p.spec.name: p.restarts for p in self.procs}

    def finished(self, name: str) -> bool:
        return any(p.spec.name == name and p.exited_ok for p in self.procs)

    def stop(self) -> None:
        """SIGTERM every process group, then SIGKILL what is left after STOP_TIMEOUT_S."""
        self.stopping = True
        live = [p for p in self.procs if p.popen is not None and p.popen.poll() is None]
        for p in live:
            _signal_group(p.popen, signal.SIGTERM)
        deadline = time.monotonic() + STOP_TIMEOUT_S
        for p in live:
            try:
                p.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self.emit("demo", f"{p.spec.name} did not stop in {STOP_TIMEOUT_S:.0f} s: SIGKILL")
                _signal_group(p.popen, signal.SIGKILL)
                p.popen.wait(timeout=2.0)
        for p in self.procs:
            for t in p.threads:
                t.join(timeout=0.5)


def _signal_group(popen: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(popen.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def lmsim_argv(command: str, *args: str) -> list[str]:
    return [sys.executable, "-m", "lmsim_zenoh", command, *args]
