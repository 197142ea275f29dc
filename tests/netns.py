"""Two "machines" on one box: Linux network namespaces joined by a veth pair.

``make_two_hosts()`` (a context manager; the pytest fixture ``two_hosts`` wraps it) creates two
namespaces named after this process's pid, a veth pair between them with 10.231.<k>.1/24 in A and
10.231.<k>.2/24 in B, brings ``lo`` up in both, and removes all of it on exit, also on failure.
Nothing is created in the root namespace: the veth ends are created directly inside the namespaces,
so no other interface or address on the machine is touched.

Processes started with :meth:`Host.start` run inside the namespace (``ip netns exec``), in their own
process group and UTS namespace (so ``socket.gethostname()`` is the host's name, as on two real
machines), write to a log file, and are killed by PID at teardown.

Skips (with the reason) when not root or when ``ip netns`` does not work; probed once by creating
and deleting a namespace.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
_counter = itertools.count(1)
_probe: str | None = None  # "" when namespaces work, else why not


def netns_unavailable() -> str:
    """Empty when we may create namespaces; otherwise the reason we may not."""
    global _probe
    if _probe is not None:
        return _probe
    if os.geteuid() != 0:
        _probe = "network namespaces need root"
    elif shutil.which("ip") is None:
        _probe = "no `ip` command (iproute2)"
    else:
        name = f"lmsprobe{os.getpid()}"
        r = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True, timeout=10)
        if r.returncode != 0:
            _probe = f"`ip netns add` failed: {r.stderr.strip() or r.returncode}"
        else:
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=10)
            _probe = ""
    return _probe


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)
    if check and r.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip()}")
    return r


class Proc:
    """A process started in a namespace: the Popen and its log file."""

    def __init__(self, popen: subprocess.Popen, log: Path, name: str) -> None:
        self.popen = popen
        self.log_path = log
        self.name = name

    @property
    def pid(self) -> int:
        return self.popen.pid

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.popen.poll() is None

    def wait_log(self, pattern: str | Callable[[str], bool], timeout: float = 30.0, what: str | None = None) -> str:
        """Wait until the log contains ``pattern`` (or ``pattern(log)`` is true); returns the log."""
        cond = pattern if callable(pattern) else (lambda text: pattern in text)
        end = time.monotonic() + timeout
        while True:
            text = self.log()
            if cond(text):
                return text
            if not self.alive():
                text = self.log()
                if cond(text):
                    return text
                raise AssertionError(f"{self.name} exited ({self.popen.returncode}) before "
                                     f"{what or pattern!r}; log:\n{text[-3000:]}")
            if time.monotonic() > end:
                raise AssertionError(f"{self.name}: no {what or pattern!r} within {timeout:.0f} s; "
                                     f"log:\n{text[-3000:]}")
            time.sleep(0.05)

    def wait(self, timeout: float = 30.0) -> int:
        """Wait for the process to exit on its own; returns its exit status."""
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{self.name} still running after {timeout:.0f} s; "
                                 f"log:\n{self.log()[-3000:]}") from None

    def stop(self, timeout: float = 5.0) -> int:
        """SIGTERM to its process group, SIGKILL after ``timeout``; returns the exit status."""
        if self.popen.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.popen.pid, signal.SIGTERM)
            try:
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.popen.pid, signal.SIGKILL)
                self.popen.wait(5)
        return self.popen.returncode

    def kill(self) -> None:
        if self.popen.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.popen.pid, signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.popen.wait(5)


class Host:
    """One end: a namespace, its veth and its address."""

    def __init__(self, ns: str, hostname: str, veth: str, addr: str, prefix: int, logdir: Path) -> None:
        self.ns = ns
        self.hostname = hostname
        self.veth = veth
        self.addr = addr  # e.g. 10.231.3.1
        self.prefix = prefix
        self.logdir = logdir
        self.procs: list[Proc] = []
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(ROOT)}
        for k in ("LMSIM_CONNECT", "LMSIM_LISTEN", "LMSIM_MODE", "LMSIM_NAMESPACE", "LMSIM_NODE_NAME"):
            self.env.pop(k, None)

    def __repr__(self) -> str:
        return f"Host({self.hostname}: {self.ns} {self.veth} {self.addr}/{self.prefix})"

    def _wrap(self, argv: list[str]) -> list[str]:
        # unshare --uts: a hostname of its own, as on a real machine; exec keeps the pid ours.
        inner = ["unshare", "--uts", "--", "sh", "-c", 'hostname "$0" && exec "$@"', self.hostname, *argv] \
            if shutil.which("unshare") else argv
        return ["ip", "netns", "exec", self.ns, *inner]

    def start(self, argv: list[str], name: str, env: dict[str, str] | None = None, cwd: Path | None = None) -> Proc:
        """Start ``argv`` in this namespace (own process group, stdout+stderr to a log file)."""
        log = self.logdir / f"{self.hostname}-{name}-{len(self.procs)}.log"
        with open(log, "w") as fh:
            p = subprocess.Popen(self._wrap(list(argv)), stdout=fh, stderr=subprocess.STDOUT,
                                 stdin=subprocess.DEVNULL, start_new_session=True, cwd=cwd or self.logdir,
                                 env={**self.env, **(env or {})})
        proc = Proc(p, log, f"{self.hostname}:{name}")
        self.procs.append(proc)
        return proc

    def lmsim(self, *args: str, name: str | None = None, env: dict[str, str] | None = None) -> Proc:
        """``python -m lmsim_zenoh ARGS`` in this namespace."""
        return self.start([sys.executable, "-m", "lmsim_zenoh", *args], name or args[0], env=env)

    def run(self, argv: list[str], timeout: float = 30.0, env: dict[str, str] | None = None,
            cwd: Path | None = None) -> subprocess.CompletedProcess:
        """Run ``argv`` in this namespace to completion (killed by PID after ``timeout``)."""
        p = subprocess.Popen(self._wrap(list(argv)), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             stdin=subprocess.DEVNULL, start_new_session=True, cwd=cwd or self.logdir,
                             env={**self.env, **(env or {})})
        try:
            out, err = p.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            out, err = p.communicate(timeout=5)
            raise AssertionError(f"{argv} in {self.ns} timed out after {timeout} s; stdout:\n{out[-2000:]}\n"
                                 f"stderr:\n{err[-2000:]}") from None
        return subprocess.CompletedProcess(argv, p.returncode, out, err)

    def run_lmsim(self, *args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
        return self.run([sys.executable, "-m", "lmsim_zenoh", *args], timeout)

    def link_down(self) -> None:
        _ip("-n", self.ns, "link", "set", self.veth, "down")

    def link_up(self) -> None:
        _ip("-n", self.ns, "link", "set", self.veth, "up")

    def stop_all(self) -> None:
        for p in reversed(self.procs):
            p.stop(timeout=3.0)

    def kill_all(self) -> None:
        for p in self.procs:
            p.kill()


class TwoHosts:
    def __init__(self, a: Host, b: Host) -> None:
        self.a, self.b = a, b

    def __iter__(self) -> Iterator[Host]:
        return iter((self.a, self.b))


@contextlib.contextmanager
def make_two_hosts(logdir: Path | None = None) -> Iterator[TwoHosts]:
    """Two namespaces joined by a veth pair; everything is removed on exit."""
    reason = netns_unavailable()
    if reason:
        pytest.skip(reason)
    k = next(_counter)
    tag = f"{os.getpid()}x{k}"
    own_tmp = logdir is None
    logdir = Path(tempfile.mkdtemp(prefix=f"lmsnet{tag}-")) if logdir is None else logdir
    logdir.mkdir(parents=True, exist_ok=True)
    subnet = k % 250 + 1
    ns_a, ns_b = f"lmsA{tag}", f"lmsB{tag}"
    created: list[str] = []
    hosts: list[Host] = []
    try:
        for ns in (ns_a, ns_b):
            _ip("netns", "add", ns)
            created.append(ns)
        # veth ends created directly inside the namespaces (interface names are per namespace).
        _ip("link", "add", "veth-a", "netns", ns_a, "type", "veth", "peer", "name", "veth-b", "netns", ns_b)
        a = Host(ns_a, "hosta", "veth-a", f"10.231.{subnet}.1", 24, logdir)
        b = Host(ns_b, "hostb", "veth-b", f"10.231.{subnet}.2", 24, logdir)
        for h in (a, b):
            _ip("-n", h.ns, "addr", "add", f"{h.addr}/{h.prefix}", "dev", h.veth)
            _ip("-n", h.ns, "link", "set", "lo", "up")
            _ip("-n", h.ns, "link", "set", h.veth, "up")
            hosts.append(h)
        yield TwoHosts(a, b)
    finally:
        for h in hosts:
            h.stop_all()
        for h in hosts:
            h.kill_all()
        for ns in created:
            # Deleting a namespace also deletes the veth end inside it (and so its peer).
            _ip("netns", "del", ns, check=False)
        if own_tmp:
            shutil.rmtree(logdir, ignore_errors=True)


@pytest.fixture
def two_hosts(tmp_path: Path) -> Iterator[TwoHosts]:
    """Pytest fixture around :func:`make_two_hosts` (import it into the test module)."""
    with make_two_hosts(tmp_path) as th:
        yield th
