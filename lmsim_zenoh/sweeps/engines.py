"""The two ways a batch makes one run; both write the same files, bit for bit.

* ``inproc``: the run's node logics wired by direct calls in this process
  (:func:`lmsim_zenoh.launch.headless.run_inproc`): no Zenoh, no serialisation, no process start-up.
* ``bus``: ``lmsim demo --headless`` as a child process, with its own embedded router on a free
  loopback port and its own namespace, every node its own process, as a user runs it.

:func:`execute` is the Dask task: a plain function of picklable values that runs in a temporary
directory and returns the run's files' contents, so the client (perhaps on another machine, with no
shared filesystem) writes them. A failing run is a result with the error, never an exception.
No Zenoh import here (the bus engine's Zenoh lives in the child process).
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from lmsim_zenoh.launch.headless import plan_run, run_inproc
from lmsim_zenoh.sweeps.sweep import RunSpec

ENGINES = ("inproc", "bus")
BUS_STALL_S = 60.0  # the bus demo gives up after this long without a step
KEEP = re.compile(r"^(truth|[A-Za-z0-9_.-]+)\.tum$|^summary\.(json|png)$")  # what a run returns (no journal)
LOG_TAIL = 20
DATASET_STEPS = 100_000  # a dataset run of unknown length: the timeout counts this many steps (MRCLAM logs: < 50,000)


@dataclass
class RunResult:
    run_id: str
    status: str  # "ok" or "failed"
    error: str = ""
    wall_s: float = 0.0  # the whole run, start-up to files written
    engine: str = ""
    host: str = ""
    pid: int = 0
    files: dict[str, bytes] = field(default_factory=dict)
    log_tail: str = ""  # the bus demo's last lines when it failed

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def execute(spec: RunSpec, engine: str = "inproc") -> RunResult:
    """Make one run with ``engine`` and return its files (see the module doc)."""
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r} (engines: {', '.join(ENGINES)})")
    t0 = time.perf_counter()
    res = RunResult(spec.run_id, "ok", engine=engine, host=socket.gethostname(), pid=os.getpid())
    with tempfile.TemporaryDirectory(prefix="lmsim-run-") as tmp:
        out = Path(tmp) / "run"
        try:
            if engine == "inproc":
                run_inproc(plan_run(spec.request(), out), png=spec.summary_png)
            else:
                _bus(spec, out, res)
            res.files = {p.name: p.read_bytes() for p in sorted(out.iterdir())
                         if p.is_file() and KEEP.match(p.name) and (spec.summary_png or p.name != "summary.png")}
            if "summary.json" not in res.files:
                raise RuntimeError("the run wrote no summary.json")
        # Any failure of one run is that run's result: the batch reports it and goes on.
        except Exception as e:
            res.status, res.error, res.files = "failed", _one_line(e), {}
    res.wall_s = round(time.perf_counter() - t0, 4)
    return res


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split()) or type(e).__name__
    return text if type(e).__name__ in ("ConfigError", "OptionError", "UsageError", "RunError", "RuntimeError") \
        else f"{type(e).__name__}: {text}"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bus_argv(spec: RunSpec, out: Path, port: int) -> list[str]:
    """``lmsim demo --headless`` for ``spec``: its own router on ``port``, its own namespace."""
    argv = [sys.executable, "-m", "lmsim_zenoh", "demo", "--config", spec.launch, "--headless",
            *(["--steps", str(spec.steps)] if spec.steps is not None else []), "--seed", str(spec.seed),
            "--out", str(out),
            "--listen", f"tcp/127.0.0.1:{port}", "--namespace", f"batch-{os.getpid()}-{port}",
            "--stall-timeout", str(BUS_STALL_S), "--log-level", "warning"]
    if spec.noise:
        argv += ["--noise", spec.noise]
    if spec.scenario:
        argv += ["--scenario", spec.scenario]
    if spec.dataset:
        argv += ["--dataset", spec.dataset] + (["--robot", str(spec.robot)] if spec.robot is not None else [])
    for x, y in spec.goal:
        argv += ["--goal", repr(x), repr(y)]
    argv += [f"--set={w}" for w in spec.overrides]
    return argv


def _bus(spec: RunSpec, out: Path, res: RunResult) -> None:
    log_path = out.parent / "demo.log"
    # The guard ends the demo (and so its nodes) when this worker dies, even by kill -9.
    argv = [sys.executable, "-m", "lmsim_zenoh.runtime.guard", str(os.getpid()), *bus_argv(spec, out, _free_port())]
    timeout = 120.0 + (spec.steps if spec.steps is not None else DATASET_STEPS) * 0.05
    with open(log_path, "w") as fh:
        p = subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                             start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:
            rc = p.wait(timeout)
        except subprocess.TimeoutExpired:
            _stop(p)
            rc = None
        except BaseException:  # interrupted (the worker is stopping): take the demo down with us
            _stop(p)
            raise
    if rc != 0:
        lines = log_path.read_text(errors="replace").splitlines()
        res.log_tail = "\n".join(lines[-LOG_TAIL:])
        errors = [ln for ln in lines if re.search(r"error|failed", ln, re.IGNORECASE)]
        why = f"lmsim demo timed out after {timeout:.0f} s" if rc is None else f"lmsim demo exited {rc}"
        raise RuntimeError("; ".join([why, *[" ".join(e.split()) for e in errors[-2:]]]))


def _stop(p: subprocess.Popen) -> None:
    """SIGTERM to the demo's process group (it stops its nodes within 5 s), SIGKILL after 8 s."""
    for sig, wait in ((signal.SIGTERM, 8.0), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(p.pid, sig)
        except ProcessLookupError:
            return
        try:
            p.wait(wait)
            return
        except subprocess.TimeoutExpired:
            continue

