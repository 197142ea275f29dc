"""``lmsim batch SWEEP.toml --out DIR``: every run of a sweep (launch files x scenarios x noise x seeds x
steps), as tasks on a Dask cluster, into DIR/runs/<run-id>/, then DIR/results.csv, results.md and
results.png.

``--engine inproc`` (default) runs each run's nodes in one process by direct calls; ``--engine bus``
runs each as ``lmsim demo --headless`` with its own router. Both write the same TUM files. By default
the runs go to an embedded local cluster of ``--workers`` processes; ``--scheduler tcp://HOST:8786``
sends them to an existing Dask cluster (``dask scheduler`` / ``dask worker tcp://HOST:8786`` on
machines with lmsim-zenoh installed). Runs already finished in DIR are skipped; a failed run is
reported in results.csv and the batch goes on (exit status 1 when any failed).
"""

from __future__ import annotations

import logging
import shlex
import sys
from dataclasses import dataclass

from lmsim_zenoh.core import options as O
from lmsim_zenoh.runtime.bus import Shutdown
from lmsim_zenoh.runtime.node import Tool
from lmsim_zenoh.sweeps.cluster import ClusterError, dask_executor, default_workers
from lmsim_zenoh.sweeps.engines import ENGINES
from lmsim_zenoh.sweeps.runner import run_batch
from lmsim_zenoh.sweeps.sweep import load_sweep

log = logging.getLogger("lmsim.batch")


@dataclass(frozen=True)
class BatchOptions:
    sweep: str = O.opt("", "sweep file (TOML; as given, then in configs/, e.g. sweeps/reference.toml)",
                       positional=True, metavar="SWEEP.toml")
    out: str = O.opt("out/batch", "output directory (runs/, results.csv, results.md, results.png)", metavar="DIR")
    engine: str = O.opt("inproc", "inproc: a run's nodes in one process; bus: lmsim demo --headless per run",
                        choices=ENGINES)
    workers: int | None = O.opt(None, "local Dask worker processes (one thread each); default: the cores")
    scheduler: str | None = O.opt(None, "an existing Dask scheduler (its workers make the runs) instead of a "
                                  "local cluster", metavar="tcp://HOST:8786")
    rerun: bool = O.opt(False, "make every run again, also those already finished in DIR")
    dataset: str | None = O.opt(None, "the recorded dataset of every run (KIND:DIR, e.g. mrclam:/data/MRCLAM6), "
                                "over the sweep file's dataset", metavar="KIND:DIR")

    def check(self) -> None:
        if not self.sweep:
            raise ValueError("give a sweep file, e.g. lmsim batch sweeps/reference.toml --out out/ref")
        if self.workers is not None and self.workers < 1:
            raise ValueError("--workers must be >= 1")
        if self.workers is not None and self.scheduler:
            raise ValueError("--workers is for the local cluster; the scheduler's cluster has its own workers")


def run(o: BatchOptions, bc) -> int:
    sweep = load_sweep(o.sweep, o.dataset)
    executor = dask_executor(o.workers, o.scheduler)
    where = o.scheduler or f"{o.workers or default_workers()} local worker(s)"
    log.info("%s: %d runs, engine %s, on %s, into %s", sweep.path.name, len(sweep.runs), o.engine, where, o.out)
    command = " ".join(["lmsim batch", *map(shlex.quote, sys.argv[sys.argv.index("batch") + 1:])]) \
        if "batch" in sys.argv else f"lmsim batch {o.sweep} --out {o.out}"
    try:
        res = run_batch(sweep, o.out, o.engine, executor, rerun=o.rerun, command=command,
                        interrupts=(KeyboardInterrupt, Shutdown))
    except ClusterError as e:
        log.error("%s", e)
        return 1
    wrote = ", ".join(str(p) for p in res.results.values())
    if res.interrupted:  # one line: what was kept, and how to go on
        log.error("interrupted: %d of %d run(s) made (%d failed), %d done before, kept in %s; the same command "
                  "makes the rest; wrote %s", res.made, res.planned - res.skipped, res.failed, res.skipped, o.out,
                  wrote)
        return 130
    log.info("%d run(s): %d made (%d failed), %d done before, in %.1f s; wrote %s", res.planned, res.made,
             res.failed, res.skipped, res.wall_s, wrote)
    return 1 if res.failed else 0


TOOL = Tool("batch", "run a sweep of headless runs (seeds x noise x launch files) on Dask", BatchOptions, run,
            stop_deadline=30.0)  # after Ctrl-C: stop the cluster and write the results of the runs made
