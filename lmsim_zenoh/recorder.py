"""Collects truth and filter states during a run and turns them into TUM files and a summary.

Fed with decoded protocol messages (from any thread); no Zenoh import.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lmsim_zenoh import metrics
from lmsim_zenoh import protocol as P
from lmsim_zenoh.node import Port
from lmsim_zenoh.sensing import SensorLimits, range_bearing, visible

LATE_S = 1.0  # a filter's first state for a step this long after the step's truth counts as late


@dataclass
class _Track:
    poses: dict[int, np.ndarray] = field(default_factory=dict)
    covs: dict[int, np.ndarray] = field(default_factory=dict)
    last: P.FilterState | None = None
    late: int = 0  # steps whose first state came LATE_S or more after their truth (caught up from history)
    lost_steps: int = 0  # steps whose state was marked lost
    lost_from: int | None = None


def laps_around(xy: np.ndarray, centre: tuple[float, float] = (0.0, 0.0)) -> float:
    """Signed turns of the path around ``centre`` (the world's centre: the track course loops around it)."""
    if len(xy) < 2:
        return 0.0
    a = np.unwrap(np.arctan2(xy[:, 1] - centre[1], xy[:, 0] - centre[0]))
    return float((a[-1] - a[0]) / (2 * np.pi))


class Recorder:
    """What a headless run keeps; ``INPUTS`` are the keys it is fed (the demo subscribes to them)."""

    INPUTS: tuple[Port, ...] = (Port(P.TRUTH_INIT), Port(P.TRUTH_LANDMARKS), Port(P.GRID), Port(P.TRUTH_POSE),
                                Port(f"{P.FILTER_STATE}/*"), Port(P.PLAN_PATH))

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.init: P.TruthInit | None = None
        self.landmarks: P.TruthLandmarks | None = None
        self.grid: P.Grid | None = None
        self.truth: dict[int, np.ndarray] = {}
        self.truth_time: dict[int, float] = {}  # when each step's truth arrived (first time)
        self.collisions = 0
        self.filters: dict[str, _Track] = {}
        self.first_time: float | None = None
        self.last_time: float | None = None
        self.plan_paths = 0
        self.last_goal: tuple[float, float] | None = None
        self.goals_reached = 0
        self.reached_at: list[tuple[int, tuple[float, float] | None]] = []  # (step, goal) per goal reached
        self._handlers = self._handler_table()

    def on_message(self, key: str, msg: Any) -> None:
        now = time.monotonic()
        handler = self._handlers.get(P.key_spec(key).key)
        with self._lock:
            if handler is not None:
                handler(msg, now)
            self.last_time = now

    def _handler_table(self) -> dict[str, Any]:
        return {P.TRUTH_POSE: self._on_truth, P.FILTER_STATE: self._on_state, P.PLAN_PATH: self._on_path,
                P.TRUTH_INIT: lambda m, _: setattr(self, "init", m),
                P.TRUTH_LANDMARKS: lambda m, _: setattr(self, "landmarks", m),
                P.GRID: lambda m, _: setattr(self, "grid", m)}

    def _on_truth(self, msg: P.TruthPose, now: float) -> None:
        if self.first_time is None:
            self.first_time = now
        self.truth[msg.step] = msg.pose
        self.truth_time.setdefault(msg.step, now)
        if msg.collisions is not None:
            self.collisions = max(self.collisions, msg.collisions)

    def _on_state(self, msg: P.FilterState, now: float) -> None:
        tr = self.filters.setdefault(msg.filter, _Track())
        if msg.step > 0 and msg.step not in tr.poses:  # the first state for this step
            if now - self.truth_time.get(msg.step, now) >= LATE_S:
                tr.late += 1
            if msg.lost:
                tr.lost_steps += 1
                tr.lost_from = msg.step if tr.lost_from is None else min(tr.lost_from, msg.step)
        if msg.step > 0:
            tr.poses[msg.step] = msg.pose
            tr.covs[msg.step] = msg.pose_cov
        if tr.last is None or msg.step >= tr.last.step:
            tr.last = msg

    def _on_path(self, msg: P.PlanPath, now: float) -> None:
        self.plan_paths += 1
        if msg.goals_reached is not None and msg.goals_reached > self.goals_reached:
            self.goals_reached = msg.goals_reached
            self.reached_at.append((msg.step, self.last_goal))  # before a queued next goal replaces it
        if msg.goal is not None and msg.mode != "local":  # a local target is not a user's goal
            self.last_goal = msg.goal

    def progress(self) -> tuple[int, dict[str, int]]:
        """Highest truth step and each filter's highest step."""
        with self._lock:
            return (max(self.truth, default=0),
                    {n: (t.last.step if t.last else 0) for n, t in self.filters.items()})

    def complete(self, steps: int, expected_filters: int = 0) -> bool:
        top, fs = self.progress()
        return top >= steps and len(fs) >= expected_filters and all(s >= steps for s in fs.values())

    def true_landmarks_seen(self) -> int | None:
        """How many true landmarks the vehicle detected (the sim's own visibility test on the true path)."""
        if self.landmarks is None or self.init is None or not self.truth:
            return None
        lim = self.init.sensor or SensorLimits()
        seen = np.zeros(len(self.landmarks.ids), bool)
        for pose in self.truth.values():
            r, b = range_bearing(pose, self.landmarks.xy)
            seen |= visible(r, b, lim)
        return int(seen.sum())

    def summary(self, steps: int, seed: int | None, extra: dict | None = None) -> dict:
        with self._lock:
            truth_steps = sorted(s for s in self.truth if 1 <= s <= steps)
            wall = (self.last_time - self.first_time) if self.first_time and self.last_time else 0.0
            out: dict[str, Any] = {"steps": len(truth_steps), "seed": seed, "wall_s": round(wall, 4),
                                   "steps_per_s": round(len(truth_steps) / wall, 1) if wall > 0 else None,
                                   "filters": {}}
            for name, tr in sorted(self.filters.items()):
                common = [s for s in truth_steps if s in tr.poses]
                truth = np.array([self.truth[s] for s in common]).reshape(-1, 3)
                est = np.array([tr.poses[s] for s in common]).reshape(-1, 3)
                cov = np.array([tr.covs[s] for s in common]).reshape(-1, 3, 3)
                m: dict[str, Any] = {"steps": len(common), **metrics.summarize(truth, est, cov),
                                     "late_steps": tr.late, "missing_steps": len(truth_steps) - len(common),
                                     "lost": tr.lost_from is not None, "lost_steps": tr.lost_steps,
                                     "lost_from_step": tr.lost_from}
                last = tr.last
                m["landmarks_seen"] = int(len(last.ids)) if last is not None else 0
                m["landmark_rmse"] = None
                if last is not None and self.landmarks is not None and len(last.ids):
                    m["landmark_rmse"] = metrics.landmark_rmse(self.landmarks.ids, self.landmarks.xy, last.ids,
                                                               last.landmarks, by_id=last.id_source == "truth")
                out["filters"][name] = m
        out["true_landmarks"] = int(len(self.landmarks.ids)) if self.landmarks is not None else None
        out["true_landmarks_seen"] = self.true_landmarks_seen()
        if self.grid is not None:
            out["collisions"] = self.collisions
        with self._lock:
            truth = np.array([self.truth[s] for s in sorted(self.truth) if s <= steps]).reshape(-1, 3)
            if self.init is not None and len(truth):
                truth = np.vstack([self.init.pose, truth])
            out["laps"] = round(laps_around(truth[:, :2]), 3) if len(truth) else 0.0
            if self.plan_paths:
                out["goals_reached"] = self.goals_reached
                out["last_goal"] = list(self.last_goal) if self.last_goal else None
                out["final_goal_dist"] = (round(float(np.hypot(*(truth[-1, :2] - self.last_goal))), 4)
                                          if self.last_goal and len(truth) else None)
                # The true distance to each goal at the step the planner declared it reached.
                out["reached_goal_dists"] = [
                    round(float(np.hypot(*(self.truth[s][:2] - np.asarray(g)))), 4)
                    for s, g in self.reached_at if g is not None and s in self.truth]
        if extra:
            out.update(extra)
        return out

    def write(self, out_dir: str | Path, steps: int, seed: int | None, extra: dict | None = None) -> dict:
        """Write truth.tum, <filter>.tum and summary.json into ``out_dir``; returns the summary."""
        d = Path(out_dir)
        d.mkdir(parents=True, exist_ok=True)
        dt = self.init.dt if self.init else 0.05
        with self._lock:
            truth_steps = sorted(s for s in self.truth if 1 <= s <= steps)
            metrics.write_tum(d / "truth.tum", np.array(truth_steps) * dt,
                              np.array([self.truth[s] for s in truth_steps]))
            for name, tr in self.filters.items():
                st = sorted(s for s in tr.poses if 1 <= s <= steps)
                metrics.write_tum(d / f"{name}.tum", np.array(st) * dt, np.array([tr.poses[s] for s in st]))
        summary = self.summary(steps, seed, extra)
        (d / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        return summary
