"""``lmsim fleet``: the simulator of a fleet. N robots in one world (:mod:`lmsim_zenoh.core.fleet`), one world
step when every robot has sent its command for it; each robot's truth and measurements on its own keys.

Robot 0 is today's single robot on today's keys (``sim/cmd``, ``sim/meas``, ``sim/truth/pose``,
``sim/truth/init``), robot k >= 1 on ``robot/<k>/...`` (the protocol's ``PER_ROBOT`` table); the map and the
grid are shared. ``robot/<k>/sim/truth/init`` is robot k's start pose, noise, constraints and sensor, so a
filter or tour started with ``--robot k`` needs nothing else. Each robot's ``sim/meas`` carries the robots it
sighted (``robots``, omitted when it sighted none). A robot's commands are taken as the single sim takes them
(in step order, early ones held, stale ones dropped), so each robot's tour keeps its window and its lead; the
world waits for the slowest robot's command. Every robot's per-step keys keep their history, so a robot's
late or restarted filter catches up as a single robot's does.
"""

from __future__ import annotations

import secrets
import time
import tomllib
from collections import Counter
from dataclasses import dataclass, replace

from lmsim_zenoh.core.config import NOISE_PROFILES, ConfigError, resolve_path
from lmsim_zenoh.core.fleet import MAX_ROBOTS, Fleet, robot_specs
from lmsim_zenoh.core.options import opt
from lmsim_zenoh.nodes.sim import CMD_WINDOW, SimLogic, load_grid, sim_config
from lmsim_zenoh.runtime.node import NodeDef, Out, Port
from lmsim_zenoh.wire import protocol as P


@dataclass(frozen=True)
class FleetSimOptions:
    robots: int | None = opt(None, "robots in the world: ids 0..N-1, robot k starting k m to the left of the "
                             "scenario's start (robot 0 on today's keys, robot k on robot/<k>/...); default: the "
                             "scenario's robots (a count, or [[robots]] tables), else 2")
    scenario: str = opt("scenarios/default.toml", "scenario TOML (world, vehicle, sensor, noise, run)",
                        metavar="FILE", run="scenario")
    seed: int | None = opt(None, "seed of the world and all noise (default: the scenario's)", run="seed")
    noise: str | None = opt(None, "noise profile of every robot (overrides the scenario)",
                            choices=tuple(NOISE_PROFILES), run="noise")
    hide_ids: bool | None = opt(None, "send ids = -1 in sim/meas: filters must associate detections themselves",
                                run="hide_ids")
    landmarks: str | None = opt(None, "landmark file (id,x,y) instead of the scenario's world", metavar="CSV")
    map: str | None = opt(None, "occupancy map image (PNG/JPG) published on sim/grid (overrides the scenario's "
                          "occ_map)", metavar="IMAGE")
    history: int = opt(P.DEFAULT_HISTORY, "steps of each robot's sim/meas and sim/truth/pose kept for late or "
                       "restarted filters")

    def check(self) -> None:
        if self.robots is not None and not 1 <= self.robots <= MAX_ROBOTS:
            raise ValueError(f"--robots must be in [1, {MAX_ROBOTS}]")
        if self.history < 1:
            raise ValueError("--history must be >= 1")


DEFAULT_ROBOTS = 2


def robot_table(o: FleetSimOptions) -> int | list:
    """``--robots``, else the scenario's ``robots`` (a count or a list of robot tables, checked by
    :func:`~lmsim_zenoh.core.fleet.robot_specs`), else ``DEFAULT_ROBOTS``."""
    if o.robots is not None:
        return o.robots
    path = resolve_path(o.scenario)
    try:
        return tomllib.loads(path.read_text()).get("robots", DEFAULT_ROBOTS)
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"{path}: {e}") from None


def robot_count(o: FleetSimOptions) -> int:
    """How many robots the options give (the ports depend on it); a malformed table counts as given."""
    table = robot_table(o)
    return min(len(table) if isinstance(table, list) else table if isinstance(table, int) else 1, MAX_ROBOTS)


class FleetSimLogic(SimLogic):
    """Owns the :class:`~lmsim_zenoh.core.fleet.Fleet`: one world step per set of the robots' commands, in step
    order. Gives way to an earlier sim of the namespace as the single sim does (its checks are inherited)."""

    def __init__(self, o: FleetSimOptions) -> None:
        cfg = sim_config(o)  # type: ignore[arg-type]  (the fields sim_config reads)
        self.grid = grid = load_grid(cfg)
        specs = robot_specs(cfg, robot_table(o))  # a bad robot table: a ConfigError naming the robot and key
        try:
            self.fleet = Fleet(cfg, specs,
                               occupied=(lambda x, y: grid.is_occupied(x, y, inflated=False)) if grid else None)
        except (OSError, UnicodeDecodeError, ValueError) as e:  # a bad landmark file or an impossible world
            raise ConfigError(f"world: {e}") from None
        self.n = len(self.fleet)
        self.sim = self.fleet.sims[0]  # robot 0: its step count is the world's (what the inherited checks read)
        self.cfg = cfg
        self.journal = None  # not for fleets yet
        self._init_run()
        self.waiting: list[dict[int, P.Cmd]] = [{} for _ in range(self.n)]  # per robot: held commands by step
        self.keys = {P.robot_key(P.CMD, k): k for k in range(self.n)}

    def _init_run(self) -> None:
        """What SimLogic.__init__ sets besides the world (run id, tokens, counters)."""
        self.run = secrets.token_hex(8)
        self.held = {}
        self.started = time.time()
        self.tokens = set()
        self.other_init = None
        self.dropped = Counter()
        self._rate = (time.monotonic(), 0)

    def start(self, ctx, now: float) -> list[Out]:
        self.ctx = ctx
        cfg, fleet = self.cfg, self.fleet
        ctx.log.info("world: %d robots, %d landmarks (%s), seed %d%s", self.n, len(fleet.landmarks), cfg.world.kind,
                     cfg.seed, f", grid {self.grid.rows}x{self.grid.cols}" if self.grid else "")
        out: list[Out] = []
        for s in fleet.specs:
            init = P.TruthInit(fleet.sims[s.id].pose.copy(), cfg.dt, noise=s.noise, constraints=s.constraints,
                               sensor=s.sensor, hide_ids=cfg.hide_ids, bound=cfg.world.bound, run=self.run,
                               started=self.started)
            out.append((P.robot_key(P.TRUTH_INIT, s.id), init))
        out.append((P.TRUTH_LANDMARKS, P.TruthLandmarks(fleet.landmarks.ids, fleet.landmarks.xy, self.run)))
        if self.grid is not None:
            out.append((P.GRID, replace(self.grid.to_msg(), run=self.run)))
        return out

    def handle(self, key: str, msg, now: float) -> list[Out]:
        k = self.keys.get(key)
        if k is None:  # sim/truth/init of another sim, node tokens: as the single sim
            return super().handle(key, msg, now)
        cmd: P.Cmd = msg
        count = self.sim.step_count
        if cmd.run is not None and cmd.run != self.run:
            return self._drop("other-run", f"dropped {key} for run {P.printable(cmd.run)}: this is run {self.run}")
        held = self.waiting[k]
        step = cmd.step
        if step is None:  # no step number: this robot's next step not yet commanded
            step = count + 1
            while step in held:
                step += 1
        if step <= count:
            self.dropped["stale"] += 1  # a re-sent command already executed: normal after a fault
            return []
        if step > count + CMD_WINDOW:
            return self._drop("far-ahead", f"dropped {key} for step {step}: at step {count} (window {CMD_WINDOW})")
        held[step] = cmd
        out: list[Out] = []
        nxt = count + 1
        while all(nxt in h for h in self.waiting):
            out += self._world_step([h.pop(nxt) for h in self.waiting])
            nxt += 1
        return out

    def _world_step(self, cmds: list[P.Cmd]) -> list[Out]:
        steps = self.fleet.step([(c.fwd, c.ang) for c in cmds])
        out: list[Out] = []
        for k, fs in enumerate(steps):
            r = fs.result
            if r.collided:
                self.ctx.warn(f"collision:{k}", f"robot {k}, step {r.step}: true pose {r.pose[:2].round(2).tolist()} "
                              "in an occupied cell")
            robots = fs.robots if len(fs.robots) else None  # none sighted: the payload a single robot sends
            out.append((P.robot_key(P.MEAS, k), P.Meas(r.step, r.t, r.cmd, r.ids, r.ranges, r.bearings, self.run,
                                                        robots)))
            collisions = self.fleet.sims[k].collisions if self.grid is not None else None
            out.append((P.robot_key(P.TRUTH_POSE, k), P.TruthPose(r.step, r.t, r.pose, collisions, self.run)))
        return out

    def status(self) -> str:
        now, steps = time.monotonic(), self.sim.step_count
        t0, s0 = self._rate
        self._rate = (now, steps)
        rate = (steps - s0) / max(now - t0, 1e-9)
        dropped = ", ".join(f"{k} {n}" for k, n in sorted(self.dropped.items()))
        return (f"step {steps} of {self.n} robots ({rate:.0f} steps/s, {rate * self.n:.0f} robot-steps/s), "
                f"robot sightings {sum(self.fleet.sighting_count)}" + (f", commands dropped: {dropped}" if dropped
                                                                       else ""))


def _outputs(o: FleetSimOptions) -> tuple[Port, ...]:
    shared = (Port(P.TRUTH_LANDMARKS), Port(P.GRID))
    return shared + tuple(p for k in range(robot_count(o)) for p in (
        Port(P.robot_key(P.TRUTH_INIT, k)), Port(P.robot_key(P.MEAS, k), cache=o.history),
        Port(P.robot_key(P.TRUTH_POSE, k), cache=o.history)))


NODE = NodeDef(
    command="fleet", summary="run the simulator of a fleet of robots (robot k's keys under robot/<k>/)",
    options=FleetSimOptions,
    # the robots' commands; sim/truth/init: another sim in the namespace; the node tokens: whether it is alive
    inputs=lambda o: tuple(Port(P.robot_key(P.CMD, k)) for k in range(robot_count(o)))
    + (Port(P.TRUTH_INIT), Port(f"{P.NODES}/**")),
    outputs=_outputs, make=FleetSimLogic, name=lambda o: "sim")
