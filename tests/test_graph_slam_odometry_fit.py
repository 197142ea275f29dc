"""benchmarks/mrclam_filters.py's odometry diagnosis (issue 26, graph_slam on MRCLAM robot 5): the fit of the
commands to the truth recovers a known calibration, the truth-start what-if gives the true heading at the first
sighting, the command line; on Dataset 6 (when present) robot 5's start as docs/results.md reports it."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import DATASET6
from mrclam_files import write_dataset

from lmsim_zenoh.core import motion
from lmsim_zenoh.core.mrclam import MrclamRun, load_mrclam

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))

from mrclam_filters import fit_odometry, truth_start, turn_pulses  # noqa: E402


def calibrated_run(fwd_scale: float, ang_scale: float, bias: float, steps: int = 6000, dt: float = 0.02) -> MrclamRun:
    """Commands (slow forward, turns of varying sign) and the truth they give when the vehicle executes
    ``fwd_scale`` v and ``ang_scale`` w + ``bias`` (rad/s); a first sighting at step 300."""
    t = dt * np.arange(steps)
    cmd = np.column_stack([0.1 + 0.05 * np.sin(0.05 * t), 0.3 * np.sin(0.31 * t) + 0.1 * np.sin(0.07 * t)])
    pose, truth = np.array([1.0, -2.0, 3.0]), np.zeros((steps, 3))
    for k in range(steps):
        pose = motion.move(pose, fwd_scale * cmd[k, 0] * dt, (ang_scale * cmd[k, 1] + bias) * dt)
        truth[k] = pose
    sightings = [np.zeros((0, 3)) for _ in range(steps)]
    sightings[300] = np.array([[6.0, 2.0, 0.1]])
    return MrclamRun(robot=5, dt=dt, t0=0.0, init_pose=np.array([1.0, -2.0, 3.0]), landmark_ids=np.array([6]),
                     landmark_xy=np.zeros((1, 2)), cmd=cmd, truth=truth, sightings=sightings, counts={})


def test_fit_recovers_a_known_calibration() -> None:
    run = calibrated_run(0.92, 0.95, -0.003)
    f = fit_odometry(run, 50)
    assert f["fwd_scale"] == pytest.approx(0.92, abs=5e-3)  # the chord: low by about turn^2 / 24
    assert f["ang_scale"] == pytest.approx(0.95, abs=2e-3)
    assert f["ang_bias"] == pytest.approx(-0.003, abs=2e-4)
    assert f["first_sighting"] == 300
    # up to the first sighting: the commanded heading change and the executed one
    assert f["heading_cmd"] == pytest.approx(run.cmd[:300, 1].sum() * run.dt)
    assert f["heading_true"] == pytest.approx(0.95 * f["heading_cmd"] - 0.003 * 300 * run.dt, abs=1e-9)
    exact = fit_odometry(calibrated_run(1.0, 1.0, 0.0), 50)
    assert exact["fwd_scale"] == pytest.approx(1.0, abs=5e-3) and exact["ang_scale"] == pytest.approx(1.0, abs=1e-9)


def test_truth_start_gives_the_true_heading_at_the_first_sighting_only() -> None:
    run = calibrated_run(0.92, 0.6, 0.0)
    after = truth_start(run)
    f = fit_odometry(after, 1)
    assert f["heading_cmd"] == pytest.approx(f["heading_true"], abs=1e-12)
    assert fit_odometry(run, 1)["heading_cmd"] != pytest.approx(f["heading_true"], abs=0.01)
    np.testing.assert_array_equal(after.cmd[300:], run.cmd[300:])  # nothing after it changes
    np.testing.assert_array_equal(after.cmd[:, 0], run.cmd[:, 0])
    with pytest.raises(ValueError, match="does not fit"):
        fit_odometry(run, run.steps + 1)


def test_turn_pulses_are_the_isolated_turns_and_what_they_executed() -> None:
    steps, dt = 2000, 0.02
    cmd = np.zeros((steps, 2))
    cmd[:, 0] = 0.1
    cmd[200:225, 1] = -0.4  # 0.5 s, executed at half
    cmd[228:230, 1] = -0.4  # 3 steps later: the same turn
    cmd[600:610, 1] = 0.5  # 0.2 s, executed in full
    cmd[640:650, 1] = 0.5  # 30 steps later: neither is isolated
    cmd[1000:1100, 1] = 0.2  # 2 s, executed in full
    gain = np.ones(steps)
    gain[200:230] = 0.5
    pose, truth = np.zeros(3), np.zeros((steps, 3))
    for k in range(steps):
        pose = motion.move(pose, cmd[k, 0] * dt, gain[k] * cmd[k, 1] * dt)
        truth[k] = pose
    run = MrclamRun(robot=1, dt=dt, t0=0.0, init_pose=np.zeros(3), landmark_ids=np.array([6]),
                    landmark_xy=np.zeros((1, 2)), cmd=cmd, truth=truth, sightings=[np.zeros((0, 3))] * steps,
                    counts={})
    p = turn_pulses(run)
    np.testing.assert_allclose(p, [[0.6, -0.216, -0.108], [2.0, 0.4, 0.4]], atol=1e-9)


def test_command_line(tmp_path: Path) -> None:
    d = write_dataset(tmp_path / "ds")
    r = subprocess.run([sys.executable, str(BENCH / "mrclam_filters.py"), str(d), "--robots", "1",
                        "--odometry-fit", "1"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "| 1 | 1 |" in r.stdout and "forward scale" in r.stdout
    r = subprocess.run([sys.executable, str(BENCH / "mrclam_filters.py"), str(d), "--robots", "1",
                        "--odometry-fit", "1000"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "does not fit" in r.stderr


def test_what_ifs_run_graph_slam(tmp_path: Path) -> None:
    """--cmd-scale changes the run (a scaled odometry scores differently), --self-fit fits a forward scale near 1
    to a log whose odometry is the true motion plus noise (its turn rate is constant, so the angular scale and
    bias are not told apart there), --truth-start runs."""
    d = write_dataset(tmp_path / "ds")

    def bench(*args: str) -> tuple[dict, str]:
        out = tmp_path / "rows.json"
        r = subprocess.run([sys.executable, str(BENCH / "mrclam_filters.py"), str(d), "--robots", "1", "--filters",
                            "graph_slam", "--json", str(out), *args], capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        return json.loads(out.read_text())[0], r.stderr

    plain, _ = bench()
    scaled, _ = bench("--cmd-scale", "0.8", "1.1")
    assert scaled["smoothed_ate"] != plain["smoothed_ate"]
    _, log = bench("--self-fit", "1")
    fwd, ang = (float(x) for x in log.split("commands scaled by ")[1].split()[:2])
    assert abs(fwd - 1.0) < 0.05 and math.isfinite(ang)
    start, _ = bench("--truth-start")
    assert start["smoothed_ate"] is not None


@pytest.mark.skipif(not DATASET6.is_dir(), reason=f"MRCLAM Dataset 6 not present at {DATASET6}")
def test_dataset6_robot5_start() -> None:
    """Robot 5's second turn before its first sighting is executed at well under half its command: the heading
    there is 0.122 rad off, which no constant calibration (every robot's is 0.87-0.97) explains."""
    f = fit_odometry(load_mrclam(DATASET6, 5), 250)
    assert f["first_sighting"] == 324
    assert f["heading_cmd"] == pytest.approx(-0.288, abs=1e-3) and f["heading_true"] == pytest.approx(-0.166, abs=1e-3)
    assert 0.85 < f["ang_scale"] < 1.0 and 0.85 < f["fwd_scale"] < 1.0
