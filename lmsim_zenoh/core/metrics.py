"""Evaluation: trajectory errors, NEES, landmark errors, TUM files.

All functions take arrays aligned by step (row k of the truth and of the
estimate belong to the same step).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from lmsim_zenoh.core.geometry import wrap_angle


def pose_errors(truth: np.ndarray, est: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position error norm (m) and wrapped heading error (rad) per step."""
    truth, est = np.asarray(truth, float).reshape(-1, 3), np.asarray(est, float).reshape(-1, 3)
    return np.hypot(*(est[:, :2] - truth[:, :2]).T), wrap_angle(est[:, 2] - truth[:, 2])


def nees(truth: np.ndarray, est: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """3-DOF pose NEES e^T P^-1 e per step; NaN where P is not positive definite (e.g. a known pose)."""
    truth, est = np.asarray(truth, float).reshape(-1, 3), np.asarray(est, float).reshape(-1, 3)
    cov = np.asarray(cov, float).reshape(-1, 3, 3)
    e = est - truth
    e[:, 2] = wrap_angle(e[:, 2])
    out = np.full(len(e), np.nan)
    for k in range(len(e)):
        try:
            L = np.linalg.cholesky(cov[k])
        except np.linalg.LinAlgError:
            continue
        y = np.linalg.solve(L, e[k])
        out[k] = float(y @ y)
    return out


def step_errors(truth: np.ndarray, est: np.ndarray, cov: np.ndarray) -> tuple[float, float, float]:
    """One step's (position error, wrapped heading error, NEES) in scalar arithmetic: what
    :func:`pose_errors` and :func:`nees` give for one row, without numpy's per-call cost (the recorder
    scores every state as it comes). NEES is NaN where ``cov`` is not positive definite."""
    tx, ty, tyaw = np.asarray(truth, float).reshape(3).tolist()
    ex, ey, eyaw = np.asarray(est, float).reshape(3).tolist()
    dx, dy = ex - tx, ey - ty
    dyaw = (eyaw - tyaw + math.pi) % (2.0 * math.pi) - math.pi
    c = np.asarray(cov, float).reshape(9).tolist()
    a11, a21, a22, a31, a32, a33 = c[0], 0.5 * (c[3] + c[1]), c[4], 0.5 * (c[6] + c[2]), 0.5 * (c[7] + c[5]), c[8]
    nees_v = math.nan
    if a11 > 0.0:  # Cholesky L L^T = P, then |L^-1 e|^2
        l11 = math.sqrt(a11)
        l21, l31 = a21 / l11, a31 / l11
        d2 = a22 - l21 * l21
        if d2 > 0.0:
            l22 = math.sqrt(d2)
            l32 = (a32 - l31 * l21) / l22
            d3 = a33 - l31 * l31 - l32 * l32
            if d3 > 0.0:
                l33 = math.sqrt(d3)
                y1 = dx / l11
                y2 = (dy - l21 * y1) / l22
                y3 = (dyaw - l31 * y1 - l32 * y2) / l33
                nees_v = y1 * y1 + y2 * y2 + y3 * y3
    return math.hypot(dx, dy), dyaw, nees_v


def match_landmarks(true_ids: np.ndarray, true_xy: np.ndarray, est_ids: np.ndarray, est_xy: np.ndarray,
                    by_id: bool) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (true index, estimate index): by id, or (filter's own ids) greedily by nearest distance."""
    true_xy, est_xy = np.asarray(true_xy, float).reshape(-1, 2), np.asarray(est_xy, float).reshape(-1, 2)
    if by_id:
        pos = {int(i): k for k, i in enumerate(true_ids)}
        pairs = [(pos[int(i)], j) for j, i in enumerate(est_ids) if int(i) in pos]
    else:
        d = np.linalg.norm(true_xy[:, None, :] - est_xy[None, :, :], axis=2) if len(true_xy) and len(est_xy) \
            else np.zeros((len(true_xy), len(est_xy)))
        pairs, used_t, used_e = [], set(), set()
        for flat in np.argsort(d, axis=None):
            ti, ej = divmod(int(flat), d.shape[1])
            if ti not in used_t and ej not in used_e:
                pairs.append((ti, ej))
                used_t.add(ti)
                used_e.add(ej)
    if not pairs:
        return np.zeros(0, int), np.zeros(0, int)
    a = np.array(pairs, dtype=int)
    return a[:, 0], a[:, 1]


def landmark_rmse(true_ids, true_xy, est_ids, est_xy, by_id: bool = True) -> float | None:
    ti, ej = match_landmarks(np.asarray(true_ids), true_xy, np.asarray(est_ids), est_xy, by_id)
    if len(ti) == 0:
        return None
    d = np.asarray(est_xy, float).reshape(-1, 2)[ej] - np.asarray(true_xy, float).reshape(-1, 2)[ti]
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def write_tum(path: str | Path, t: np.ndarray, poses: np.ndarray) -> None:
    """TUM trajectory: ``t x y z qx qy qz qw`` per line (planar: z = 0, rotation about z)."""
    poses = np.asarray(poses, float).reshape(-1, 3)
    with open(path, "w") as fh:
        for tk, pose in zip(np.asarray(t, float), poses, strict=True):
            fh.write(tum_line(tk, pose))


def tum_line(t: float, pose: np.ndarray) -> str:
    """One TUM line for a planar pose (the same text whether a file is written at once or as a run goes)."""
    x, y, yaw = np.asarray(pose, float).reshape(3).tolist()
    h = yaw / 2.0
    return f"{float(t):.6f} {x:.9f} {y:.9f} 0 0 0 {math.sin(h):.9f} {math.cos(h):.9f}\n"


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    a = np.loadtxt(path, ndmin=2)
    yaw = 2.0 * np.arctan2(a[:, 6], a[:, 7])
    return a[:, 0], np.column_stack([a[:, 1], a[:, 2], wrap_angle(yaw)])
