"""summary.png: drawn with cv2 from a Recorder, y-up, grid beneath, legend."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from lmsim_zenoh import protocol as P
from lmsim_zenoh.recorder import Recorder
from lmsim_zenoh.report import PALETTE, TRUTH_RGB, render_summary, write_summary_png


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
    img = cv2.imread(str(path))
    assert img.shape == (900, 900, 3)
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
