"""The MRCLAM parser (lmsim_zenoh.core.mrclam) on small files in the dataset's format, and on Dataset 6
when it is present."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import DATASET6
from mrclam_files import LANDMARKS, MISREAD, T_BASE, truth_at, write, write_dataset, write_maps

from lmsim_zenoh.core.mrclam import integrate_hold, load_mrclam


def hand_dataset(d: Path) -> Path:
    """A dataset small enough to check by hand: robot 1, odometry holding values between irregular stamps."""
    write_maps(d)
    write(d / "Robot1_Groundtruth.dat", "Groundtruth",
          [f"{T_BASE + t:.3f} \t {x} \t {y} \t {a}" for t, x, y, a in
           [(0.000, 0.0, 0.0, 3.10), (0.030, 0.3, 0.0, -3.12), (0.050, 0.5, 0.2, -3.10), (0.101, 1.0, 0.4, -3.0)]])
    # stamps 0.010 (v=1), 0.017 (v=2, w=-1), 0.045 (v=0) and 0.090 (v=0.5): zero-order hold
    write(d / "Robot1_Odometry.dat", "Odometry",
          [f"{T_BASE + t:.3f} \t {v} \t {w}" for t, v, w in
           [(0.010, 1.0, 0.0), (0.017, 2.0, -1.0), (0.045, 0.0, 0.0), (0.090, 0.5, 0.5)]])
    write(d / "Robot1_Measurement.dat", "Measurement",
          [f"{T_BASE + t:.3f} \t {c} \t {r} \t {b}" for t, c, r, b in
           [(0.005, 63, 1.0, 0.0),  # before t0: outside the steps
            (0.012, 63, 2.0, 0.1), (0.012, 81, 3.0, -0.2),  # step 0 (two at one stamp)
            (0.030, MISREAD, 1.0, 0.0), (0.031, 14, 1.5, 0.3),  # a misread, robot 2
            (0.055, 7, 2.5, 0.4)]])  # step 2, subject 8 through barcode 7
    return d


def test_hand_checked_steps(tmp_path: Path) -> None:
    run = load_mrclam(hand_dataset(tmp_path), 1, dt=0.02)
    assert run.t0 == pytest.approx(T_BASE + 0.010, abs=1e-6)
    assert run.steps == 4  # t0 .. min(last truth 0.101, last odometry 0.090) = 0.080 s
    # step 0 [0.010, 0.030]: v 1 for 0.007 s, 2 for 0.013 s; w -1 for 0.013 s
    assert run.cmd[0] == pytest.approx([(0.007 + 2 * 0.013) / 0.02, -0.013 / 0.02], abs=1e-6)
    # step 1 [0.030, 0.050]: 2 until 0.045, then 0
    assert run.cmd[1] == pytest.approx([2 * 0.015 / 0.02, -0.015 / 0.02], abs=1e-6)
    assert run.cmd[2] == pytest.approx([0.0, 0.0], abs=1e-9)
    assert run.cmd[3] == pytest.approx([0.0, 0.0], abs=1e-9)  # 0.090 holds on past the end
    assert run.counts["steps_without_motion"] == 2
    # truth at step 0's end (0.030) is a sample; theta there crossed -pi: wrapped into (-pi, pi]
    assert run.truth[0] == pytest.approx([0.3, 0.0, -3.12], abs=1e-6)
    assert run.truth[1] == pytest.approx([0.5, 0.2, -3.10], abs=1e-6)
    # at 0.070 (step 2's end), 20/51 of the way from the 0.050 sample to the 0.101 one
    f = 20 / 51
    assert run.truth[2] == pytest.approx([0.5 + 0.5 * f, 0.2 + 0.2 * f, -3.10 + 0.1 * f], abs=1e-6)
    # the start pose at t0 = 0.010: a third of the way from 3.10 to 2pi - 3.12 (through pi)
    th = 3.10 + (2 * math.pi - 3.12 - 3.10) / 3
    assert run.init_pose == pytest.approx([0.1, 0.0, th - 2 * math.pi if th > math.pi else th], abs=1e-6)
    assert np.all(run.truth[:, 2] > -math.pi) and np.all(run.truth[:, 2] <= math.pi)
    assert [s.shape[0] for s in run.sightings] == [2, 0, 1, 0]
    assert run.sightings[0].tolist() == [[6.0, 2.0, 0.1], [7.0, 3.0, -0.2]]
    assert run.sightings[2].tolist() == [[8.0, 2.5, 0.4]]
    assert run.counts["misread_barcodes"] == 1
    assert run.counts["robot_sightings"] == 1
    assert run.counts["sightings_outside_steps"] == 1
    assert run.counts["sightings"] == 3
    assert run.landmark_ids.tolist() == sorted(LANDMARKS)
    assert run.landmark_xy[0].tolist() == [2.0, 0.5]


def test_integrate_hold_matches_fine_sampling() -> None:
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.005, 0.03, 200))
    vals = rng.normal(size=(200, 2))
    edges = np.linspace(t[0] - 0.1, t[-1] + 0.1, 57)
    fine = np.linspace(edges[0], edges[-1], 2_000_001)
    j = np.searchsorted(t, fine, side="right") - 1
    sig = np.where((j >= 0)[:, None], vals[np.clip(j, 0, None)], 0.0)
    h = fine[1] - fine[0]
    k = np.searchsorted(fine, edges)
    ref = np.array([sig[a:b].sum(axis=0) * h for a, b in zip(k[:-1], k[1:], strict=True)])
    assert integrate_hold(t, vals, edges) == pytest.approx(ref, abs=2e-3)


def test_generated_dataset_tracks_its_truth(tmp_path: Path) -> None:
    d = write_dataset(tmp_path / "ds", duration=20.0)
    run = load_mrclam(d, 2, dt=0.05)
    assert run.robot == 2 and run.dt == 0.05
    end = run.t0 - T_BASE + 0.05 * np.arange(1, run.steps + 1)
    ref = truth_at(end)
    assert run.truth[:, :2] == pytest.approx(ref[:, :2], abs=2e-3)
    assert np.abs(np.angle(np.exp(1j * (run.truth[:, 2] - ref[:, 2])))).max() < 2e-3
    assert run.cmd[:, 0].mean() == pytest.approx(0.25, abs=0.01)
    assert run.counts["misread_barcodes"] == 1 and run.counts["robot_sightings"] == 1
    subjects = np.concatenate([s[:, 0] for s in run.sightings])
    assert set(subjects.tolist()) <= set(LANDMARKS)
    assert subjects.size == run.counts["sightings"] > 50
    assert len(run.sightings) == run.steps == run.cmd.shape[0] == run.truth.shape[0]


@pytest.mark.parametrize(("name", "line", "bad", "needle"), [
    ("Robot1_Odometry.dat", 7, "1248444176.000 \t 0.1", "expected 3 columns"),
    ("Robot1_Groundtruth.dat", 6, "1248444176.000 \t x \t 0.0 \t 0.0", "not a number"),
    ("Robot1_Measurement.dat", 5, "1248444176.000 \t 63 \t nan \t 0.0", "non-finite"),
    ("Barcodes.dat", 5, " 1 \t 5.5", "not an integer"),
])
def test_malformed_line_names_file_and_line(tmp_path: Path, name: str, line: int, bad: str, needle: str) -> None:
    d = write_dataset(tmp_path / "ds", duration=5.0)
    lines = (d / name).read_text().splitlines()
    lines[line - 1] = bad
    (d / name).write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=needle) as err:
        load_mrclam(d, 1)
    assert f"{d / name}:{line}:" in str(err.value)


def test_user_mistakes_are_value_errors(tmp_path: Path) -> None:
    d = write_dataset(tmp_path / "ds", duration=5.0)
    with pytest.raises(ValueError, match="not a robot subject"):
        load_mrclam(d, 6)  # a landmark
    with pytest.raises(ValueError, match="not a robot subject"):
        load_mrclam(d, 3)  # not in Barcodes.dat
    with pytest.raises(ValueError, match="dt must be"):
        load_mrclam(d, 1, dt=0.0)
    with pytest.raises(ValueError, match="not a directory"):
        load_mrclam(tmp_path / "nowhere", 1)
    (d / "Robot2_Odometry.dat").unlink()
    with pytest.raises(ValueError, match="Robot2_Odometry.dat: cannot read"):
        load_mrclam(d, 2)


def test_unsorted_stamps_are_sorted(tmp_path: Path) -> None:
    d = write_dataset(tmp_path / "ds", duration=5.0)
    ref = load_mrclam(d, 1)
    p = d / "Robot1_Measurement.dat"
    lines = p.read_text().splitlines()
    head, body = lines[:4], lines[4:]
    p.write_text("\n".join(head + body[::-1]) + "\n")
    run = load_mrclam(d, 1)
    assert sum(s.shape[0] for s in run.sightings) == run.counts["sightings"] == ref.counts["sightings"]
    assert np.array_equal(run.cmd, ref.cmd)


@pytest.mark.skipif(not DATASET6.is_dir(), reason=f"MRCLAM Dataset 6 not present at {DATASET6}")
def test_dataset6_robot1() -> None:
    run = load_mrclam(DATASET6, 1)
    assert run.steps == 37_991
    assert run.counts["sightings"] == 1_534
    assert run.landmark_ids.tolist() == list(range(6, 21))
    # a continuous Vicon path (no jumps between steps) of tens of metres
    assert np.abs(np.diff(run.truth[:, :2], axis=0)).max() < 0.05
    assert 20 < np.hypot(*np.diff(run.truth[:, :2], axis=0).T).sum() < 500
    assert np.abs(run.cmd[:, 0]).max() < 1.0
