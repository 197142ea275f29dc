"""MRCLAM robots on one clock (lmsim_zenoh.core.mrclam.load_mrclam_fleet), on small files in the dataset's format
the test writes, and on Dataset 6 when it is present."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import DATASET6
from mrclam_files import ROBOTS, T_BASE, truth_at, write_dataset

from lmsim_zenoh.core.mrclam import load_mrclam, load_mrclam_fleet


def test_a_fleet_of_one_is_the_single_robot_run(tmp_path: Path) -> None:
    d = write_dataset(tmp_path)
    one, fleet = load_mrclam(d, 1), load_mrclam_fleet(d, (1,))
    run = fleet.runs[1]
    assert fleet.robots == (1,) and fleet.steps == one.steps and run.t0 == one.t0 == fleet.t0
    assert np.array_equal(run.cmd, one.cmd) and np.array_equal(run.truth, one.truth)
    assert np.array_equal(run.init_pose, one.init_pose)
    assert all(np.array_equal(a, b) for a, b in zip(run.sightings, one.sightings, strict=True))
    assert {k: run.counts[k] for k in one.counts} == one.counts
    assert fleet.counts["robot_sightings_used"] == 0  # its sighting of robot 2 names no robot of this fleet
    assert sum(s.shape[0] for s in fleet.robot_sightings[1]) == 0


def test_two_robots_on_one_clock_see_each_other(tmp_path: Path) -> None:
    d = write_dataset(tmp_path)
    fleet = load_mrclam_fleet(d)  # every robot subject of Barcodes.dat
    assert fleet.robots == tuple(sorted(ROBOTS))
    singles = {r: load_mrclam(d, r) for r in ROBOTS}
    assert fleet.t0 == max(s.t0 for s in singles.values())  # the later start, the earlier end
    assert fleet.steps <= min(s.steps for s in singles.values())
    start = fleet.t0 - T_BASE
    for r, run in fleet.runs.items():
        assert run.t0 == fleet.t0 and run.steps == fleet.steps
        ends = start + fleet.dt * np.arange(1, fleet.steps + 1)
        assert np.allclose(run.truth[:, :2], truth_at(ends)[:, :2], atol=2e-3)  # the Vicon path, on the common steps
        assert np.allclose(run.cmd.mean(axis=0), [0.25, 0.25 / 1.5], atol=0.01)
        # each robot's file has one sighting of the other robot: at 1.51 s, 1.2 m, -0.3 rad
        rows = [(k, s) for k, s in enumerate(fleet.robot_sightings[r]) if s.size]
        other = next(o for o in ROBOTS if o != r)
        assert len(rows) == 1
        k, s = rows[0]
        assert k == math.floor((1.51 - start) / fleet.dt + 1e-6)
        assert s.tolist() == [[float(other), 1.2, -0.3]]
        assert run.counts["robot_sightings_used"] == 1 and run.counts["misread_barcodes"] == 1
        # the landmark sightings are those of the single-robot loader inside the common steps, but for the two
        # steps the shifted clock cuts at the ends (a stamp has at most one sighting of each of 4 landmarks)
        lo = fleet.t0 - singles[r].t0
        hi = lo + fleet.steps * fleet.dt
        inside = [s for k, s in enumerate(singles[r].sightings)
                  if lo - 1e-9 <= k * fleet.dt and (k + 1) * fleet.dt <= hi + 1e-9]
        assert 0 <= sum(s.shape[0] for s in run.sightings) - sum(s.shape[0] for s in inside) <= 8
    assert fleet.counts["robot_sightings_used"] == 2 and fleet.counts["misread_barcodes"] == 2


@pytest.mark.parametrize("robots, says", [((6,), "not robot subjects"), ((3,), "not robot subjects"),
                                          ((), "not robot subjects")])
def test_bad_fleets(tmp_path: Path, robots: tuple[int, ...], says: str) -> None:
    with pytest.raises(ValueError, match=says):
        load_mrclam_fleet(write_dataset(tmp_path), robots)


def test_no_overlap(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="dt"):
        load_mrclam_fleet(write_dataset(tmp_path), dt=0.0)
    with pytest.raises(ValueError, match="less than one step"):
        load_mrclam_fleet(write_dataset(tmp_path), dt=100.0)


@pytest.mark.skipif(not DATASET6.is_dir(), reason="MRCLAM Dataset 6 not present (set LMSIM_MRCLAM6)")
def test_dataset6_five_robots() -> None:
    fleet = load_mrclam_fleet(DATASET6)
    assert fleet.robots == (1, 2, 3, 4, 5) and fleet.steps > 30_000
    seen = {r: sum(s.shape[0] for s in fleet.robot_sightings[r]) for r in fleet.robots}
    assert all(n > 100 for n in seen.values())
    # every robot sighting of the single-robot loader's count is used or outside the common steps
    assert fleet.counts["robot_sightings_used"] == sum(seen.values())
    assert (fleet.counts["robot_sightings_used"] + fleet.counts["robot_sightings_outside_steps"]
            == fleet.counts["robot_sightings"])


def test_the_benchmark_runs_on_written_files(tmp_path: Path) -> None:
    """benchmarks/mrclam_coop.py prints a row per robot and filter; a wrong directory is one line and status 2."""
    bench = Path(__file__).resolve().parents[1] / "benchmarks" / "mrclam_coop.py"
    d = write_dataset(tmp_path / "ds")
    out = subprocess.run([sys.executable, str(bench), str(d), "--json", str(tmp_path / "rows.json")],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    rows = json.loads((tmp_path / "rows.json").read_text())["rows"]
    assert {(r["robot"], r["filter"]) for r in rows} == {(r, f) for r in ROBOTS
                                                          for f in ("coop_ekf", "coop_ekf W=lm", "ekf_loc")}
    assert all(r["ate"] < 0.5 for r in rows)
    assert "| 1 | coop_ekf |" in out.stdout and "| 2 | ekf_loc |" in out.stdout
    bad = subprocess.run([sys.executable, str(bench), str(tmp_path / "missing")], capture_output=True, text=True,
                         timeout=300)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "not a directory" in bad.stderr
