"""``lmsim sim``: the simulator. One noisy step per ``sim/cmd``; publishes truth and measurements."""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import replace

from lmsim_zenoh import protocol as P
from lmsim_zenoh.bus import Bus, bus_config_from_args
from lmsim_zenoh.config import NOISE_PROFILES, load_sim_config
from lmsim_zenoh.planning.occupancy import OccupancyGrid
from lmsim_zenoh.simulator import Simulator

log = logging.getLogger("lmsim.sim")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="scenarios/default.toml", metavar="FILE",
                   help="scenario TOML (world, vehicle, sensor, noise, run); default %(default)s")
    p.add_argument("--seed", type=int, default=None,
                   help="seed of the world and all noise (default: the scenario's)")
    p.add_argument("--noise", choices=tuple(NOISE_PROFILES), default=None,
                   help="noise profile (overrides the scenario)")
    p.add_argument("--hide-ids", action="store_true", default=None,
                   help="send ids = -1 in sim/meas: filters must associate detections themselves")
    p.add_argument("--landmarks", metavar="CSV", default=None,
                   help="landmark file (id,x,y) instead of the scenario's world")
    p.add_argument("--map", metavar="IMAGE", default=None,
                   help="occupancy map image (PNG/JPG) published on sim/grid (overrides the scenario's occ_map)")


def run(args: argparse.Namespace) -> int:
    cfg = load_sim_config(args.scenario, noise=args.noise, seed=args.seed, hide_ids=args.hide_ids)
    if args.landmarks:
        cfg = replace(cfg, world=replace(cfg.world, kind="csv", csv=args.landmarks))
    if args.map:
        cfg = replace(cfg, world=replace(cfg.world, occ_map=args.map))
    grid = _load_grid(cfg)
    sim = Simulator(cfg, occupied=(lambda x, y: grid.is_occupied(x, y, inflated=False)) if grid else None)
    n = cfg.noise
    init = P.TruthInit(sim.pose.copy(), cfg.dt, noise=vars(n), constraints=vars(cfg.constraints),
                       sensor=vars(cfg.sensor), hide_ids=cfg.hide_ids, bound=cfg.world.bound)
    log.info("world: %d landmarks (%s), seed %d, noise sigma fwd=%g ang=%g range=%g bearing=%g%s",
             len(sim.landmarks), cfg.world.kind, cfg.seed, n.sigma_fwd, n.sigma_ang, n.sigma_range,
             n.sigma_bearing, f", grid {grid.rows}x{grid.cols}" if grid else "")

    with Bus(bus_config_from_args(args), "sim", log) as bus:
        pub_init = bus.publisher(P.TRUTH_INIT, latched=True)
        pub_lms = bus.publisher(P.TRUTH_LANDMARKS, latched=True)
        pub_pose = bus.publisher(P.TRUTH_POSE)
        pub_meas = bus.publisher(P.MEAS)
        pub_init.put(init)
        pub_lms.put(P.TruthLandmarks(sim.landmarks.ids, sim.landmarks.xy))
        if grid is not None:
            bus.publisher(P.GRID, latched=True).put(grid.to_msg())
        def on_cmd(key: str, cmd: P.Cmd) -> None:
            # Runs on the sim/cmd subscriber's thread, the only one that touches the simulator: one
            # step per command, in order, without a hand-off to another thread (it is on the
            # closed loop's critical path).
            if cmd.step is not None and cmd.step <= sim.step_count:
                bus.warn("stale-cmd", f"dropped sim/cmd for step {cmd.step}: already at step {sim.step_count}")
                return
            r = sim.step(cmd.fwd, cmd.ang)
            # The measurement first: the filters wait for it (a mapping filter pairs the pose by step).
            pub_meas.put(P.Meas(r.step, r.t, r.cmd, r.ids, r.ranges, r.bearings))
            pub_pose.put(P.TruthPose(r.step, r.t, r.pose, sim.collisions if grid is not None else None))
            if r.collided:
                bus.warn("collision", f"step {r.step}: true pose {r.pose[:2].round(2).tolist()} is in an occupied cell")

        bus.subscribe(P.CMD, on_cmd)
        bus.announce()
        last_report, last_steps = time.monotonic(), 0
        while True:
            time.sleep(1.0)  # the work happens in on_cmd; this thread reports and waits for a signal
            now, steps = time.monotonic(), sim.step_count
            if now - last_report >= 10.0 and steps > last_steps:
                log.info("step %d (%.0f steps/s), collisions %d, %s", steps,
                         (steps - last_steps) / (now - last_report), sim.collisions, bus.error_summary())
                last_report, last_steps = now, steps


def _load_grid(cfg):
    if not cfg.world.occ_map:
        return None
    w = cfg.world
    return OccupancyGrid.from_image(w.occ_map, bound=w.bound, size=w.occ_map_size, threshold=w.occ_threshold,
                                    balloon=w.occ_map_balloon_amt)
