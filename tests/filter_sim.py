"""Seeded runs for the filter tests: the simulator core without Zenoh.

The vehicle steers toward the nearest not-yet-visited landmark (true pose); the
simulator clips the commands, adds the Gaussian command noise and produces the
noisy readings of the visible landmarks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lmsim_zenoh.core import metrics, motion, sensing
from lmsim_zenoh.core.config import NOISE_PROFILES, NoiseProfile, SimConfig, WorldConfig
from lmsim_zenoh.core.geometry import wrap
from lmsim_zenoh.core.simulator import Simulator
from lmsim_zenoh.core.world import LandmarkMap
from lmsim_zenoh.filters import Filter, noise_covariances

CONSTRAINTS = motion.Constraints(0.1, 0.0546)
LIMITS = sensing.SensorLimits(3.0, -1.57, 1.57)


@dataclass
class Run:
    world: LandmarkMap
    poses: np.ndarray  # (T+1, 3) true poses, poses[0] = initial pose
    cmds: np.ndarray  # (T, 2) executed (clipped) commands
    meas: list[tuple[np.ndarray, np.ndarray, np.ndarray]]  # per step (ids, ranges, bearings)
    noise: NoiseProfile

    @property
    def V(self) -> np.ndarray:
        return noise_covariances(self.noise)[0]

    @property
    def W(self) -> np.ndarray:
        return noise_covariances(self.noise)[1]

    def seen_ids(self) -> set[int]:
        return {int(i) for ids, _, _ in self.meas for i in ids if i >= 0}


def simulate(seed: int = 0, steps: int = 1000, num_landmarks: int = 20, bound: float = 5.0,
             min_sep: float = 1.0, noise: NoiseProfile = NOISE_PROFILES["low"],
             world: LandmarkMap | None = None) -> Run:
    """Drive the real simulator core (no bus) with a closed-loop policy on the true pose."""
    cfg = SimConfig(world=WorldConfig(num_landmarks=num_landmarks, bound=bound, min_sep=min_sep),
                    constraints=CONSTRAINTS, sensor=LIMITS, noise=noise, seed=seed)
    sim = Simulator(cfg, landmarks=world)
    world = sim.landmarks
    poses, cmds, meas = [sim.pose.copy()], [], []
    visited = np.zeros(len(world), dtype=bool)
    for _ in range(steps):
        pose = sim.pose
        d = np.hypot(*(world.xy - pose[:2]).T)
        visited |= d < 0.7
        if visited.all():
            visited[:] = False
            visited[np.argmin(d)] = True
        goal = world.xy[np.argmin(np.where(visited, np.inf, d))]
        err = wrap(np.arctan2(goal[1] - pose[1], goal[0] - pose[0]) - pose[2])
        r = sim.step(0.1 if abs(err) < 0.3 else 0.02, err)
        poses.append(r.pose)
        cmds.append(r.cmd)
        meas.append((r.ids.astype(np.int64), r.ranges, r.bearings))
    return Run(world, np.array(poses), np.array(cmds), meas, noise)


def hide_ids(run: Run, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The run's readings with ids -1 and shuffled within each step (same noise realisation)."""
    rng = np.random.default_rng(seed)
    out = []
    for ids, r, b in run.meas:
        perm = rng.permutation(len(ids))
        out.append((np.full(len(ids), -1, dtype=np.int64), r[perm], b[perm]))
    return out


@dataclass
class Result:
    pos_err: np.ndarray  # (T,) position error per step
    nees: np.ndarray  # (T,) 3-DOF pose NEES per step (nan where the covariance is singular)
    final: object  # last Estimate

    @property
    def ate(self) -> float:
        return float(np.sqrt(np.mean(self.pos_err**2)))


def run_filter(f: Filter, run: Run, meas: list | None = None) -> Result:
    """Feed ``run`` to ``f`` step by step, as a filter process would."""
    meas = run.meas if meas is None else meas
    if f.needs_truth_landmarks:
        f.set_true_landmarks(run.world.ids, run.world.xy)
    est_poses, covs = [], []
    est = None
    for k, (cmd, (ids, r, b)) in enumerate(zip(run.cmds, meas, strict=True)):
        f.predict(float(cmd[0]), float(cmd[1]))
        if f.needs_truth_pose:
            f.set_true_pose(run.poses[k + 1])
        f.update(ids, r, b)
        est = f.estimate()
        est_poses.append(est.pose)
        covs.append(est.pose_cov)
    pos_err, _ = metrics.pose_errors(run.poses[1:], np.array(est_poses))
    return Result(pos_err, metrics.nees(run.poses[1:], np.array(est_poses), np.array(covs)), est)


def simulate_tour(seed: int = 0, steps: int = 1000, noise: str = "low",
                  scenario: str = "scenarios/default.toml") -> Run:
    """The headless demo's run without the bus: the scenario's world and noise profile, driven open-loop by
    the nearest-neighbour :class:`~lmsim_zenoh.core.tour.Tour` seeded with ``seed`` (as ``lmsim trajectory``)."""
    from lmsim_zenoh.core.config import load_sim_config
    from lmsim_zenoh.core.tour import Tour, TourConfig

    cfg = load_sim_config(scenario, noise=noise, seed=seed)
    sim = Simulator(cfg)
    tour = Tour(sim.landmarks.xy, sim.pose, cfg.constraints, TourConfig(num_iterations=steps),
                np.random.default_rng(seed))
    poses, cmds, meas = [sim.pose.copy()], [], []
    for fwd, ang in tour:
        r = sim.step(fwd, ang)
        poses.append(r.pose)
        cmds.append(r.cmd)
        meas.append((r.ids.astype(np.int64), r.ranges, r.bearings))
    return Run(sim.landmarks, np.array(poses), np.array(cmds), meas, cfg.noise)
