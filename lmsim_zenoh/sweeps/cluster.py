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

import logging
import os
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
        client, cluster = _connect(workers, scheduler)
        try:
            n = len(client.scheduler_info().get("workers", {}))
            log.info("Dask cluster %s: %d worker(s); %d run(s) to make", scheduler or "(local)", n, len(specs))
            yield from _results(client, specs, engine)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()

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


def _results(client, specs: list[RunSpec], engine: str) -> Iterator[RunResult]:
    """Submit every run as a task and yield the results as they complete (a lost task as a failed run)."""
    from distributed import as_completed

    token = uuid.uuid4().hex[:8]
    futures = {}
    for s in specs:
        fut = client.submit(execute, s, engine, key=f"lmsim-{s.run_id}-{token}", pure=False)
        futures[fut.key] = (fut, s)
    pending = as_completed([f for f, _ in futures.values()])
    for fut in pending:
        spec = futures.pop(fut.key)[1]
        try:
            res = fut.result()
        except Exception as e:
            res = RunResult(spec.run_id, "failed", error=f"task lost: {type(e).__name__}: {e}", engine=engine)
        fut.release()  # the cluster may forget the run's files now: the client has them
        del fut
        yield res
