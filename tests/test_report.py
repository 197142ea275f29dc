"""summary.png: drawn with cv2 from a Recorder, y-up, grid beneath, legend."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from lmsim_zenoh.tools.report import PALETTE, TRUTH_RGB, render_summary, write_summary_png
from lmsim_zenoh.tools.scoring import Recorder
from lmsim_zenoh.wire import protocol as P


def _recorder(with_grid: bool) -> Recorder:
    rec = Recorder()
    rec.on_message(P.TRUTH_INIT, P.TruthInit(np.zeros(3), 0.05, bound=10.0))
    rec.on_message(P.TRUTH_LANDMARKS, P.TruthLandmarks(np.arange(3), np.array([[-5.0, 5.0], [5.0, 5.0], [0.0, -5.0]])))
    if with_grid:
        raw = np.zeros((100, 100), bool)
        raw[5:25, 5:25] = True  # row 0 is the top: an obstacle in the upper-left (x < 0, y > 0)
        rec.on_message(P.GRID, P.Grid(100, 100, 0.2, (-10.0, -10.0), raw, raw.copy()))
    for k in range(1, 101):
        x = -8.0 + 0.16 * k  # heading right along y = -8 (the bottom of the world)
        rec.on_message(P.TRUTH_POSE, P.TruthPose(k, 0.05 * k, np.array([x, -8.0, 0.0])))
        lms = np.array([[-5.1, 5.0], [5.0, 5.1]])
        rec.on_message("filter/state/ekf", P.FilterState(
            k, 0.05 * k, "ekf", np.array([x, -7.6, 0.0]), np.eye(3) * 0.01, np.arange(2), lms,
            np.tile(np.diag([0.25, 0.04]), (2, 1, 1))))
    return rec


def _bgr(rgb: tuple[int, int, int]) -> np.ndarray:
    return np.array(rgb[::-1])


def _near(img: np.ndarray, rgb: tuple[int, int, int], tol: int = 40) -> np.ndarray:
    return np.all(np.abs(img.astype(int) - _bgr(rgb)) < tol, axis=2)


def test_summary_png_is_y_up_with_grid_trajectories_and_legend(tmp_path: Path) -> None:
    path = write_summary_png(_recorder(with_grid=True), tmp_path / "summary.png")
    full = cv2.imread(str(path))
    assert full.shape == (900 + int(900 * 0.47), 900, 3)
    img = full[:900]  # the map; the error plots below
    h = img.shape[0]
    truth_rows = np.nonzero(_near(img, TRUTH_RGB).any(axis=1))[0]
    filt_rows = np.nonzero(_near(img, PALETTE[0]).any(axis=1))[0]
    assert len(truth_rows) and len(filt_rows)
    # y-up: the trajectories at y = -8 are in the lower part of the image, the filter's (y = -7.6) above truth's.
    assert np.median(truth_rows) > 0.75 * h
    assert np.median(filt_rows) < np.median(truth_rows)
    # The occupied block (upper-left of the map) is darker there than in the lower-left.
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    ul = gray[int(0.12 * h):int(0.2 * h), int(0.12 * h):int(0.2 * h)].mean()
    ll = gray[int(0.55 * h):int(0.65 * h), int(0.12 * h):int(0.2 * h)].mean()
    assert ul < ll - 40, (ul, ll)


def test_summary_without_grid_or_filters_still_draws(tmp_path: Path) -> None:
    rec = Recorder()
    img = render_summary(rec)
    assert img.shape == (900, 900, 3)
    rec2 = _recorder(with_grid=False)
    img2 = render_summary(rec2, size=600)
    assert img2.shape == (600, 600, 3)
    # Estimated landmark ellipses are drawn in the filter's colour near (-5, 5) and (5, 5).
    assert _near(img2, PALETTE[0]).sum() > 200


def test_error_plots_title_and_estimates_above_the_true_marks(tmp_path: Path) -> None:
    from lmsim_zenoh.tools.report import render_errors, summary_title

    rec = _recorder(with_grid=False)
    plain = render_summary(rec, size=600)
    # An estimate exactly on true landmark 1 at (5, 5): its dot must cover the black cross there.
    rec.on_message("filter/state/ekf", P.FilterState(
        101, 5.05, "ekf", np.array([8.0, -7.6, 0.0]), np.eye(3) * 0.01, np.array([1]), np.array([[5.0, 5.0]]),
        np.tile(np.diag([0.01, 0.01]), (1, 1, 1))))
    img = render_summary(rec, size=600)
    cross = np.all(plain < 40, axis=2)  # the black marks (and text) without that estimate
    assert (cross & _near(img, PALETTE[0], tol=30)).sum() > 10  # now under the filter's colour
    plots = render_errors(rec, width=600, height=300)
    assert plots.shape == (300, 600, 3)
    assert _near(plots[:150], PALETTE[0]).sum() > 50 and _near(plots[150:], PALETTE[0]).sum() > 50
    assert summary_title(rec, "ekf_demo.toml", "/x/scenarios/default.toml", 3) == \
        "ekf_demo.toml, scenario default.toml, seed 3, 100 steps, 1 filter(s)"


def test_laps_only_with_a_planner() -> None:
    rec = _recorder(with_grid=False)
    assert "laps" not in rec.summary(100, 0)
    for k, sign in ((1, 1), (2, -1)):
        r = Recorder()
        r.on_message(P.TRUTH_INIT, P.TruthInit(np.array([5.0, 0.0, 0.0]), 0.05, bound=10.0))
        for i in range(1, 101):  # one turn around the centre, counter-clockwise (k=1) or clockwise (k=2)
            a = sign * 2 * np.pi * i / 100
            r.on_message(P.TRUTH_POSE, P.TruthPose(i, 0.05 * i, np.array([5 * np.cos(a), 5 * np.sin(a), 0.0])))
        r.on_message(P.PLAN_PATH, P.PlanPath(1, 0.05, np.zeros((0, 2)), None, "local", 0))
        assert r.summary(100, 0)["laps"] == sign * 1.0, k


def test_tum_files_are_exact_when_sim_truth_init_comes_after_the_first_steps(tmp_path: Path) -> None:
    """A sim that steps at once (the composed sim and tour) can put poses and states before its latched
    init reaches the recorder: the streams open on the init, with those steps, at full precision."""
    def run(out: Path, init_at: int) -> None:
        rec = Recorder(out, steps=50)
        rng = np.random.default_rng(4)
        for k in range(1, 51):
            if k == init_at:
                rec.on_message(P.TRUTH_INIT, P.TruthInit(np.zeros(3), 0.05, bound=10.0))
            pose = np.array([*rng.uniform(-1, 1, 2) / 3.0, 0.1])  # digits float32 cannot hold
            rec.on_message(P.TRUTH_POSE, P.TruthPose(k, 0.05 * k, pose))
            rec.on_message("filter/state/ekf", P.FilterState(k, 0.05 * k, "ekf", pose + 1e-7, np.eye(3) * 0.01,
                                                             np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 2, 2))))
        if init_at > 50:
            rec.on_message(P.TRUTH_INIT, P.TruthInit(np.zeros(3), 0.05, bound=10.0))
        rec.write(out, 50, 0)

    for at in (1, 30, 51):
        run(tmp_path / str(at), at)
    for name in ("truth.tum", "ekf.tum"):
        early = (tmp_path / "1" / name).read_bytes()
        assert len(early.splitlines()) == 50, name
        assert (tmp_path / "30" / name).read_bytes() == early and (tmp_path / "51" / name).read_bytes() == early


def test_states_arriving_after_the_files_are_written_are_ignored(tmp_path: Path) -> None:
    """The demo writes the run's files while its nodes stop (a run stopped before its last step): a pose or
    state still in flight must neither write to a closed TUM stream (it raised in the Zenoh callback) nor
    change what was written."""
    rec = Recorder(tmp_path, steps=50)
    rec.on_message(P.TRUTH_INIT, P.TruthInit(np.zeros(3), 0.05, bound=10.0))
    state = lambda k: P.FilterState(k, 0.05 * k, "ekf", np.zeros(3), np.eye(3) * 0.01,  # noqa: E731
                                    np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 2, 2)))
    for k in range(1, 21):
        rec.on_message(P.TRUTH_POSE, P.TruthPose(k, 0.05 * k, np.array([0.1 * k, 0.0, 0.0])))
        rec.on_message("filter/state/ekf", state(k))
    summary = rec.write(tmp_path, 20, 0)
    files = {n: (tmp_path / n).read_bytes() for n in ("truth.tum", "ekf.tum")}
    rec.on_message(P.TRUTH_POSE, P.TruthPose(21, 1.05, np.array([2.1, 0.0, 0.0])))  # the next step, late
    rec.on_message("filter/state/ekf", state(21))
    assert {n: (tmp_path / n).read_bytes() for n in files} == files
    assert rec.summary(20, 0)["filters"]["ekf"] == summary["filters"]["ekf"]
