"""The cooperative EKF on a simulated fleet, per seed: robots with no sensor of their own beside one that sees.

    python benchmarks/fleet_coop_sim.py [--seeds 0 1 2 3 4 5] [--steps 400]

Three robots drive straight side by side, 1 m apart (lmsim_zenoh.core.fleet, the "high" noise profile, 20
random landmarks): robot 0 sees landmarks and robots all round within 4 m, robots 1 and 2 see nothing.
Prints each robot's position ATE with the robot sightings (coop_ekf) and without (the same filter ignoring
them: three independent ekf_loc filters), per seed. The scenario of tests/test_fleet_coop.py.
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from lmsim_zenoh.core.config import NOISE_PROFILES, SimConfig, WorldConfig
from lmsim_zenoh.core.fleet import Fleet
from lmsim_zenoh.filters import noise_covariances
from lmsim_zenoh.filters.coop_ekf import CoopEkf, CoopOptions, run_fleet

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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5])
    ap.add_argument("--steps", type=int, default=400)
    a = ap.parse_args(argv)
    if a.steps < 1:
        print("fleet_coop_sim: --steps must be >= 1", file=sys.stderr)
        return 2
    print("| seed | robot 0 coop / alone (m) | robot 1 coop / alone (m) | robot 2 coop / alone (m) |")
    print("|---|---|---|---|")
    for seed in a.seeds:
        coop, alone = one_seed(seed, a.steps)
        print(f"| {seed} | " + " | ".join(f"{c:.3f} / {s:.3f}" for c, s in zip(coop, alone, strict=True)) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
