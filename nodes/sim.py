"""``lmsim sim``: the simulator. One noisy step per ``sim/cmd``; publishes truth and measurements."""

from __future__ import annotations

import os
import secrets
import time
from collections import Counter
from dataclasses import dataclass, replace

from lmsim_zenoh.core.config import NOISE_PROFILES, ConfigError, SimConfig, load_sim_config
from lmsim_zenoh.core.options import opt
from lmsim_zenoh.core.simulator import Simulator
from lmsim_zenoh.planning.occupancy import OccupancyGrid
from lmsim_zenoh.runtime.journal import Journal, config_digest
from lmsim_zenoh.runtime.node import LogicBase, NodeDef, Out, Port, host_chunk
from lmsim_zenoh.wire import protocol as P


@dataclass(frozen=True)
class SimOptions:
    scenario: str = opt("scenarios/default.toml", "scenario TOML (world, vehicle, sensor, noise, run)",
                        metavar="FILE", run="scenario")
    seed: int | None = opt(None, "seed of the world and all noise (default: the scenario's)", run="seed")
    noise: str | None = opt(None, "noise profile (overrides the scenario)", choices=tuple(NOISE_PROFILES),
                            run="noise")
    hide_ids: bool | None = opt(None, "send ids = -1 in sim/meas: filters must associate detections themselves",
                                run="hide_ids")
    landmarks: str | None = opt(None, "landmark file (id,x,y) instead of the scenario's world", metavar="CSV")
    map: str | None = opt(None, "occupancy map image (PNG/JPG) published on sim/grid (overrides the scenario's "
                          "occ_map)", metavar="IMAGE")
    journal: str | None = opt(None, "record the executed commands in FILE; a sim started on an existing journal "
                              "replays it and continues the same run (what `lmsim demo` does on a restart)",
                              metavar="FILE", run="journal")
    history: int = opt(P.DEFAULT_HISTORY, "steps of sim/meas and sim/truth/pose kept for late or restarted filters")

    def check(self) -> None:
        if self.history < 1:
            raise ValueError("--history must be >= 1")


def sim_config(o: SimOptions) -> SimConfig:
    """The scenario with the command line's overrides."""
    cfg = load_sim_config(o.scenario, noise=o.noise, seed=o.seed, hide_ids=o.hide_ids)
    if o.landmarks:
        cfg = replace(cfg, world=replace(cfg.world, kind="csv", csv=o.landmarks))
    if o.map:
        cfg = replace(cfg, world=replace(cfg.world, occ_map=o.map))
    return cfg


def load_grid(cfg: SimConfig) -> OccupancyGrid | None:
    if not cfg.world.occ_map:
        return None
    w = cfg.world
    try:
        return OccupancyGrid.from_image(w.occ_map, bound=w.bound, size=w.occ_map_size, threshold=w.occ_threshold,
                                        balloon=w.occ_map_balloon_amt)
    except (OSError, ValueError) as e:
        raise ConfigError(f"occupancy map {w.occ_map}: {e}") from None


CMD_WINDOW = 64  # commands held while an earlier step's command is still on its way
MAX_TOKENS = 256  # node tokens kept (anyone may declare them)


class SimLogic(LogicBase):
    """Owns the :class:`~lmsim_zenoh.core.simulator.Simulator`: one step per command, in order.

    A command with a step number is executed only as the next step: up to ``CMD_WINDOW`` early ones
    wait, stale ones (already executed: a command source re-sending after a fault) are dropped
    quietly, commands for another run or far ahead are dropped with a warning. With a journal, a
    sim that restarts replays the executed commands (publishing their steps again, so its history
    covers the whole run) and continues where the run was.
    """

    def __init__(self, o: SimOptions) -> None:
        cfg = sim_config(o)
        self.grid = grid = load_grid(cfg)
        try:
            self.sim = Simulator(cfg, occupied=(lambda x, y: grid.is_occupied(x, y, inflated=False)) if grid else None)
        except (OSError, UnicodeDecodeError, ValueError) as e:  # a bad landmark file or an impossible world
            raise ConfigError(f"world: {e}") from None
        self.cfg = cfg
        self.run = secrets.token_hex(8)
        self.journal = Journal(o.journal, config_digest(cfg), self.run) if o.journal else None
        if self.journal is not None:
            self.run = self.journal.run
        self.held: dict[int, P.Cmd] = {}
        self.started = time.time()  # announced in sim/truth/init: of two sims in a namespace the later gives way
        # Node tokens alive, (name, host, pid): another sim must also be alive under this sim's own name before
        # this one gives way to its sim/truth/init (one message alone, forged on an open bus, must not stop it).
        self.tokens: set[tuple[str, str, str]] = set()
        self.other_init: P.TruthInit | None = None  # another run's init, not yet corroborated
        self.dropped: Counter[str] = Counter()
        self._rate = (time.monotonic(), 0)

    def start(self, ctx, now: float) -> list[Out]:
        super().start(ctx, now)
        cfg, sim, n = self.cfg, self.sim, self.cfg.noise
        ctx.log.info("world: %d landmarks (%s), seed %d, noise sigma fwd=%g ang=%g range=%g bearing=%g%s",
                     len(sim.landmarks), cfg.world.kind, cfg.seed, n.sigma_fwd, n.sigma_ang, n.sigma_range,
                     n.sigma_bearing, f", grid {self.grid.rows}x{self.grid.cols}" if self.grid else "")
        init = P.TruthInit(sim.pose.copy(), cfg.dt, noise=n, constraints=cfg.constraints, sensor=cfg.sensor,
                           hide_ids=cfg.hide_ids, bound=cfg.world.bound, run=self.run, started=self.started)
        out: list[Out] = [(P.TRUTH_INIT, init), (P.TRUTH_LANDMARKS, P.TruthLandmarks(sim.landmarks.ids,
                                                                                      sim.landmarks.xy, self.run))]
        if self.grid is not None:
            out.append((P.GRID, replace(self.grid.to_msg(), run=self.run)))
        if self.journal is not None and len(self.journal):
            ctx.log.info("resuming run %s from %s: replaying %d steps", self.run, self.journal.path,
                         len(self.journal))
            for fwd, ang in self.journal.commands:
                out += self._step(fwd, ang, record=False)
        return out

    def handle(self, key: str, cmd: P.Cmd, now: float) -> list[Out]:
        if key == P.TRUTH_INIT:
            return self._other_sim(cmd, now)
        if key.startswith(P.NODES + "/"):
            self._on_token(key, bool(cmd))
            return self._other_sim(self.other_init, now) if self.other_init is not None else []
        count = self.sim.step_count
        if cmd.run is not None and cmd.run != self.run:
            return self._drop("other-run", f"dropped sim/cmd for run {cmd.run}: this is run {self.run}")
        if cmd.step is None:
            return self._step(cmd.fwd, cmd.ang)
        if cmd.step <= count:
            self.dropped["stale"] += 1  # a re-sent command already executed: normal after a fault
            return []
        if cmd.step > count + CMD_WINDOW:
            return self._drop("far-ahead", f"dropped sim/cmd for step {cmd.step}: at step {count} (window "
                              f"{CMD_WINDOW})")
        self.held[cmd.step] = cmd
        out: list[Out] = []
        while (nxt := self.held.pop(self.sim.step_count + 1, None)) is not None:
            out += self._step(nxt.fwd, nxt.ang)
        return out

    def _other_sim(self, init: P.TruthInit, now: float) -> list[Out]:
        """Another sim's sim/truth/init (or this one's own, ignored): one namespace holds one run. The sim
        started later (``started``; one that does not say is taken as earlier unless this one has stepped)
        exits with status 2 and one line; the other says so once and goes on, as every node keeps following
        its first run."""
        if init.run == self.run or init.run is None:
            return []
        if not self._another_sim_alive():
            if self.other_init is None:
                self.ctx.warn("uncorroborated-init", f"sim/truth/init of another run ({P.printable(init.run)}) but no "
                              "other simulator of this name is alive: not believed yet (forged?)")
            self.other_init = init  # decided when a token comes
            return []
        self.other_init = None
        later = (self.started, self.run) > (init.started, init.run) if init.started is not None else \
            self.sim.step_count == 0
        if later:
            self.ctx.log.error("another simulator (run %s) is already running in this namespace: not starting a "
                               "second run here (stop it, or give this one another --namespace)",
                               P.printable(init.run))
            self.finished, self.exit_code = True, 2
        else:
            self.ctx.warn("second-sim", f"a second simulator (run {P.printable(init.run)}) appeared in this "
                          f"namespace; this one goes on with run {self.run} and every node follows its first run")
        return []

    def _on_token(self, key: str, alive: bool) -> None:
        parts = key.split(P.NODES + "/", 1)[-1].split("/")
        if len(parts) >= 3:
            (self.tokens.add if alive else self.tokens.discard)((parts[0], parts[1], parts[2]))
        if len(self.tokens) > MAX_TOKENS:  # anyone may declare tokens: keep this process's and a bounded rest
            me = str(os.getpid())
            self.tokens = {t for t in self.tokens if t[2] == me} | set(sorted(self.tokens)[:MAX_TOKENS // 2])

    def _another_sim_alive(self) -> bool:
        """A node token under one of this process's node names (its own tokens: this host and pid) from
        another process: a second simulator, as its launch file names it."""
        me = (host_chunk(), str(os.getpid()))
        mine = {n for n, h, p in self.tokens if (h, p) == me}
        return any(n in mine and (h, p) != me for n, h, p in self.tokens)

    def _drop(self, why: str, msg: str) -> list[Out]:
        self.dropped[why] += 1
        self.ctx.warn(why, msg)
        return []

    def _step(self, fwd: float, ang: float, record: bool = True) -> list[Out]:
        sim = self.sim
        r = sim.step(fwd, ang)
        if record and self.journal is not None:
            self.journal.append(*r.cmd)  # before publishing: a step seen by anyone is in the journal
        if r.collided and record:
            self.ctx.warn("collision", f"step {r.step}: true pose {r.pose[:2].round(2).tolist()} in an occupied cell")
        # The measurement first: the filters wait for it (a mapping filter pairs the pose by step).
        return [(P.MEAS, P.Meas(r.step, r.t, r.cmd, r.ids, r.ranges, r.bearings, self.run)),
                (P.TRUTH_POSE, P.TruthPose(r.step, r.t, r.pose, sim.collisions if self.grid is not None else None,
                                           self.run))]

    def close(self) -> None:
        if self.journal is not None:
            self.journal.close()

    def status(self) -> str:
        now, steps = time.monotonic(), self.sim.step_count
        t0, s0 = self._rate
        self._rate = (now, steps)
        dropped = ", ".join(f"{k} {n}" for k, n in sorted(self.dropped.items()))
        return (f"step {steps} ({(steps - s0) / max(now - t0, 1e-9):.0f} steps/s), collisions {self.sim.collisions}"
                + (f", commands dropped: {dropped}" if dropped else ""))


NODE = NodeDef(
    command="sim", summary="run the simulator", options=SimOptions,
    # sim/truth/init: another sim in the namespace; the node tokens: whether it is alive
    inputs=lambda o: (Port(P.CMD), Port(P.TRUTH_INIT), Port(f"{P.NODES}/**")),
    outputs=lambda o: (Port(P.TRUTH_INIT), Port(P.TRUTH_LANDMARKS), Port(P.GRID), Port(P.MEAS, cache=o.history),
                       Port(P.TRUTH_POSE, cache=o.history)),
    make=SimLogic)
