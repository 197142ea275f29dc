"""A batch from start to end: skip what is done, make the rest with an executor, store each run as it
completes, show progress, write results.csv, results.md and results.png (also after Ctrl-C, for the runs
made so far).

An executor is ``(specs, engine) -> iterator of RunResult`` in completion order: :func:`serial` here
(tests, no Dask), :func:`lmsim_zenoh.sweeps.cluster.dask_executor` for a Dask cluster.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from lmsim_zenoh.sweeps.engines import RunResult, execute
from lmsim_zenoh.sweeps.plot import write_results_png
from lmsim_zenoh.sweeps.results import RunStore, collect, write_csv, write_markdown
from lmsim_zenoh.sweeps.sweep import RunSpec, Sweep

Executor = Callable[[list[RunSpec], str], Iterable[RunResult]]


def serial(specs: list[RunSpec], engine: str) -> Iterator[RunResult]:
    """One run after the other in this process."""
    for s in specs:
        yield execute(s, engine)


def _clock(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


class Progress:
    """A progress bar with ETA on a terminal (one line redrawn), else a line per completed run."""

    def __init__(self, total: int, skipped: int, stream: IO[str], width: int = 28) -> None:
        self.total, self.skipped, self.stream, self.width = total, skipped, stream, width
        self.done = self.failed = 0
        self.t0 = time.monotonic()
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.last = ""

    def line(self) -> str:
        el = time.monotonic() - self.t0
        frac = self.done / self.total if self.total else 1.0
        bar = "#" * int(round(frac * self.width))
        eta = _clock(el / self.done * (self.total - self.done)) if self.done else "?"
        skip = f", {self.skipped} done before" if self.skipped else ""
        return (f"[{bar:<{self.width}}] {self.done}/{self.total} runs ({self.failed} failed{skip})  "
                f"{_clock(el)} elapsed, ETA {eta}")

    def update(self, res: RunResult) -> None:
        self.done += 1
        self.failed += not res.ok
        self.last = f"{res.run_id}: {res.status} on {res.host} in {res.wall_s:.1f} s" + (
            f" ({res.error})" if res.error else "")
        if self.tty:
            self.stream.write("\r\033[K" + self.line())
            if not res.ok:
                self.stream.write(f"\n  {self.last}\n")
        else:
            self.stream.write(f"{self.line()}  {self.last}\n")
        self.stream.flush()

    def start(self) -> None:
        if self.tty:
            self.stream.write(self.line())
            self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


@dataclass
class Outcome:
    planned: int
    skipped: int
    made: int
    failed: int
    interrupted: bool
    wall_s: float
    results: dict[str, Path]


def run_batch(sweep: Sweep, out_dir: str | Path, engine: str, executor: Executor = serial, rerun: bool = False,
              stream: IO[str] | None = None, command: str = "",
              interrupts: tuple[type[BaseException], ...] = (KeyboardInterrupt,)) -> Outcome:
    """Make the sweep's runs that are not done yet into ``out_dir`` and write the results of all of them.
    ``interrupts``: the exceptions that stop the batch early (Ctrl-C, SIGTERM); the results are written for the
    runs made so far."""
    store = RunStore(out_dir)
    store.root.mkdir(parents=True, exist_ok=True)
    todo = [s for s in sweep.runs if rerun or not store.done(s)]
    by_id = {s.run_id: s for s in todo}
    prog = Progress(len(todo), len(sweep.runs) - len(todo), stream or sys.stderr)
    t0 = time.perf_counter()
    interrupted = False
    results = iter(executor(todo, engine)) if todo else iter(())
    prog.start()
    try:
        for res in results:
            store.save(by_id[res.run_id], res)  # at once: a crash or Ctrl-C later loses no completed run
            prog.update(res)
    except interrupts:
        interrupted = True
    finally:
        close = getattr(results, "close", None)
        if close is not None:
            close()  # stop the cluster, cancel what is left
        prog.close()
    rows = collect(sweep, store)
    paths = {"csv": store.root / "results.csv", "md": store.root / "results.md", "png": store.root / "results.png"}
    write_csv(rows, paths["csv"])
    write_markdown(sweep, rows, paths["md"], command)
    write_results_png(rows, paths["png"], title=sweep.description or sweep.path.stem)
    return Outcome(len(sweep.runs), len(sweep.runs) - len(todo), prog.done, prog.failed, interrupted,
                   time.perf_counter() - t0, paths)
