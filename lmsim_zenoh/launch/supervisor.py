"""Launch files and process supervision (like roslaunch), without Zenoh.

A launch file (TOML) lists nodes::

    description = "what this launch file shows"   # printed when the demo starts
    scenario = "scenarios/default.toml"   # passed to the sim (relative to this file or configs/)

    [[node]]
    name = "sim"                 # unique; also the node's liveliness name
    command = "sim"              # an `lmsim` subcommand
    args = ["--noise", "low"]    # its options as command-line words, and/or:
    options = { noise = "low" }  # its options as a table (the names of its flags, with '_')
    restart = "on-failure"       # never | on-failure
    max_restarts = 3
    required = true              # the launch fails when this node fails for good
    wait_for = ["sim"]           # start after these nodes are alive
    when = "always"              # always | live | headless
    process = "nav"              # run in one OS process with the other nodes of process "nav" (composed)
    cpus = [1]                   # run only on these CPUs (Linux; e.g. a closed loop's processes on one)

    [[node]]                     # any program, e.g. your own filter in another language
    name = "myfilter"
    exec = ["python3", "myfilter.py", "--fast"]   # instead of command; relative to the launch file
    filters = ["myfilter"]       # filter/state/<name> keys it publishes (the demo waits for them)

A command node's options are checked when the file is loaded, by the node's own declaration (an
unknown option or a wrong type is an error naming the file and the node). Each node runs as its
own OS process (``python -m lmsim_zenoh <command> ...``, or its ``exec`` argv with LMSIM_CONNECT,
LMSIM_NAMESPACE and LMSIM_NODE_NAME in its environment) in its own process group; its output
lines are prefixed with its name. Nodes with the same ``process`` run composed in one process
(``lmsim compose``): they exchange messages by direct calls and share one Zenoh session; the process is
restarted as a whole, with all its nodes. ``cpus`` pins the node's process (with every thread it
starts) to those CPUs; the nodes of one ``process`` that give ``cpus`` must give the same.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from lmsim_zenoh.core.config import ConfigError, resolve_path
from lmsim_zenoh.runtime.guard import argv_cpus

RESTART_POLICIES = ("never", "on-failure")
STOP_TIMEOUT_S = 3.0  # SIGTERM, then SIGKILL after this; the whole stop stays within 5 s
NODE_KEYS = {"name", "command", "args", "options", "restart", "max_restarts", "required", "wait_for", "when",
             "exec", "filters", "process", "cpus"}
# command, launch-file args, launch-file options table -> the command's typed options (raises ValueError)
OptionsResolver = Callable[[str, list[str], dict[str, Any]], Any]


@dataclass(frozen=True)
class NodeSpec:
    name: str
    command: str
    options: Any = None  # the command's typed options (see lmsim_zenoh.core.options)
    set_options: frozenset[str] = frozenset()  # the options the launch file gives (the demo won't override them)
    restart: str = "never"
    max_restarts: int = 3
    required: bool = True
    wait_for: tuple[str, ...] = ()
    when: str = "always"
    exec: tuple[str, ...] = ()  # a program to run instead of an lmsim command
    filters: tuple[str, ...] = ()  # filter/state names an exec node publishes
    process: str = ""  # composed: the OS process this node shares with the others of the same name
    members: tuple[NodeSpec, ...] = ()  # a composed process's nodes (its own spec then runs `lmsim compose`)
    cpus: tuple[int, ...] = ()  # the CPUs its process may run on (empty: any)


@dataclass(frozen=True)
class LaunchSpec:
    path: Path
    nodes: tuple[NodeSpec, ...]
    scenario: str | None = None
    description: str = ""


def load_launch(path: str | Path, resolve: OptionsResolver) -> LaunchSpec:
    """Read and check a launch file; ``resolve`` turns a command node's args and options into its options."""
    p = resolve_path(path)
    try:
        data = tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"{p}: {e}") from None
    unknown = set(data) - {"scenario", "description", "node"}
    if unknown:
        raise ConfigError(f"{p}: unknown key(s) {', '.join(sorted(unknown))}")
    nodes = [_node_spec(p, i, nd, resolve) for i, nd in enumerate(data.get("node", []))]
    names = [n.name for n in nodes]
    if len(set(names)) != len(names):
        raise ConfigError(f"{p}: node names must be unique")
    for n in nodes:
        for w in n.wait_for:
            if w not in names:
                raise ConfigError(f"{p}: node {n.name!r} waits for unknown node {w!r}")
    for n in nodes:
        if n.process and n.process in names:
            raise ConfigError(f"{p}: node {n.name!r}: process {n.process!r} is also a node's name")
    for proc in {n.process for n in nodes if n.process}:
        if len({n.cpus for n in nodes if n.process == proc and n.cpus}) > 1:
            raise ConfigError(f"{p}: the nodes of process {proc!r} give different cpus (one process, one set)")
    scenario = data.get("scenario")
    if scenario is not None:
        scenario = str(resolve_path(scenario, p.parent))
    return LaunchSpec(p, tuple(nodes), scenario, str(data.get("description", "")))


def _node_spec(p: Path, i: int, nd: dict[str, Any], resolve: OptionsResolver) -> NodeSpec:
    bad = set(nd) - NODE_KEYS
    if bad:
        raise ConfigError(f"{p}: node #{i + 1}: unknown key(s) {', '.join(sorted(bad))}")
    if "name" not in nd or ("command" in nd) == ("exec" in nd):
        raise ConfigError(f"{p}: node #{i + 1} needs a name and either a command or an exec")
    name = str(nd["name"])
    argv = _exec_argv(p, name, nd)
    options, given = None, frozenset()
    if "command" in nd:
        table = nd.get("options", {})
        if not isinstance(table, dict):
            raise ConfigError(f"{p}: node {name!r}: options must be a table")
        try:
            options = resolve(str(nd["command"]), [str(a) for a in nd.get("args", ())], dict(table))
        except ValueError as e:
            raise ConfigError(f"{p}: node {name!r}: {e}") from None
        given = frozenset(table) | _flag_names(nd.get("args", ()))
    elif "args" in nd or "options" in nd:
        raise ConfigError(f"{p}: node {name!r}: an exec node takes its arguments in exec")
    spec = NodeSpec(name=name, command=str(nd.get("command", "")), options=options, set_options=given, exec=argv,
                    filters=tuple(str(f) for f in nd.get("filters", ())),
                    restart=str(nd.get("restart", "never")), max_restarts=int(nd.get("max_restarts", 3)),
                    required=bool(nd.get("required", True)),
                    wait_for=tuple(str(w) for w in nd.get("wait_for", ())), when=str(nd.get("when", "always")),
                    process=str(nd.get("process", "")), cpus=_cpus(p, name, nd["cpus"]) if "cpus" in nd else ())
    if "process" in nd and (spec.exec or not _valid_name(spec.process)):
        raise ConfigError(f"{p}: node {spec.name!r}: process must be a name (letters, digits, '_', '-', '.') and "
                          "only lmsim commands can share one")
    if spec.restart not in RESTART_POLICIES:
        raise ConfigError(f"{p}: node {spec.name!r}: restart must be one of {', '.join(RESTART_POLICIES)}")
    if spec.when not in ("always", "live", "headless"):
        raise ConfigError(f"{p}: node {spec.name!r}: when must be always, live or headless")
    return spec


def _cpus(p: Path, name: str, value: Any) -> tuple[int, ...]:
    """A node's ``cpus`` (a CPU number or a list of them), checked against the CPUs this process may use."""
    items = value if isinstance(value, list) else [value]
    if not items or any(isinstance(c, bool) or not isinstance(c, int) or c < 0 for c in items):
        raise ConfigError(f"{p}: node {name!r}: cpus must be a CPU number or a non-empty list of them, "
                          f"got {value!r}")
    if not hasattr(os, "sched_setaffinity"):
        raise ConfigError(f"{p}: node {name!r}: cpus needs CPU affinity (Linux); drop it on this system")
    allowed = os.sched_getaffinity(0)
    missing = sorted(set(items) - allowed)
    if missing:
        raise ConfigError(f"{p}: node {name!r}: no CPU {', '.join(map(str, missing))} here "
                          f"(the CPUs this demo may use: {', '.join(map(str, sorted(allowed)))})")
    return tuple(sorted(set(items)))


def _valid_name(name: str) -> bool:
    return bool(name) and all(c.isalnum() and c.isascii() or c in "_-." for c in name)


def compose(specs: list[NodeSpec]) -> list[NodeSpec]:
    """The processes to start: a node alone, or one spec per ``process`` whose ``members`` are its nodes
    (in launch order, at the place of its first node). It restarts when any of its nodes would (as often
    as the most patient of those), is required when any is, waits for what its nodes wait for outside it, and
    runs on its nodes' cpus."""
    out: list[NodeSpec] = []
    groups: dict[str, list[NodeSpec]] = {}
    for s in specs:
        if not s.process:
            out.append(s)
            continue
        if s.process not in groups:
            groups[s.process] = []
            out.append(NodeSpec(name=s.process, command="compose"))
        groups[s.process].append(s)
    for i, s in enumerate(out):
        ms = groups.get(s.name) if s.command == "compose" and not s.members else None
        if ms is None:
            continue
        inside = {m.name for m in ms}
        waits = tuple(dict.fromkeys(w for m in ms for w in m.wait_for if w not in inside))
        out[i] = NodeSpec(name=s.name, command="compose", members=tuple(ms),
                          restart="on-failure" if any(m.restart == "on-failure" for m in ms) else "never",
                          max_restarts=max((m.max_restarts for m in ms if m.restart == "on-failure"), default=0),
                          required=any(m.required for m in ms),
                          wait_for=waits, when=ms[0].when, cpus=next((m.cpus for m in ms if m.cpus), ()))
    return out


def _exec_argv(p: Path, name: str, nd: dict[str, Any]) -> tuple[str, ...]:
    argv = tuple(str(a) for a in nd.get("exec", ()))
    if "exec" in nd and not argv:
        raise ConfigError(f"{p}: node {name!r}: exec must be a non-empty list")
    if len(argv) > 1 and not Path(argv[1]).is_absolute() and (p.parent / argv[1]).exists():
        argv = (argv[0], str(p.parent / argv[1]), *argv[2:])  # a script next to the launch file
    if argv and shutil.which(argv[0]) is None:
        raise ConfigError(f"{p}: node {name!r}: program not found: {argv[0]}")
    return argv


def _flag_names(args) -> frozenset[str]:
    """Option names of the flags among command-line words (``--seed 3`` -> ``seed``)."""
    return frozenset(str(a)[2:].split("=")[0].replace("-", "_")
                     for a in args if str(a).startswith("--"))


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
                 out: IO[str] | None = None, env: dict[str, str] | None = None) -> None:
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
        env = dict(os.environ if self._env is None else self._env)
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
