"""A batch's directory: one folder per run as it completes, and the tables made from all of them.

    DIR/runs/<run-id>/   the run's files (truth.tum, <filter>.tum, summary.json, summary.png) and run.json
                         (its spec, status, error, engine, host, wall time): written complete or not at all
    DIR/results.csv      one row per run x filter: the run's values, every summary.json metric, status
    DIR/results.md       medians and p90 per filter x condition

A run is done when its run.json says ok for the same spec: a batch started again skips it. No Dask here.
"""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lmsim_zenoh.sweeps.engines import RunResult
from lmsim_zenoh.sweeps.sweep import RunSpec, Sweep, label

RUN_COLUMNS = ["run_id", "launch", "scenario", "noise", "seed", "steps", "filter"]
TAIL_COLUMNS = ["wall_s", "engine", "host", "status", "error"]
# summary.json keys that are not metrics of the run (they are columns already, or bookkeeping)
NOT_METRICS = {"filters", "nodes", "config", "seed", "steps", "wall_s", "ignored_states", "ignored_filters", "source",
               "noise"}
REPORT_METRICS = ("ate_rmse", "mean_nees", "mean_pos_err", "landmark_rmse")


class RunStore:
    def __init__(self, out_dir: str | Path) -> None:
        self.root = Path(out_dir)
        self.runs = self.root / "runs"

    def dir(self, run_id: str) -> Path:
        return self.runs / run_id

    def record(self, run_id: str) -> dict[str, Any] | None:
        try:
            return json.loads((self.dir(run_id) / "run.json").read_text())
        except (OSError, ValueError):
            return None

    def summary(self, run_id: str) -> dict[str, Any] | None:
        try:
            return json.loads((self.dir(run_id) / "summary.json").read_text())
        except (OSError, ValueError):
            return None

    def done(self, spec: RunSpec) -> bool:
        """Finished before with this very spec (a changed sweep makes its runs again)."""
        rec = self.record(spec.run_id)
        return (rec is not None and rec.get("status") == "ok" and rec.get("spec") == spec.to_json()
                and self.summary(spec.run_id) is not None)

    def save(self, spec: RunSpec, res: RunResult) -> None:
        """Write the run's folder next to its place, then move it there: a crash leaves it whole or absent."""
        self.runs.mkdir(parents=True, exist_ok=True)
        tmp = self.runs / f".{spec.run_id}.part"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        for name, data in res.files.items():
            (tmp / Path(name).name).write_bytes(data)
        record = {"spec": spec.to_json(), "status": res.status, "error": res.error, "engine": res.engine,
                  "host": res.host, "pid": res.pid, "wall_s": res.wall_s, "files": sorted(res.files)}
        if res.log_tail:
            record["log_tail"] = res.log_tail
        (tmp / "run.json").write_text(json.dumps(record, indent=2) + "\n")
        final = self.dir(spec.run_id)
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, list | dict):
        return json.dumps(v)
    return str(v)


@dataclass
class Row:
    """One run x filter (or one failed run)."""

    spec: RunSpec
    filter: str
    metrics: dict[str, Any]  # the filter's metrics, then the run's
    record: dict[str, Any]

    @property
    def ok(self) -> bool:
        return self.record.get("status") == "ok"


def collect(sweep: Sweep, store: RunStore) -> list[Row]:
    """The rows of every run of the sweep that has a record, in the sweep's order."""
    rows: list[Row] = []
    for spec in sweep.runs:
        rec = store.record(spec.run_id)
        if rec is None or rec.get("spec") != spec.to_json():
            continue  # not made (yet) with this spec
        summary = store.summary(spec.run_id) if rec.get("status") == "ok" else None
        if summary is None:
            rows.append(Row(spec, "", {}, rec if rec.get("status") != "ok" else
                            {**rec, "status": "failed", "error": "summary.json missing"}))
            continue
        run_metrics = {("pipeline_wall_s" if k == "wall_s" else k): v for k, v in summary.items()
                       if k not in NOT_METRICS - {"wall_s"}}
        run_metrics.update(_recorded(summary))
        for name, m in summary.get("filters", {}).items():
            fm = {("filter_steps" if k == "steps" else k): v for k, v in m.items()}
            rows.append(Row(spec, name, {**fm, **run_metrics}, rec))
    return rows


def _recorded(summary: dict) -> dict[str, Any]:
    """A recorded run's (a dataset's) columns: its robot and the noise announced to the filters."""
    src = summary.get("source")
    if not isinstance(src, dict):
        return {}
    noise = summary.get("noise") if isinstance(summary.get("noise"), dict) else {}
    return {"robot": src.get("robot"), "noise_source": src.get("noise"),
            **{f"noise_{k}": v for k, v in noise.items()}}


def write_csv(rows: list[Row], path: Path) -> None:
    metric_cols: list[str] = []
    for r in rows:
        metric_cols += [k for k in r.metrics if k not in metric_cols]
    cols = RUN_COLUMNS + metric_cols + TAIL_COLUMNS
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        s, rec = r.spec, r.record
        base = [s.run_id, label(s.launch), s.scenario_name, s.noise or "", s.seed, s.steps, r.filter]
        tail = [rec.get("wall_s"), rec.get("engine"), rec.get("host"), rec.get("status"), rec.get("error", "")]
        w.writerow([_cell(v) for v in base + [r.metrics.get(c) for c in metric_cols] + tail])
    path.write_text(buf.getvalue())


def condition_label(cond: tuple[str, str, str, int], varying: set[int]) -> str:
    """The parts of a condition that vary across the sweep (launch, scenario, noise, steps)."""
    names = ("", "", "noise ", "steps ")
    parts = [f"{names[i]}{cond[i]}" for i in range(4) if i in varying and cond[i] != ""]
    return " / ".join(parts) or "all runs"


def varying_parts(rows: list[Row]) -> set[int]:
    conds = {r.spec.condition() for r in rows}
    return {i for i in range(4) if len({c[i] for c in conds}) > 1}


def conditions(rows: list[Row]) -> dict[tuple, dict[str, list[Row]]]:
    """condition -> filter -> its ok rows, both in first-seen order."""
    out: dict[tuple, dict[str, list[Row]]] = {}
    for r in rows:
        if r.ok:
            out.setdefault(r.spec.condition(), {}).setdefault(r.filter, []).append(r)
    return out


def values(rows: list[Row], metric: str) -> list[float]:
    return [float(r.metrics[metric]) for r in rows if isinstance(r.metrics.get(metric), int | float)
            and not isinstance(r.metrics.get(metric), bool)]


def _stat(v: list[float]) -> tuple[str, str]:
    if not v:
        return "n/a", "n/a"
    return f"{statistics.median(v):.4g}", f"{float(np.percentile(v, 90)):.4g}"


def write_markdown(sweep: Sweep, rows: list[Row], path: Path, command: str = "") -> str:
    """The report table: per condition and filter, the runs and median / p90 of the main metrics."""
    failed = [r for r in rows if not r.ok]
    made = {r.spec.run_id for r in rows}
    varying = varying_parts(rows)
    fixed = [f"{k} {v[0]}" for k, v in zip(("launch", "scenario", "noise", "steps"),
                                           (sweep.dims.get("launch", []), sweep.dims.get("scenario", []),
                                            sweep.dims.get("noise", []), sweep.dims.get("steps", [])), strict=True)
             if len(v) == 1 and v[0] not in (None, "")]
    lines = [f"# {sweep.description or sweep.path.stem}", ""]
    if command:
        lines += [f"Made by `{command}`.", ""]
    seeds = sweep.dims.get("seeds", [])
    robots = sorted({r.robot for r in sweep.runs if r.robot is not None})
    over = f"the seeds and robots {_ranges(robots)}" if robots else "the seeds"
    lines += [f"{len(made)} of {len(sweep.runs)} runs made, {len(failed)} failed; seeds {_ranges(seeds)}"
              + (f"; {', '.join(fixed)}" if fixed else "") + f". Median and 90th percentile over {over}.", ""]
    head = ["condition", "filter", "runs"] + [f"{m} {q}" for m in REPORT_METRICS for q in ("median", "p90")]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for cond, by_filter in conditions(rows).items():
        for name, rs in by_filter.items():
            cells = [condition_label(cond, varying), name, str(len(rs))]
            for m in REPORT_METRICS:
                cells += _stat(values(rs, m))
            lines.append("| " + " | ".join(cells) + " |")
    if failed:
        lines += ["", "Failed runs:", ""]
        lines += [f"- `{r.spec.run_id}`: {r.record.get('error', '')}" for r in failed]
    text = "\n".join(lines) + "\n"
    path.write_text(text)
    return text


def _ranges(seeds: list[int]) -> str:
    out, i = [], 0
    while i < len(seeds):
        j = i
        while j + 1 < len(seeds) and seeds[j + 1] == seeds[j] + 1:
            j += 1
        out.append(str(seeds[i]) if i == j else f"{seeds[i]}-{seeds[j]}")
        i = j + 1
    return ",".join(out)
