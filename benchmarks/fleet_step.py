"""The fleet core's own speed: robot-steps per second of lmsim_zenoh.core.fleet.Fleet.step, in one process, no bus.

    python benchmarks/fleet_step.py [--robots 1 8 32 64] [--robot-steps 4000] [--rounds 5]

Each fleet (the default scenario, robots side by side 1 m apart) drives its robots' tours (robot_tours); the
commands are computed before the clock starts, so the figure is the world's step alone: every robot's motion
and landmark readings plus the robot sightings (N - 1 candidates per robot). Prints the median over
``--rounds`` rounds of about ``--robot-steps`` robot-steps each, and the per-step time of the whole world.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np

from lmsim_zenoh.core.config import SimConfig
from lmsim_zenoh.core.fleet import Fleet, robot_tours, tour_commands
from lmsim_zenoh.core.tour import TourConfig


def one_round(n: int, steps: int, seed: int) -> float:
    """Robot-steps per second of one fleet of ``n`` over ``steps`` steps."""
    fleet = Fleet(SimConfig(seed=seed), n)
    tours = robot_tours(fleet, TourConfig(num_iterations=steps), seed=seed)
    cmds = np.array([tour_commands(tours) for _ in range(steps)])
    t = time.perf_counter()
    for c in cmds:
        fleet.step(c)
    return n * steps / (time.perf_counter() - t)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, nargs="+", default=[1, 8, 32, 64])
    ap.add_argument("--robot-steps", type=int, default=4000)
    ap.add_argument("--rounds", type=int, default=5)
    a = ap.parse_args(argv)
    if min(a.robots) < 1 or a.robot_steps < 1 or a.rounds < 1:
        print("fleet_step: --robots, --robot-steps and --rounds must be >= 1", file=sys.stderr)
        return 2
    print("| robots | steps per round | robot-steps/s (median) | world step (ms) |\n|---|---|---|---|")
    for n in a.robots:
        steps = max(10, a.robot_steps // n)
        rate = statistics.median(one_round(n, steps, seed) for seed in range(a.rounds))
        print(f"| {n} | {steps} | {rate:.0f} | {1e3 * n / rate:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
