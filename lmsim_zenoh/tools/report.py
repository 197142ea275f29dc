"""DIR/summary.png at the end of a headless run: map, true and estimated trajectories and landmarks.

Drawn with OpenCV (no matplotlib), y-up: the occupancy grid beneath (when the
run had one), the true landmarks labelled by id, the true trajectory, each
filter's trajectory and estimated landmarks with their n-sigma ellipses, axes
with ticks in metres, and a legend. Also home of the small drawing helpers the
Rerun viewer shares (palette, ellipse outlines), so they stay Rerun-free.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from lmsim_zenoh.core.geometry import WORLD_BOUND
from lmsim_zenoh.tools.scoring import PATH_POINTS

if TYPE_CHECKING:
    from lmsim_zenoh.tools.scoring import Recorder
    from lmsim_zenoh.wire import protocol as P

# RGB; the filter colours of summary.png and results.png (see filter_rgb).
PALETTE: tuple[tuple[int, int, int], ...] = (
    (255, 99, 71), (30, 144, 255), (218, 112, 214), (255, 165, 0), (0, 206, 209), (154, 205, 50),
    (255, 105, 180), (139, 69, 19))
# The built-in filter kinds, each with its own PALETTE entry (the names filters_demo gives its filters).
KNOWN_FILTERS = ("ekf_slam", "ukf_slam", "graph_slam", "ekf_loc", "ukf_loc", "ekf_map", "naive")


def filter_rgb(name: str) -> tuple[int, int, int]:
    """A filter's colour, the same in every picture of any run: by its name (a built-in kind's own entry of
    the palette, another name by a stable hash of it), never by its order among the run's filters."""
    if name in KNOWN_FILTERS:
        return PALETTE[KNOWN_FILTERS.index(name)]
    return PALETTE[zlib.crc32(name.encode()) % len(PALETTE)]
TRUTH_RGB = (40, 170, 40)
GOAL_BGR = (200, 0, 200)
ELLIPSE_POINTS = 33


def ellipse_strips(centers: np.ndarray, covs: np.ndarray, n_sigma: float,
                   n_points: int = ELLIPSE_POINTS) -> np.ndarray:
    """Outlines (n, n_points, 2) of the n-sigma ellipses of 2x2 covariances, from their eigendecomposition."""
    centers = np.asarray(centers, float).reshape(-1, 2)
    covs = np.asarray(covs, float).reshape(-1, 2, 2)
    covs = 0.5 * (covs + covs.transpose(0, 2, 1))
    vals, vecs = np.linalg.eigh(covs)
    axes = n_sigma * np.sqrt(np.clip(vals, 0.0, None))  # semi-axes along the eigenvectors
    t = np.linspace(0.0, 2.0 * math.pi, n_points)
    circle = np.stack([np.cos(t), np.sin(t)], axis=1)
    local = circle[None, :, :] * axes[:, None, :]
    return centers[:, None, :] + np.einsum("nij,nmj->nmi", vecs, local)


def grid_rgb(g: P.Grid) -> np.ndarray:
    """RGB image of a grid: its colour map image if it decodes, else the cells (dark = occupied)."""
    if g.image_png:
        img = cv2.imdecode(np.frombuffer(g.image_png, np.uint8), cv2.IMREAD_COLOR)
        if img is not None and img.size:
            return np.ascontiguousarray(img[:, :, ::-1])
    img = np.full((g.rows, g.cols, 3), 235, np.uint8)
    img[g.inflated] = (170, 170, 170)
    img[g.raw] = (40, 40, 40)
    return img


def _bgr(rgb: tuple[int, int, int]) -> tuple[int, int, int]:
    return (int(rgb[2]), int(rgb[1]), int(rgb[0]))


@dataclass(frozen=True)
class _Frame:
    """World (metres, y-up) to pixels."""

    x0: float
    y1: float  # top edge in world y
    scale: float  # px per metre
    left: int
    top: int

    def px(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, float).reshape(-1, 2)
        return np.column_stack([self.left + (xy[:, 0] - self.x0) * self.scale,
                                self.top + (self.y1 - xy[:, 1]) * self.scale])

    def pts(self, xy: np.ndarray) -> np.ndarray:
        return np.round(self.px(xy)).astype(np.int32).reshape(-1, 1, 2)


MAX_DRAWN = PATH_POINTS  # as many poses of the true path as the recorder keeps of each filter's


def _thin(steps: np.ndarray, n: int = MAX_DRAWN) -> np.ndarray:
    """Every k-th of ``steps`` (and the last), at most about ``n``."""
    if len(steps) <= n:
        return steps
    k = -(-len(steps) // n)
    return np.append(steps[::k], steps[-1]) if (len(steps) - 1) % k else steps[::k]


def _nice_step(span: float, target: int = 8) -> float:
    raw = span / max(target, 1)
    mag = 10 ** math.floor(math.log10(raw))
    return next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)


@dataclass(frozen=True)
class _Drawn:
    """What the summary draws, copied from the recorder under its lock."""

    n_truth: int  # true poses recorded (the drawn path may be thinned)
    truth: np.ndarray  # (n, 3)
    tracks: dict[str, tuple[np.ndarray, P.FilterState | None, float | None]]  # name -> (path, last state, ATE)
    landmarks: P.TruthLandmarks | None
    grid: P.Grid | None
    init: P.TruthInit | None
    goals: list[tuple[float, float]]


def _snapshot(rec: Recorder) -> _Drawn:
    with rec._lock:  # the recorder may still be fed while a run goes on
        # At most MAX_DRAWN poses a path (a long run's path is drawn from every k-th step: sub-pixel chords),
        # so drawing a 100,000-step run costs little memory beside the recorder's own arrays.
        n_truth = len(rec.truth)
        truth = rec.truth.rows(_thin(rec.truth.steps())).reshape(-1, 3)
        tracks = {}
        for n, t in rec.filters.items():
            tracks[n] = (rec.path_of(n), t.last, t.errors.summary()["ate_rmse"])  # the ATE summary.json says
        landmarks, grid, init = rec.landmarks, rec.grid, rec.init
        goals = [g for _, g in rec.reached_at if g is not None]
        if rec.last_goal is not None and rec.last_goal not in goals:
            goals.append(rec.last_goal)
    return _Drawn(n_truth, truth, tracks, landmarks, grid, init, goals)


def _extent_points(d: _Drawn) -> list[np.ndarray]:
    """The world square, the grid's corners (when there is a grid), then every drawn path and landmark."""
    b = d.init.bound if d.init is not None and d.init.bound else WORLD_BOUND
    pts = [np.array([[-b, -b], [b, b]])]
    if d.grid is not None:
        g = d.grid
        pts.append(np.array([g.origin, (g.origin[0] + g.cols * g.resolution, g.origin[1] + g.rows * g.resolution)]))
    if len(d.truth):
        pts.append(d.truth[:, :2])
    if d.landmarks is not None and len(d.landmarks.xy):
        pts.append(d.landmarks.xy)
    for poses, _, _ in d.tracks.values():
        if len(poses):
            pts.append(poses[:, :2])
    return pts


_LEFT, _TOP, _RIGHT, _BOTTOM = 64, 48, 24, 52  # the plot's margins, pixels


def _square_frame(pts: list[np.ndarray], size: int) -> tuple[_Frame, float, int]:
    """(frame, span in metres, plot side in pixels) of the square that holds every point."""
    allp = np.vstack(pts)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    span = float(max(hi - lo)) * 1.04 + 1e-6
    mid = (lo + hi) / 2
    x0, y1 = mid[0] - span / 2, mid[1] + span / 2
    plot = size - max(_LEFT + _RIGHT, _TOP + _BOTTOM)
    return _Frame(x0, y1, plot / span, _LEFT, _TOP), span, plot


_Legend = list[tuple[str, tuple[int, int, int], str]]


def _draw_true_landmarks(img: np.ndarray, fr: _Frame,
                         landmarks: P.TruthLandmarks | None) -> tuple[str, tuple[int, int, int], str] | None:
    """The true landmarks, labelled by id; their legend item (None without any)."""
    if landmarks is None or not len(landmarks.ids):
        return None
    aa = cv2.LINE_AA
    for i, p in zip(landmarks.ids, fr.pts(landmarks.xy).reshape(-1, 2), strict=True):
        x, y = int(p[0]), int(p[1])
        cv2.drawMarker(img, (x, y), (0, 0, 0), cv2.MARKER_TILTED_CROSS, 12, 2, aa)
        cv2.putText(img, str(int(i)), (x + 6, y - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, aa)
    return (f"true landmarks ({len(landmarks.ids)})", (0, 0, 0), "cross")


def _draw_tracks(img: np.ndarray, fr: _Frame, tracks: dict, n_sigma: float, legend: _Legend) -> None:
    """Each filter's path and last landmark estimates with their ellipses, in its palette colour."""
    aa = cv2.LINE_AA
    for name, (poses, last, ate) in tracks.items():
        col = _bgr(filter_rgb(name))
        if len(poses) > 1:
            cv2.polylines(img, [fr.pts(poses[:, :2])], False, col, 2, aa)
        label = name
        if ate is not None:
            label += f"  ATE {ate:.3f} m"
        if last is not None and len(last.ids):
            for ring in ellipse_strips(last.landmarks, last.landmark_cov, n_sigma):
                cv2.polylines(img, [fr.pts(ring)], True, col, 1, aa)
            for p in fr.pts(last.landmarks).reshape(-1, 2):
                cv2.circle(img, tuple(int(v) for v in p), 4, col, -1, aa)
            label += f", {len(last.ids)} landmarks"
        legend.append((label, col, "line"))


def _draw_path_ends(img: np.ndarray, fr: _Frame, truth: np.ndarray) -> None:
    if not len(truth):
        return
    aa = cv2.LINE_AA
    s0 = fr.pts(truth[:1, :2]).reshape(2)
    cv2.circle(img, (int(s0[0]), int(s0[1])), 6, _bgr(TRUTH_RGB), 2, aa)  # start: ring
    s1 = fr.pts(truth[-1:, :2]).reshape(2)
    cv2.circle(img, (int(s1[0]), int(s1[1])), 5, _bgr(TRUTH_RGB), -1, aa)  # end: dot


def _draw_goals(img: np.ndarray, fr: _Frame, goals: list, legend: _Legend) -> None:
    for p in fr.pts(np.array(goals)).reshape(-1, 2):
        cv2.drawMarker(img, (int(p[0]), int(p[1])), GOAL_BGR, cv2.MARKER_STAR, 18, 2, cv2.LINE_AA)
    legend.append((f"planner goal{'s' if len(goals) > 1 else ''} ({len(goals)})", GOAL_BGR, "star"))


def render_summary(rec: Recorder, size: int = 900, n_sigma: float = 2.0, title: str = "") -> np.ndarray:
    """The summary image (BGR, size x size)."""
    d = _snapshot(rec)
    truth, tracks, grid = d.truth, d.tracks, d.grid
    pts = _extent_points(d)  # extent: the world square, grown to what was drawn
    fr, span, plot = _square_frame(pts, size)
    img = np.full((size, size, 3), 255, np.uint8)
    cv2.rectangle(img, (_LEFT, _TOP), (_LEFT + plot, _TOP + plot), (250, 250, 250), -1)

    if grid is not None:
        _draw_grid(img, fr, grid, plot)
    _draw_axes(img, fr, span, plot)

    legend: _Legend = []
    if len(truth) > 1:
        cv2.polylines(img, [fr.pts(truth[:, :2])], False, _bgr(TRUTH_RGB), 2, cv2.LINE_AA)
    if len(truth):
        legend.append((f"truth ({d.n_truth} steps)", _bgr(TRUTH_RGB), "line"))
    true_item = _draw_true_landmarks(img, fr, d.landmarks)  # beneath the estimates, which are drawn next
    _draw_tracks(img, fr, tracks, n_sigma, legend)
    if true_item is not None:
        legend.append(true_item)
    if any(last is not None and len(last.ids) for _, last, _ in tracks.values()):
        legend.append((f"estimated landmarks, {n_sigma:g}-sigma ellipses", (90, 90, 90), "ellipse"))
    _draw_path_ends(img, fr, truth)
    if d.goals:
        _draw_goals(img, fr, d.goals, legend)
        pts.append(np.array(d.goals))
    if grid is not None:
        legend.append((f"occupancy grid {grid.rows}x{grid.cols}", (60, 60, 60), "box"))
    skip = 2 if grid is not None else 1  # the world square and the grid's corners are not drawn marks
    drawn = np.vstack([fr.px(a) for a in pts[skip:]]) if len(pts) > skip else np.zeros((0, 2))
    _draw_legend(img, legend, fr, plot, drawn)
    if title:
        cv2.putText(img, title, (_LEFT, 32), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def _draw_grid(img: np.ndarray, fr: _Frame, g: P.Grid, plot: int) -> None:
    rgb = grid_rgb(g)
    w_m, h_m = g.cols * g.resolution, g.rows * g.resolution
    (px0, py0), (px1, py1) = fr.px(np.array([[g.origin[0], g.origin[1] + h_m], [g.origin[0] + w_m, g.origin[1]]]))
    x0, y0, x1, y1 = (int(round(v)) for v in (px0, py0, px1, py1))
    if x1 <= x0 or y1 <= y0:
        return
    tile = cv2.resize(rgb[:, :, ::-1], (x1 - x0, y1 - y0), interpolation=cv2.INTER_NEAREST)
    # Clip to the plot area.
    cx0, cy0 = max(x0, fr.left), max(y0, fr.top)
    cx1, cy1 = min(x1, fr.left + plot), min(y1, fr.top + plot)
    if cx1 <= cx0 or cy1 <= cy0:
        return
    region = tile[cy0 - y0:cy1 - y0, cx0 - x0:cx1 - x0]
    # Lighten the map so trajectories stay readable on top of it.
    img[cy0:cy1, cx0:cx1] = (0.55 * region + 0.45 * 255).astype(np.uint8)


def _draw_axes(img: np.ndarray, fr: _Frame, span: float, plot: int) -> None:
    step = _nice_step(span)
    aa, font, col = cv2.LINE_AA, cv2.FONT_HERSHEY_SIMPLEX, (80, 80, 80)
    x_end, y_top = fr.x0 + span, fr.y1
    y_start = fr.y1 - span
    for v in np.arange(math.ceil(fr.x0 / step) * step, x_end + 1e-9, step):
        px = int(round(fr.left + (v - fr.x0) * fr.scale))
        cv2.line(img, (px, fr.top), (px, fr.top + plot), (225, 225, 225), 1)
        cv2.line(img, (px, fr.top + plot), (px, fr.top + plot + 5), col, 1)
        t = f"{v:g}"
        (tw, _), _ = cv2.getTextSize(t, font, 0.45, 1)
        cv2.putText(img, t, (px - tw // 2, fr.top + plot + 20), font, 0.45, col, 1, aa)
    for v in np.arange(math.ceil(y_start / step) * step, y_top + 1e-9, step):
        py = int(round(fr.top + (y_top - v) * fr.scale))
        cv2.line(img, (fr.left, py), (fr.left + plot, py), (225, 225, 225), 1)
        cv2.line(img, (fr.left - 5, py), (fr.left, py), col, 1)
        t = f"{v:g}"
        (tw, th), _ = cv2.getTextSize(t, font, 0.45, 1)
        cv2.putText(img, t, (fr.left - 8 - tw, py + th // 2), font, 0.45, col, 1, aa)
    cv2.rectangle(img, (fr.left, fr.top), (fr.left + plot, fr.top + plot), col, 1)
    cv2.putText(img, "x (m)", (fr.left + plot // 2 - 20, fr.top + plot + 42), font, 0.5, col, 1, aa)
    cv2.putText(img, "y (m)", (8, fr.top - 12), font, 0.5, col, 1, aa)


def _draw_legend(img: np.ndarray, items: list[tuple[str, tuple[int, int, int], str]], fr: _Frame, plot: int,
                 drawn: np.ndarray) -> None:
    """The legend box, in the plot corner that hides the fewest drawn points."""
    if not items:
        return
    font, fs, aa = cv2.FONT_HERSHEY_SIMPLEX, 0.5, cv2.LINE_AA
    wmax = max(cv2.getTextSize(t, font, fs, 1)[0][0] for t, _, _ in items)
    row = 22
    w, h = wmax + 54, row * len(items) + 12
    pad = 8
    corners = [(fr.left + plot - pad - w, fr.top + pad), (fr.left + pad, fr.top + pad),
               (fr.left + plot - pad - w, fr.top + plot - pad - h), (fr.left + pad, fr.top + plot - pad - h)]

    def hidden(c: tuple[int, int], margin: int = 16) -> int:  # marks near the box are hidden by it too
        inside = ((drawn[:, 0] >= c[0] - margin) & (drawn[:, 0] <= c[0] + w + margin)
                  & (drawn[:, 1] >= c[1] - margin) & (drawn[:, 1] <= c[1] + h + margin))
        return int(inside.sum())

    x0, y0 = min(corners, key=hidden)
    overlay = img.copy()
    cv2.rectangle(overlay, (x0, y0), (x0 + w, y0 + h), (255, 255, 255), -1)
    cv2.addWeighted(overlay, 0.85, img, 0.15, 0, dst=img)
    cv2.rectangle(img, (x0, y0), (x0 + w, y0 + h), (120, 120, 120), 1)
    for k, (text, col, kind) in enumerate(items):
        cy = y0 + 6 + row * k + row // 2
        if kind == "line":
            cv2.line(img, (x0 + 8, cy), (x0 + 38, cy), col, 3, aa)
        elif kind == "cross":
            cv2.drawMarker(img, (x0 + 23, cy), col, cv2.MARKER_TILTED_CROSS, 12, 2, aa)
        elif kind == "star":
            cv2.drawMarker(img, (x0 + 23, cy), col, cv2.MARKER_STAR, 14, 2, aa)
        elif kind == "ellipse":
            cv2.ellipse(img, (x0 + 23, cy), (13, 6), 20, 0, 360, col, 1, aa)
            cv2.circle(img, (x0 + 23, cy), 3, col, -1, aa)
        else:
            cv2.rectangle(img, (x0 + 10, cy - 6), (x0 + 36, cy + 6), col, -1)
        cv2.putText(img, text, (x0 + 46, cy + 5), font, fs, (20, 20, 20), 1, aa)


def render_errors(rec: Recorder, width: int = 900, height: int = 420) -> np.ndarray:
    """Position error and NEES over the steps, one line per filter (BGR, height x width): two plots stacked."""
    with rec._lock:
        series = {}
        for name, tr in rec.filters.items():
            st, rows = tr.errors.series()  # per bucket of steps its largest errors (every step in short runs)
            keep = st >= 1
            series[name] = (st[keep], rows[keep]) if keep.any() else None
    img = np.full((height, width, 3), 255, np.uint8)
    half = height // 2
    _plot_series(img, (0, half), series, 0, "position error (m)", None)
    _plot_series(img, (half, height), series, 2, "NEES (3-DOF; 3 is consistent; log scale, every peak drawn)", 3.0,
                 log=True)
    _series_legend(img, (0, height), series)
    return img


LEGEND_W = 120  # the right margin of the error plots: the filters' names, beside the lines, not over them


def _series_legend(img: np.ndarray, rows: tuple[int, int], series: dict) -> None:
    aa, font = cv2.LINE_AA, cv2.FONT_HERSHEY_SIMPLEX
    x = img.shape[1] - LEGEND_W + 8
    step = min(18, max(10, (rows[1] - rows[0] - 40) // max(len(series), 1)))
    for k, name in enumerate(series):
        y = rows[0] + 40 + step * k
        color = _bgr(filter_rgb(name))
        cv2.line(img, (x, y - 4), (x + 14, y - 4), color, 2, aa)
        cv2.putText(img, name[:14], (x + 20, y), font, 0.42, color, 1, aa)


def _plot_series(img: np.ndarray, rows: tuple[int, int], series: dict, col: int, label: str,
                 ref: float | None, log: bool = False) -> None:
    """One plot of column ``col`` of every filter's series; ``log``: a log y axis over the whole range (NEES
    spans decades: a linear axis clipped its peaks), else linear up to the 99.5th percentile."""
    aa, font = cv2.LINE_AA, cv2.FONT_HERSHEY_SIMPLEX
    left, right, top, bottom = 64, LEGEND_W, rows[0] + 30, rows[1] - 34
    w, h = img.shape[1] - left - right, bottom - top
    cv2.rectangle(img, (left, top), (left + w, bottom), (250, 250, 250), -1)
    cv2.rectangle(img, (left, top), (left + w, bottom), (160, 160, 160), 1)
    cv2.putText(img, label, (left, top - 10), font, 0.5, (0, 0, 0), 1, aa)
    have = [(n, s) for n, s in series.items() if s is not None]
    vals = np.concatenate([v[:, col][np.isfinite(v[:, col])] for _, (_, v) in have]) if have else np.zeros(0)
    if not len(vals):
        cv2.putText(img, "no filter states", (left + 10, top + h // 2), font, 0.5, (90, 90, 90), 1, aa)
        return
    smax = max(int(max(st[-1] for _, (st, _) in have)), 1)
    box = (left, top, w, h)
    if log:
        axis = _log_axis(vals, ref)
        _log_series_ticks(img, box, axis, smax)
    else:
        ymax = float(np.percentile(vals, 99.5)) * 1.1 or 1.0  # a few outliers must not flatten the rest
        if ref is not None:
            ymax = max(ymax, ref * 1.5)
        axis = (0.0, ymax)
        _series_ticks(img, box, ymax, smax)
    if ref is not None:
        y = int(round(_to_y(np.array([ref]), box, axis, log)[0]))
        for x in range(left, left + w, 12):
            cv2.line(img, (x, y), (min(x + 6, left + w), y), (120, 120, 120), 1, aa)
    for name, s in series.items():
        if s is None:
            continue
        px = _series_pixels(s, col, box, axis, smax, log)
        if len(px) > 1:
            cv2.polylines(img, [px.reshape(-1, 1, 2)], False, _bgr(filter_rgb(name)), 1, aa)


def _log_axis(vals: np.ndarray, ref: float | None) -> tuple[float, float]:
    """Whole decades from the 0.5th percentile of the positive values (or ref / 10) to the largest value."""
    pos = vals[vals > 0]
    lo = float(np.percentile(pos, 0.5)) if len(pos) else 1.0
    hi = float(pos.max()) if len(pos) else 10.0
    if ref is not None:
        lo, hi = min(lo, ref / 10), max(hi, ref * 10)
    return 10.0 ** math.floor(math.log10(lo)), 10.0 ** math.ceil(math.log10(hi))


def _to_y(v: np.ndarray, box: tuple[int, int, int, int], axis: tuple[float, float], log: bool) -> np.ndarray:
    """Pixel rows of values on a plot's y axis (clipped to the box: a linear axis leaves out the top 0.5%)."""
    _, top, _, h = box
    lo, hi = axis
    if log:
        frac = (np.log10(np.clip(v, lo, hi)) - math.log10(lo)) / (math.log10(hi) - math.log10(lo))
    else:
        frac = np.clip(v, lo, hi) / hi
    return top + h - frac * h


def _log_series_ticks(img: np.ndarray, box: tuple[int, int, int, int], axis: tuple[float, float], smax: int) -> None:
    """Decade grid lines and values of a log y axis, and the step axis."""
    aa, font = cv2.LINE_AA, cv2.FONT_HERSHEY_SIMPLEX
    left, top, w, h = box
    e0, e1 = round(math.log10(axis[0])), round(math.log10(axis[1]))
    for e in range(e0, e1 + 1):
        y = int(round(_to_y(np.array([10.0 ** e]), box, axis, True)[0]))
        cv2.line(img, (left, y), (left + w, y), (225, 225, 225), 1)
        t = f"{10.0 ** e:g}"
        (tw, th), _ = cv2.getTextSize(t, font, 0.42, 1)
        cv2.putText(img, t, (left - 8 - tw, y + th // 2), font, 0.42, (60, 60, 60), 1, aa)
    _step_ticks(img, box, smax)


def _series_ticks(img: np.ndarray, box: tuple[int, int, int, int], ymax: float, smax: int) -> None:
    """Grid lines and values of the y axis (0..ymax) and the step axis (0..smax) of a plot box (left, top, w, h)."""
    aa, font = cv2.LINE_AA, cv2.FONT_HERSHEY_SIMPLEX
    left, top, w, h = box
    bottom = top + h
    ystep = _nice_step(ymax, 4)
    for yv in np.arange(0.0, ymax + 1e-9, ystep):
        y = int(bottom - yv / ymax * h)
        cv2.line(img, (left, y), (left + w, y), (225, 225, 225), 1)
        t = f"{yv:g}"
        (tw, th), _ = cv2.getTextSize(t, font, 0.42, 1)
        cv2.putText(img, t, (left - 8 - tw, y + th // 2), font, 0.42, (60, 60, 60), 1, aa)
    _step_ticks(img, box, smax)


def _step_ticks(img: np.ndarray, box: tuple[int, int, int, int], smax: int) -> None:
    aa, font = cv2.LINE_AA, cv2.FONT_HERSHEY_SIMPLEX
    left, top, w, h = box
    bottom = top + h
    xstep = _nice_step(smax, 8)
    for xv in np.arange(0.0, smax + 1e-9, xstep):
        x = int(left + xv / smax * w)
        t = f"{xv:g}"
        (tw, _), _ = cv2.getTextSize(t, font, 0.42, 1)
        cv2.putText(img, t, (x - tw // 2, bottom + 16), font, 0.42, (60, 60, 60), 1, aa)
    cv2.putText(img, "step", (left + w - 30, bottom + 30), font, 0.45, (60, 60, 60), 1, aa)


def _series_pixels(s: tuple[np.ndarray, np.ndarray], col: int, box: tuple[int, int, int, int],
                   axis: tuple[float, float], smax: int, log: bool = False) -> np.ndarray:
    """The pixels (n, 2) of column ``col`` of one series (steps, rows) in a plot box (left, top, w, h)."""
    left, top, w, h = box
    st, v = s
    ok = np.isfinite(v[:, col])
    xs = left + st[ok] / smax * w
    ys = _to_y(v[ok, col], box, axis, log)
    px = np.round(np.column_stack([xs, ys])).astype(np.int32)
    if len(px) > 2 * w:  # many steps per pixel column: draw each column's extent, what the eye sees anyway
        cols, start = np.unique(px[:, 0], return_index=True)
        lo, hi = np.minimum.reduceat(px[:, 1], start), np.maximum.reduceat(px[:, 1], start)
        px = np.column_stack([np.repeat(cols, 2), np.column_stack([lo, hi]).ravel()]).astype(np.int32)
    return px


def summary_title(rec: Recorder, config: str | None = None, scenario: str | None = None,
                  seed: int | None = None) -> str:
    """The summary's title: what was run (launch file, scenario, seed) and how many steps."""
    parts = [p for p in (config, f"scenario {Path(scenario).name}" if scenario else None,
                         f"seed {seed}" if seed is not None else None) if p]
    return ", ".join([*parts, f"{rec.truth.top()} steps"] + ([f"{len(rec.filters)} filter(s)"] if rec.filters else []))


def write_summary_png(rec: Recorder, path: str | Path, size: int = 900, n_sigma: float = 2.0,
                      title: str | None = None) -> Path:
    """Render and write the summary image (the map, the error plots below); returns its path."""
    p = Path(path)
    title = title or summary_title(rec)
    img = np.vstack([render_summary(rec, size=size, n_sigma=n_sigma, title=title),
                     render_errors(rec, width=size, height=int(size * 0.47))])
    if not cv2.imwrite(str(p), img):
        raise OSError(f"could not write {p}")
    return p
