"""The cooperative EKF on a simulated fleet, per seed: robots with no sensor of their own beside one that sees.

    python benchmarks/fleet_coop_sim.py [--seeds 0 1 2 3 4 5] [--steps 400]
    python benchmarks/fleet_coop_sim.py --slam [--seeds 0 1 2 3] [--steps 1500]

Three robots drive straight side by side, 1 m apart (lmsim_zenoh.core.fleet, the "high" noise profile, 20
random landmarks): robot 0 sees landmarks and robots all round within 4 m, robots 1 and 2 see nothing.
Prints each robot's position ATE with the robot sightings (coop_ekf) and without (the same filter ignoring
them: three independent ekf_loc filters), per seed. The scenario of tests/test_fleet_coop.py.

``--slam``: three robots of the default scenario ("high" noise), each on its own tour (robot_tours), no map
given: each robot's ATE with the joint SLAM and the robot sightings (coop_slam), with the joint SLAM
alone (one shared map), and with a SLAM of its own (a one-robot coop_slam, which is ekf_slam).
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from lmsim_zenoh.core.config import NOISE_PROFILES, SimConfig, WorldConfig
from lmsim_zenoh.core.fleet import Fleet, robot_tours, tour_commands
from lmsim_zenoh.core.tour import TourConfig
from lmsim_zenoh.filters import noise_covariances
from lmsim_zenoh.filters.coop_ekf import CoopEkf, CoopOptions, CoopSlam, run_fleet

ROBOTS = [{"sensor": {"range_max": 4.0, "fov_min": -math.pi, "fov_max": math.pi}},
          {"init_pose": [-8.0, -2.0, 0.0], "sensor": {"range_max": 0.0}},
          {"init_pose": [-8.0, -4.0, 0.0], "sensor": {"range_max": 0.0}}]


def one_seed(seed: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
    cfg = SimConfig(world=WorldConfig(num_landmarks=20), seed=seed, noise=NOISE_PROFILES["high"],
                    init_pose=(-8.0, -3.0, 0.0))
    fleet = Fleet(cfg, ROBOTS)
    cmds, lm, rb, truth = [], [], [], []
    for _ in range(steps):
        out = fleet.step([(0.05, 0.0)] * len(fleet))
        cmds.append([o.result.cmd for o in out])
        lm.append([np.column_stack([o.result.ids, o.result.ranges, o.result.bearings]) for o in out])
        rb.append([o.robots for o in out])
        truth.append(fleet.poses)
    V, W = noise_covariances(cfg.noise)
    ates = []
    for use in (True, False):
        f = CoopEkf([s.init_pose for s in fleet.specs], V, W, options=CoopOptions(use_robots=use))
        f.set_true_landmarks(fleet.landmarks.ids, fleet.landmarks.xy)
        e = run_fleet(f, np.array(cmds), lm, rb)[:, :, :2] - np.array(truth)[:, :, :2]
        ates.append(np.sqrt(np.mean(np.sum(e**2, axis=2), axis=0)))
    return ates[0], ates[1]


def _ate(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(np.sum((est[:, :, :2] - truth[:, :, :2]) ** 2, axis=2), axis=0))


def slam_seed(seed: int, steps: int) -> dict[str, np.ndarray]:
    cfg = SimConfig(seed=seed, noise=NOISE_PROFILES["high"])
    fleet = Fleet(cfg, 3)
    tours = robot_tours(fleet, TourConfig(num_iterations=steps), seed=seed)
    cmds, lm, rb, truth = [], [], [], []
    for _ in range(steps):
        out = fleet.step(tour_commands(tours))
        cmds.append([o.result.cmd for o in out])
        lm.append([np.column_stack([o.result.ids, o.result.ranges, o.result.bearings]) for o in out])
        rb.append([o.robots for o in out])
        truth.append(fleet.poses)
    cmds_a, truth_a = np.array(cmds), np.array(truth)
    V, W = noise_covariances(cfg.noise)
    out: dict[str, np.ndarray] = {}
    for name, use in (("coop_slam", True), ("shared map", False)):
        f = CoopSlam([s.init_pose for s in fleet.specs], V, W, options=CoopOptions(use_robots=use))
        out[name] = _ate(run_fleet(f, cmds_a, lm, rb), truth_a)
    none = [[np.zeros((0, 3))] for _ in lm]
    out["own SLAM"] = np.array([_ate(run_fleet(CoopSlam([s.init_pose], V, W), cmds_a[:, k:k + 1],
                                               [[row[k]] for row in lm], none), truth_a[:, k:k + 1])[0]
                                for k, s in enumerate(fleet.specs)])
    out["sightings"] = np.array([sum(row[k].shape[0] for row in rb) for k in range(len(fleet))])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=None, help="default 0-5 (--slam: 0-3)")
    ap.add_argument("--steps", type=int, default=None, help="default 400 (--slam: 1500)")
    ap.add_argument("--slam", action="store_true", help="the SLAM comparison (default seeds 0-3, 1500 steps)")
    a = ap.parse_args(argv)
    if a.steps is not None and a.steps < 1:
        print("fleet_coop_sim: --steps must be >= 1", file=sys.stderr)
        return 2
    if a.slam:
        print("| seed | robot | coop_slam (m) | shared map only (m) | own SLAM (m) | robot sightings made |")
        print("|---|---|---|---|---|---|")
        for seed in a.seeds or [0, 1, 2, 3]:
            r = slam_seed(seed, a.steps or 1500)
            for k in range(3):
                print(f"| {seed} | {k} | {r['coop_slam'][k]:.3f} | {r['shared map'][k]:.3f} | {r['own SLAM'][k]:.3f} | "
                      f"{r['sightings'][k]} |")
        return 0
    print("| seed | robot 0 coop / alone (m) | robot 1 coop / alone (m) | robot 2 coop / alone (m) |")
    print("|---|---|---|---|")
    for seed in a.seeds or [0, 1, 2, 3, 4, 5]:
        coop, alone = one_seed(seed, a.steps or 400)
        print(f"| {seed} | " + " | ".join(f"{c:.3f} / {s:.3f}" for c, s in zip(coop, alone, strict=True)) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
