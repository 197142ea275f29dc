"""DIR/results.png: per condition, the distribution over the seeds of ate_rmse and mean_nees per filter.

Drawn with OpenCV (the project's plotting choice, as lmsim_zenoh/tools/report.py; no matplotlib): one row per
condition, one panel per metric; in a panel one box per filter (quartiles, the median as a bar, whiskers
to the extremes) with every run as a dot over it, on a log axis (errors of filters span decades). A
value of 0 (ekf_map's pose is the true one) or none (no positive definite covariance) has no place on a
log axis: the filter's column says so instead. mean_nees has the consistent value 3 as a dashed line.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from lmsim_zenoh.sweeps.results import Row, condition_label, conditions, values, varying_parts
from lmsim_zenoh.tools.report import _bgr, filter_rgb

METRICS = (("ate_rmse", "ATE RMSE (m)"), ("mean_nees", "mean pose NEES (3 = consistent)"))
PANEL_W, PANEL_H = 620, 380
LEFT, RIGHT, TOP, BOTTOM = 70, 16, 52, 58
FONT, AA = cv2.FONT_HERSHEY_SIMPLEX, cv2.LINE_AA
INK, GRID = (60, 60, 60), (228, 228, 228)


def _log_ticks(lo: float, hi: float) -> list[float]:
    """1-2-5 ticks when the axis spans few decades, decades otherwise."""
    e0, e1 = math.floor(math.log10(lo)), math.ceil(math.log10(hi))
    mult = (1, 2, 5) if e1 - e0 <= 3 else (1,)
    return [m * 10.0 ** e for e in range(e0, e1 + 1) for m in mult if lo <= m * 10.0 ** e <= hi]


def _jitter(n: int, width: float) -> np.ndarray:
    """Deterministic spread of n dots across a column (the same picture for the same results)."""
    if n <= 1:
        return np.zeros(n)
    return (np.arange(n) / (n - 1) - 0.5) * width


def _log_range(pos: list[float], metric: str) -> tuple[float, float]:
    """The panel's y range: the positive values (and NEES's 3) with a margin, at least one decade."""
    lo, hi = min(pos), max(pos)
    if metric == "mean_nees":
        lo, hi = min(lo, 3.0), max(hi, 3.0)
    lo, hi = lo / 1.25, hi * 1.25
    if hi / lo < 10:  # at least one decade, centred on the data
        mid = math.sqrt(lo * hi)
        lo, hi = mid / math.sqrt(10), mid * math.sqrt(10)
    return lo, hi


class _LogAxis:
    """Values lo..hi on a log scale to the pixel rows of a plot of height ``ph`` whose top is ``py0``."""

    def __init__(self, lo: float, hi: float, py0: int, ph: int) -> None:
        self.lo, self.hi, self.py0, self.ph = lo, hi, py0, ph
        self.llo, self.lhi = math.log10(lo), math.log10(hi)

    def y(self, v: float) -> int:
        return int(round(self.py0 + self.ph - (math.log10(v) - self.llo) / (self.lhi - self.llo) * self.ph))


def _panel(img: np.ndarray, x0: int, y0: int, title: str, metric: str, ylabel: str,
           by_filter: dict[str, list[Row]], colors: dict[str, tuple[int, int, int]]) -> None:
    pw, ph = PANEL_W - LEFT - RIGHT, PANEL_H - TOP - BOTTOM
    px0, py0 = x0 + LEFT, y0 + TOP
    cv2.putText(img, title, (x0 + 8, y0 + 20), FONT, 0.5, (0, 0, 0), 1, AA)
    cv2.putText(img, ylabel, (px0, y0 + 42), FONT, 0.45, INK, 1, AA)
    data = {name: values(rs, metric) for name, rs in by_filter.items()}
    pos = [v for vs in data.values() for v in vs if v > 0]
    cv2.rectangle(img, (px0, py0), (px0 + pw, py0 + ph), (250, 250, 250), -1)
    if not pos:
        cv2.putText(img, "no values", (px0 + pw // 2 - 40, py0 + ph // 2), FONT, 0.5, INK, 1, AA)
        cv2.rectangle(img, (px0, py0), (px0 + pw, py0 + ph), INK, 1)
        return
    axis = _LogAxis(*_log_range(pos, metric), py0, ph)
    for t in _log_ticks(axis.lo, axis.hi):
        y = axis.y(t)
        cv2.line(img, (px0, y), (px0 + pw, y), GRID, 1)
        cv2.line(img, (px0 - 5, y), (px0, y), INK, 1)
        s = f"{t:g}"
        (tw, th), _ = cv2.getTextSize(s, FONT, 0.42, 1)
        cv2.putText(img, s, (px0 - 8 - tw, y + th // 2), FONT, 0.42, INK, 1, AA)
    if metric == "mean_nees":
        y = axis.y(3.0)
        for xs in range(px0, px0 + pw, 12):
            cv2.line(img, (xs, y), (min(xs + 6, px0 + pw), y), (0, 140, 0), 1, AA)
    names = list(data)
    col_w = pw / max(len(names), 1)
    for k, name in enumerate(names):
        cx = int(px0 + col_w * (k + 0.5))
        vs = np.sort(np.array([v for v in data[name] if v > 0]))
        _column_labels(img, cx, col_w, py0 + ph, name, data[name], vs, len(by_filter[name]))
        if len(vs):
            _box(img, cx, col_w, vs, colors[name], axis)
    cv2.rectangle(img, (px0, py0), (px0 + pw, py0 + ph), INK, 1)


def _column_labels(img: np.ndarray, cx: int, col_w: float, bottom: int, name: str, all_values: list[float],
                   vs: np.ndarray, n_all: int) -> None:
    """A filter's name under its column, and how many of its runs are drawn (or why none is)."""
    label = name if cv2.getTextSize(name, FONT, 0.42, 1)[0][0] < col_w - 4 else name[: max(3, int(col_w / 8))]
    (tw, _), _ = cv2.getTextSize(label, FONT, 0.42, 1)
    cv2.putText(img, label, (cx - tw // 2, bottom + 18), FONT, 0.42, (0, 0, 0), 1, AA)
    note = f"n={len(vs)}" if len(vs) == n_all else f"n={len(vs)}/{n_all}"
    if not len(vs):
        zeros = sum(1 for v in all_values if v == 0)
        note = "all 0" if zeros and zeros == len(all_values) else "none"
    (tw, _), _ = cv2.getTextSize(note, FONT, 0.38, 1)
    cv2.putText(img, note, (cx - tw // 2, bottom + 36), FONT, 0.38, INK, 1, AA)


def _box(img: np.ndarray, cx: int, col_w: float, vs: np.ndarray, col: tuple[int, int, int], axis: _LogAxis) -> None:
    """Whiskers to the extremes, the quartile box, the median bar and a dot per run of sorted values ``vs``."""
    ypx = axis.y
    q1, med, q3 = np.percentile(vs, [25, 50, 75])
    half = int(min(col_w * 0.3, 40))
    cv2.line(img, (cx, ypx(vs[0])), (cx, ypx(vs[-1])), col, 1, AA)
    for v in (vs[0], vs[-1]):
        cv2.line(img, (cx - half // 2, ypx(v)), (cx + half // 2, ypx(v)), col, 1, AA)
    overlay = img.copy()
    cv2.rectangle(overlay, (cx - half, ypx(q3)), (cx + half, ypx(q1)), col, -1)
    cv2.addWeighted(overlay, 0.25, img, 0.75, 0, dst=img)
    cv2.rectangle(img, (cx - half, ypx(q3)), (cx + half, ypx(q1)), col, 1, AA)
    cv2.line(img, (cx - half, ypx(med)), (cx + half, ypx(med)), col, 3, AA)
    for dx, v in zip(_jitter(len(vs), half * 1.4), vs, strict=True):
        cv2.circle(img, (int(cx + dx), ypx(v)), 3, (30, 30, 30), -1, AA)


def render_results(rows: list[Row], title: str = "") -> np.ndarray:
    """The results image (BGR)."""
    by_cond = conditions(rows)
    varying = varying_parts(rows)
    colors: dict[str, tuple[int, int, int]] = {}
    for r in rows:
        if r.ok and r.filter not in colors:
            colors[r.filter] = _bgr(filter_rgb(r.filter))  # as in each run's summary.png
    n = max(len(by_cond), 1)
    head = 40
    img = np.full((head + n * PANEL_H, len(METRICS) * PANEL_W, 3), 255, np.uint8)
    cv2.putText(img, title or "lmsim batch", (12, 28), FONT, 0.65, (0, 0, 0), 1, AA)
    if not by_cond:
        cv2.putText(img, "no completed runs", (12, head + 40), FONT, 0.6, INK, 1, AA)
    for i, (cond, by_filter) in enumerate(by_cond.items()):
        seeds = max(len(rs) for rs in by_filter.values())
        for j, (metric, ylabel) in enumerate(METRICS):
            _panel(img, j * PANEL_W, head + i * PANEL_H, f"{condition_label(cond, varying)}  ({seeds} runs)",
                   metric, ylabel, by_filter, colors)
    return img


def write_results_png(rows: list[Row], path: str | Path, title: str = "") -> Path:
    p = Path(path)
    if not cv2.imwrite(str(p), render_results(rows, title)):
        raise OSError(f"could not write {p}")
    return p
