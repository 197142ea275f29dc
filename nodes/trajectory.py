"""``lmsim trajectory``: the nearest-neighbour landmark tour, one ``sim/cmd`` per step.

Real time: one command every dt. ``--fast``: as fast as the pipeline takes them,
keeping at most ``--window`` commands ahead of the last ``sim/meas`` seen (flow
control, no sleeps), so nothing is lost however slow the simulator is.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time

import numpy as np

from lmsim_zenoh import protocol as P
from lmsim_zenoh.bus import Bus, UsageError, bus_config_from_args
from lmsim_zenoh.motion import Constraints
from lmsim_zenoh.trajectory import Tour, TourConfig

log = logging.getLogger("lmsim.trajectory")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--steps", type=int, default=1000, help="number of commands (num_iterations); default %(default)s")
    p.add_argument("--seed", type=int, default=0, help="seed of the noisy landmark copy; default %(default)s")
    p.add_argument("--fast", action="store_true", help="as fast as the pipeline allows instead of 1/dt in real time")
    p.add_argument("--window", type=int, default=8,
                   help="--fast: commands allowed ahead of the last sim/meas received; default %(default)s")
    p.add_argument("--landmark-noise", type=float, default=0.2, help="uniform +- noise on the map copy (m)")
    p.add_argument("--visitation-threshold", type=float, default=3.0, help="distance that counts as visited (m)")
    p.add_argument("--wait", type=float, default=30.0, help="seconds to wait for the simulator; default %(default)s")


def run(args: argparse.Namespace) -> int:
    if args.steps < 0 or args.window < 1:
        raise UsageError("--steps must be >= 0 and --window >= 1")
    latest: dict[str, object] = {}
    got = threading.Condition()
    last_meas = [0]

    def on_latched(key: str, msg: object) -> None:
        with got:
            latest[key] = msg
            got.notify_all()

    def on_meas(key: str, msg: P.Meas) -> None:
        with got:
            last_meas[0] = max(last_meas[0], msg.step)
            got.notify_all()

    with Bus(bus_config_from_args(args), "trajectory", log) as bus:
        bus.subscribe(P.TRUTH_INIT, on_latched, latched=True)
        bus.subscribe(P.TRUTH_LANDMARKS, on_latched, latched=True)
        bus.subscribe(P.MEAS, on_meas)
        pub = bus.publisher(P.CMD)
        bus.announce()
        with got:
            if not got.wait_for(lambda: P.TRUTH_INIT in latest and P.TRUTH_LANDMARKS in latest, args.wait):
                log.error("no simulator: sim/truth/init and sim/truth/landmarks not received in %.0f s", args.wait)
                return 1
        init: P.TruthInit = latest[P.TRUTH_INIT]  # type: ignore[assignment]
        lms: P.TruthLandmarks = latest[P.TRUTH_LANDMARKS]  # type: ignore[assignment]
        if not pub.wait_matched(args.wait):
            log.error("no subscriber on sim/cmd after %.0f s", args.wait)
            return 1
        c = init.constraints or {}
        constraints = Constraints(**c) if c else Constraints()
        tour = Tour(lms.xy, init.pose, constraints,
                    TourConfig(args.landmark_noise, args.visitation_threshold, args.steps),
                    np.random.default_rng(args.seed))
        with got:
            start_step = last_meas[0]  # the sim may already have run steps (restart)
        log.info("tour over %d landmarks, %d steps, %s", len(lms.ids), args.steps,
                 "fast" if args.fast else f"real time at {1 / init.dt:.0f} Hz")
        t0 = time.monotonic()
        for k, (fwd, ang) in enumerate(tour, start=1):
            if args.fast:
                with got:
                    while k - (last_meas[0] - start_step) > args.window:
                        if not got.wait(5.0):
                            log.warning("no sim/meas for 5 s (last step %d); still waiting", last_meas[0])
            else:
                delay = t0 + (k - 1) * init.dt - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            pub.put(P.Cmd(fwd, ang, start_step + k))
        # Let the last measurements arrive before leaving, so the pipeline drains.
        with got:
            got.wait_for(lambda: last_meas[0] - start_step >= args.steps, 10.0)
        wall = time.monotonic() - t0
        log.info("sent %d commands in %.2f s (%.0f steps/s)", args.steps, wall, args.steps / max(wall, 1e-9))
    return 0
