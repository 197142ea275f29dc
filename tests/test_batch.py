"""``lmsim batch``: sweep files, the runs they plan, results tables, and a small sweep end to end on Dask
(results.csv against every run's summary.json, a second start skips everything, a failing run is reported
while the others complete)."""

from __future__ import annotations

import csv
import io
import json
import os
import signal
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from conftest import ROOT

from lmsim_zenoh.core.config import ConfigError
from lmsim_zenoh.core.options import WORDS, OptionError, from_table, opt, parse_argv, to_argv
from lmsim_zenoh.launch.launchfile import RunRequest, apply_overrides, load_run_launch, parse_override
from lmsim_zenoh.sweeps.engines import RunResult
from lmsim_zenoh.sweeps.results import RunStore, collect, write_markdown
from lmsim_zenoh.sweeps.runner import run_batch, serial
from lmsim_zenoh.sweeps.sweep import RunSpec, Sweep, load_sweep, parse_seeds

SMALL = """
description = "two launch files, two seeds"
launch = ["ekf_demo.toml", "track_demo.toml"]
seeds = "0-1"
steps = 200
"""


def write(tmp: Path, text: str, name: str = "sweep.toml") -> Path:
    p = tmp / name
    p.write_text(text)
    return p


# --------------------------------------------------------------------------- sweep files (no runs)

def test_seed_ranges():
    assert parse_seeds("0-3,7,9-10", "x") == [0, 1, 2, 3, 7, 9, 10]
    assert parse_seeds([4, 2, 4], "x") == [4, 2]
    assert parse_seeds(5, "x") == [5]
    for bad in ("3-1", "a", "1-", [1.5], True, -1):
        with pytest.raises(ConfigError):
            parse_seeds(bad, "x")


def test_a_sweep_plans_every_combination(tmp_path):
    sw = load_sweep(write(tmp_path, """
launch = ["ekf_demo.toml", "goal_demo.toml"]
noise = ["low", "high"]
seeds = "0-2"
steps = [100, 200]
goal = [[3, -7]]
[set]
filter = { association = "nearest" }
"""))
    assert len(sw.runs) == 2 * 2 * 3 * 2
    assert len({r.run_id for r in sw.runs}) == len(sw.runs)
    r = sw.runs[0]
    assert (r.launch, r.noise, r.steps, r.seed, r.scenario_name) == ("ekf_demo.toml", "low", 100, 0, "default")
    assert r.goal == ()  # ekf_demo has no planner: the goal is for the launch files that have one
    assert next(x for x in sw.runs if x.launch == "goal_demo.toml").goal == ((3.0, -7.0),)
    assert all(x.overrides == ("filter.association=nearest",) for x in sw.runs)
    assert RunSpec.from_json(json.loads(json.dumps(r.to_json()))) == r


@pytest.mark.parametrize("text, why", [
    ('launch = ["ekf_demo.toml"]\nseeds = "0-1"\nstepz = 3', "unknown key"),
    ('launch = ["nope.toml"]\nseeds = 1', "not found"),
    ('launch = ["ekf_demo.toml"]\nseeds = 1\nnoise = ["loud"]', "noise"),
    ('launch = ["ekf_demo.toml"]\nseeds = 1\n[set]\nplanner = { plan_mode = "auto" }', "no launch file"),
    ('launch = ["ekf_demo.toml"]\nseeds = 1\n[set]\nfilter = { nonsense = 1 }', "nonsense"),
    ('launch = ["ekf_demo.toml"]', "needs launch and seeds"),
])
def test_sweep_mistakes_are_one_line(tmp_path, text, why):
    with pytest.raises((ConfigError, OptionError), match=why):
        load_sweep(write(tmp_path, text))


def test_the_shipped_sweeps_load():
    for p in sorted((ROOT / "configs" / "sweeps").glob("*.toml")):
        recorded = "robot" in tomllib.loads(p.read_text())  # a dataset's sweep: its directory is the user's
        assert load_sweep(p, "mrclam:/data/MRCLAM_Dataset6" if recorded else None).runs, p
    ref = load_sweep("sweeps/reference.toml")
    assert len(ref.runs) == 2 * 10 and {r.steps for r in ref.runs} == {1000}
    kinds = ref.runs[0].overrides[0].split("=", 1)[1].split(",")
    from lmsim_zenoh.filters import FILTERS

    assert sorted(kinds) == sorted(FILTERS)  # every filter


def test_overrides_act_as_the_launch_file():
    assert parse_override("filter.association=nearest") == ("filter", "association", "nearest")
    with pytest.raises(OptionError):
        parse_override("filter=3")
    launch = load_run_launch(RunRequest("ekf_demo.toml", overrides=("filters.association=nearest",
                                                                    "sim.hide_ids=true")))
    by = {n.name: n for n in launch.nodes}
    assert by["filters"].options.association == "nearest" and "association" in by["filters"].set_options
    assert by["sim"].options.hide_ids is True
    with pytest.raises(OptionError, match="planner"):
        apply_overrides(launch, ("planner.plan_mode=auto",))
    with pytest.raises(OptionError):
        load_run_launch(RunRequest("ekf_demo.toml", overrides=("sim.history=lots",)))


def test_repeatable_words_round_trip():
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class Words:
        set_: WORDS = opt((), "x", flag="--set")

    o = parse_argv(Words, ["--set", "a.b=1", "--set=c.d=x y", "--set", "e.f=2", "g.h=3"])
    assert o.set_ == ("a.b=1", "c.d=x y", "e.f=2", "g.h=3")  # repeated and several after one flag
    assert parse_argv(Words, to_argv(o)) == o
    assert from_table(Words, {"set_": ["q.r=2"]}).set_ == ("q.r=2",)


# --------------------------------------------------------------------------- tables (no runs)

def _fake(spec: RunSpec, ate: float, ok: bool = True) -> RunResult:
    summary = {"steps": spec.steps, "seed": spec.seed, "wall_s": 0.1, "steps_per_s": 1.0, "filters": {
        "ekf_slam": {"steps": spec.steps, "ate_rmse": ate, "mean_nees": 3.0 + ate, "landmark_rmse": None},
        "naive": {"steps": spec.steps, "ate_rmse": 10 * ate, "mean_nees": 9.0, "landmark_rmse": None}},
        "collisions": 0}
    return RunResult(spec.run_id, "ok" if ok else "failed", "" if ok else "boom", 0.5, "inproc", "h", 1,
                     {"summary.json": json.dumps(summary).encode()} if ok else {})


def test_medians_and_p90(tmp_path):
    sw = load_sweep(write(tmp_path, 'launch = ["ekf_demo.toml"]\nseeds = "0-9"\nsteps = 10\nnoise = ["low", "high"]'))
    store = RunStore(tmp_path / "out")
    for k, s in enumerate(sw.runs):
        store.save(s, _fake(s, ate=float(k % 10 + 1), ok=s.run_id != sw.runs[-1].run_id))
    rows = collect(sw, store)
    assert len([r for r in rows if not r.ok]) == 1
    text = write_markdown(sw, rows, tmp_path / "r.md", "lmsim batch x")
    table = {tuple(c.strip() for c in ln.strip("|").split("|")[:3]): ln
             for ln in text.splitlines() if ln.startswith("| noise")}
    # low: ate 1..10 -> median 5.5, p90 9.1; high: 1..9 (seed 9 failed) -> median 5, p90 8.2
    assert "| 5.5 | 9.1 |" in table[("noise low", "ekf_slam", "10")]
    assert "| 5 | 8.2 |" in table[("noise high", "ekf_slam", "9")]
    assert "| 55 | 91 |" in table[("noise low", "naive", "10")]
    assert "Failed runs" in text and "boom" in text
    import cv2

    from lmsim_zenoh.sweeps.plot import PANEL_H, PANEL_W, write_results_png

    img = cv2.imread(str(write_results_png(rows, tmp_path / "r.png", "t")))
    assert img.shape[:2] == (40 + 2 * PANEL_H, 2 * PANEL_W)  # a row per condition, a panel per metric
    assert (img < 128).any(axis=2).mean() > 0.01  # boxes, dots, axes and labels are drawn


# --------------------------------------------------------------------------- end to end

def _batch(*args: str, cwd: Path, timeout: float = 240) -> subprocess.CompletedProcess:
    p = subprocess.Popen([sys.executable, "-m", "lmsim_zenoh", "batch", *args], cwd=cwd, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        out, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        out, err = p.communicate(timeout=10)
        raise AssertionError(f"lmsim batch timed out; stderr:\n{err[-3000:]}") from None
    return subprocess.CompletedProcess(p.args, p.returncode, out, err)


def _csv(path: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(path.read_text())))


def _same(cell: str, value) -> bool:
    if value is None:
        return cell == ""
    if isinstance(value, bool):
        return cell == str(value).lower()
    if isinstance(value, float):
        return float(cell) == value
    if isinstance(value, list):
        return json.loads(cell) == value
    return cell == str(value)


def test_small_sweep_end_to_end_on_dask(tmp_path):
    sweep = write(tmp_path, SMALL)
    out = tmp_path / "out"
    r = _batch(str(sweep), "--out", str(out), "--workers", "2", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "4/4 runs (0 failed)" in r.stderr and "ETA" in r.stderr
    rows = _csv(out / "results.csv")
    runs = sorted((out / "runs").iterdir())
    assert len(runs) == 4
    assert len(rows) == 2 * 2 + 2 * 1  # ekf_demo: ekf_slam + naive; track_demo: ekf_slam
    for row in rows:
        assert row["status"] == "ok" and row["engine"] == "inproc", row
        d = out / "runs" / row["run_id"]
        summary = json.loads((d / "summary.json").read_text())
        m = summary["filters"][row["filter"]]
        for k, v in m.items():
            assert _same(row["filter_steps" if k == "steps" else k], v), (row["run_id"], k)
        for k in ("true_landmarks_seen", "laps", "collisions", "steps_per_s"):  # the run's own metrics
            assert _same(row[k], summary.get(k)), k  # (laps and collisions only with a planner and a grid)
        assert row["seed"] == str(summary["seed"]) and row["steps"] == "200"
        assert len((d / "truth.tum").read_text().splitlines()) == 200
        assert not (d / "summary.png").exists()  # summary_png = false
    md = (out / "results.md").read_text()
    assert "| ekf_demo / default | ekf_slam | 2 |" in md and "| track_demo / track | ekf_slam | 2 |" in md
    assert (out / "results.png").read_bytes()[:4] == b"\x89PNG"

    # Started again: every run is done, nothing is made again (the run folders are untouched).
    stamps = {p.name: (p / "run.json").stat().st_mtime_ns for p in runs}
    r2 = _batch(str(sweep), "--out", str(out), "--workers", "2", cwd=tmp_path)
    assert r2.returncode == 0, r2.stderr[-3000:]
    assert "4 done before" in r2.stderr
    assert {p.name: (p / "run.json").stat().st_mtime_ns for p in runs} == stamps
    assert _csv(out / "results.csv") == rows


def test_ctrl_c_loses_no_completed_run(tmp_path):
    """SIGINT once a run is in: exit 130, the results of the runs made so far; started again, the rest."""
    import time

    sweep = write(tmp_path, 'launch = ["ekf_demo.toml"]\nseeds = "0-5"\nsteps = 300\n')
    out = tmp_path / "out"
    p = subprocess.Popen([sys.executable, "-m", "lmsim_zenoh", "batch", str(sweep), "--out", str(out), "--workers",
                          "1"], cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                         start_new_session=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        end = time.monotonic() + 120
        while not list(out.glob("runs/*/run.json")):
            assert p.poll() is None and time.monotonic() < end, "no run completed"
            time.sleep(0.05)
        p.send_signal(signal.SIGINT)
        err = p.communicate(timeout=60)[1]
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(10)
    assert p.returncode == 130, err[-3000:]
    made = {r["run_id"] for r in _csv(out / "results.csv")}
    assert 1 <= len(made) < 6 and all((out / "runs" / m / "summary.json").exists() for m in made)
    assert not list((out / "runs").glob(".*.part"))
    r = _batch(str(sweep), "--out", str(out), "--workers", "1", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"{len(made)} done before" in r.stderr
    assert len({row["run_id"] for row in _csv(out / "results.csv")}) == 6


def test_a_failing_run_is_reported_and_the_rest_complete(tmp_path):
    sw = load_sweep(write(tmp_path, """
launch = ["ekf_demo.toml"]
scenarios = ["scenarios/default.toml", "scenarios/no_such_scenario.toml"]
seeds = "3"
steps = 100
"""))
    out = tmp_path / "out"
    res = run_batch(sw, out, "inproc", serial, stream=io.StringIO())
    assert (res.made, res.failed) == (2, 1)
    rows = _csv(out / "results.csv")
    bad = [r for r in rows if r["status"] != "ok"]
    assert len(bad) == 1 and "no_such_scenario" in bad[0]["error"] and bad[0]["status"] == "failed"
    good = [r for r in rows if r["status"] == "ok"]
    assert {r["filter"] for r in good} == {"ekf_slam", "naive"}
    assert "no_such_scenario" in (out / "results.md").read_text()
    # Again: the good run is skipped, the failed one is tried again (and fails again).
    res2 = run_batch(sw, out, "inproc", serial, stream=io.StringIO())
    assert (res2.skipped, res2.made, res2.failed) == (1, 1, 1)


def test_a_changed_sweep_makes_its_runs_again(tmp_path):
    text = 'launch = ["ekf_demo.toml"]\nseeds = 0\nsteps = 50\n'
    out = tmp_path / "out"
    assert run_batch(load_sweep(write(tmp_path, text)), out, "inproc", serial, stream=io.StringIO()).made == 1
    sw2 = load_sweep(write(tmp_path, text + '[set]\nfilter = { type = "ekf_slam" }\n'))
    res = run_batch(sw2, out, "inproc", serial, stream=io.StringIO())
    assert (res.skipped, res.made) == (0, 1)  # same run id, another spec: made again
    assert [r["filter"] for r in _csv(out / "results.csv")] == ["ekf_slam"]


def test_cli_mistakes_exit_2(tmp_path):
    r = _batch(str(write(tmp_path, 'launch = ["ekf_demo.toml"]\nseeds = "x"')), cwd=tmp_path, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "seed" in r.stderr, r.stderr
    r = _batch(str(tmp_path / "missing.toml"), cwd=tmp_path, timeout=60)
    assert r.returncode == 2 and "not found" in r.stderr, r.stderr
    r = _batch(str(write(tmp_path, SMALL)), "--scheduler", "localhost:1", cwd=tmp_path, timeout=60)
    assert r.returncode == 2 and "tcp://" in r.stderr, r.stderr


def test_sweep_type_is_plain_data():
    """RunSpecs go to Dask workers on other machines: they pickle, and hold no paths of this machine
    for the project's own files."""
    import pickle

    sw: Sweep = load_sweep("sweeps/smoke.toml")
    assert pickle.loads(pickle.dumps(sw.runs)) == sw.runs
    assert all(not Path(r.launch).is_absolute() for r in sw.runs)
