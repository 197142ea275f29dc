"""Runs as tasks on a Dask distributed cluster: an embedded local one (worker processes, one thread each),
or an existing scheduler whose workers run on other machines::

    dask scheduler --port 8786                               # machine A
    dask worker tcp://A:8786 --nworkers 2 --nthreads 1       # machines B, C, ... (lmsim-zenoh installed)
    lmsim batch configs/sweeps/reference.toml --out DIR --scheduler tcp://A:8786

Each task is :func:`lmsim_zenoh.sweeps.engines.execute` of one picklable RunSpec; it returns the run's
files' contents, so the results come back to the client's DIR whether or not the machines share a
filesystem.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import threading
import uuid
from collections.abc import Iterator

from lmsim_zenoh.core.options import UsageError
from lmsim_zenoh.sweeps.engines import RunResult, execute
from lmsim_zenoh.sweeps.sweep import RunSpec

log = logging.getLogger("lmsim.batch")
CONNECT_TIMEOUT_S = 20.0


class ClusterError(Exception):
    """The scheduler cannot be reached or the cluster cannot start; ``str(e)`` says which."""


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


def dask_executor(workers: int | None = None, scheduler: str | None = None):
    """The executor (see :mod:`lmsim_zenoh.sweeps.runner`) for a local cluster of ``workers`` processes, or for
    the cluster of ``scheduler`` (``tcp://HOST:8786``)."""
    if scheduler is not None and not scheduler.startswith(("tcp://", "tls://", "inproc://")):
        raise UsageError(f"--scheduler {scheduler!r}: expected an address like tcp://HOST:8786")

    def run(specs: list[RunSpec], engine: str) -> Iterator[RunResult]:
        with _signals_as_a_flag() as stop:
            client, cluster = _connect(workers, scheduler)
            try:
                n = len(client.scheduler_info().get("workers", {}))
                log.info("Dask cluster %s: %d worker(s); %d run(s) to make", scheduler or "(local)", n, len(specs))
                yield from _results(client, specs, engine, stop, window=max(4, 4 * n))
            finally:
                _close(client, cluster)

    return run


def _connect(workers: int | None, scheduler: str | None):
    """(client, cluster): a client of ``scheduler``'s cluster (cluster None), else of a new local cluster."""
    try:
        from distributed import Client, LocalCluster
    except ImportError as e:  # a runtime dependency, but say what is missing rather than a traceback
        raise ClusterError(f"Dask distributed is not installed ({e}): pip install 'dask[distributed]'") from None
    logging.getLogger("distributed").setLevel(logging.ERROR)
    cluster = None
    try:
        if scheduler is not None:
            return Client(scheduler, timeout=CONNECT_TIMEOUT_S), None
        cluster = LocalCluster(n_workers=workers or default_workers(), threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=logging.ERROR)
        return Client(cluster), cluster
    except (OSError, TimeoutError) as e:
        if cluster is not None:
            cluster.close()
        raise ClusterError(f"cannot reach the Dask scheduler {scheduler or '(local)'}: {e}") from None


class Interrupted(KeyboardInterrupt):
    """SIGINT, SIGTERM or SIGHUP during a batch on Dask: ``str(e)`` is the signal's name."""


@contextlib.contextmanager
def _signals_as_a_flag() -> Iterator[threading.Event]:
    """While a batch runs on Dask, a stop signal only sets a flag, which the result loop checks: an exception
    raised at a random point inside Dask's client (a submit, a close) left it broken and ended in its own
    TypeError traceback. The flag's loop raises :class:`Interrupted` at a point of its own choosing."""
    stop = threading.Event()
    stop.signal = ""  # type: ignore[attr-defined]
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    sigs = [sig for sig in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None)) if sig is not None]

    def on_signal(signum: int, frame: object) -> None:
        stop.signal = stop.signal or signal.Signals(signum).name  # type: ignore[attr-defined]
        stop.set()

    old = {sig: signal.signal(sig, on_signal) for sig in sigs}
    try:
        yield stop
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def _close(client, cluster) -> None:
    """Close the client and the local cluster; an error of Dask's while doing so is only logged (the results
    are the client's already)."""
    for what in (client, cluster):
        if what is None:
            continue
        try:
            what.close()
        except Exception as e:
            log.debug("closing %s: %s", type(what).__name__, e)


def _results(client, specs: list[RunSpec], engine: str, stop: threading.Event | None = None,
             window: int = 8) -> Iterator[RunResult]:
    """Submit the runs as tasks, at most ``window`` at a time (100,000 runs are not 100,000 futures: the
    batch starts at once and stops at once), and yield the results as they complete (a lost task as a
    failed run). Raises :class:`Interrupted` once ``stop`` is set."""
    from distributed import as_completed

    token = uuid.uuid4().hex[:8]
    todo = iter(specs)
    by_key: dict[str, RunSpec] = {}
    pending = as_completed()

    def top_up() -> None:
        while pending.count() < window and (s := next(todo, None)) is not None:
            fut = client.submit(execute, s, engine, key=f"lmsim-{s.run_id}-{token}", pure=False)
            by_key[fut.key] = s
            pending.add(fut)

    top_up()
    while not pending.is_empty():
        if stop is not None and stop.is_set():
            raise Interrupted(getattr(stop, "signal", "") or "SIGINT")
        if not pending.has_ready():
            (stop or threading.Event()).wait(0.05)
            continue
        for fut in pending.next_batch(block=False):
            yield _result(fut, by_key.pop(fut.key), engine)
        top_up()


def _result(fut, spec: RunSpec, engine: str) -> RunResult:
    try:
        res = fut.result()
    except Exception as e:
        res = RunResult(spec.run_id, "failed", error=f"task lost: {type(e).__name__}: {e}", engine=engine)
    fut.release()  # the cluster may forget the run's files now: the client has them
    return res
