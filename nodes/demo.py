"""``lmsim demo``: the supervisor. Starts an embedded Zenoh router and every node of a launch file.

Live (default): the nodes run until Ctrl-C, with the Rerun viewer when the
launch file has one. ``--headless --steps N --out DIR``: runs N steps as fast as
the pipeline goes, then writes DIR/truth.tum, DIR/<filter>.tum, DIR/summary.json
(and DIR/summary.png) and exits 0. A filter that smooths (graph_slam) sends its smoothed
trajectory on filter/smoothed/<name> after the last step: DIR/<filter>_smoothed.tum and
``smoothed_ate_rmse`` in the summary (``"smoothed": "missing"`` when it did not come within
SMOOTHED_WAIT_S).

Each node is its own OS process; its log lines are prefixed with its name. On
Ctrl-C or SIGTERM every node gets SIGTERM, then SIGKILL, within 5 s.

``--mcap FILE`` records every key of the run to FILE (as ``lmsim record``), subscribed before the
nodes start, so the file holds every step and every filter state from step 0.
"""

from __future__ import annotations

import logging
import os
import shlex
import sys
import tempfile
import threading
import time
from contextlib import nullcontext
from dataclasses import dataclass, replace
from pathlib import Path

from lmsim_zenoh.core import options as O
from lmsim_zenoh.core.config import NOISE_PROFILES
from lmsim_zenoh.launch.headless import RunPlan, plan_run, write_outputs
from lmsim_zenoh.launch.launchfile import NodeSpec, RunRequest, compose, load_run_launch
from lmsim_zenoh.launch.supervisor import Supervisor, lmsim_argv
from lmsim_zenoh.nodes.record import open_writer, subscribe_recording
from lmsim_zenoh.runtime.bus import (
    DEFAULT_PORT,
    Bus,
    BusConfig,
    Shutdown,
    UsageError,
    free_tcp_port,
    is_local_endpoint,
    port_is_free,
    split_endpoint,
)
from lmsim_zenoh.runtime.node import Tool
from lmsim_zenoh.tools.mcap_io import McapWriter
from lmsim_zenoh.tools.scoring import Recorder
from lmsim_zenoh.wire import protocol as P

log = logging.getLogger("lmsim.demo")
STALL_S = 60.0  # headless: fail when no step has progressed for this long
SMOOTHED_WAIT_S = 30.0  # headless: how long the smoothed trajectories may take after the last state
MCAP_TAIL_S = 5.0  # headless: how long the recording's writer may stand still before its last step


@dataclass(frozen=True)
class DemoOptions:
    config: str = O.opt("ekf_demo.toml", "launch file (TOML; looked up as given, then in configs/)",
                        metavar="FILE")
    headless: bool = O.opt(False, "no viewer (unless --rrd); run --steps fast and exit")
    steps: int | None = O.opt(None, "steps to run (headless default 1000)")
    seed: int | None = O.opt(None, "seed passed to the simulator and the command source")
    noise: str | None = O.opt(None, "noise profile of the simulator (overrides the scenario's); with a dataset also "
                              "calibrate (from its ground truth, the dataset node's default)",
                              choices=(*NOISE_PROFILES, "calibrate"))
    dataset: str | None = O.opt(None, "a recorded dataset instead of the simulator: KIND:DIR, e.g. "
                                "mrclam:/data/MRCLAM_Dataset6 (the data drives: no tour or planner)",
                                metavar="KIND:DIR")
    robot: int | None = O.opt(None, "with --dataset: the robot to play (default 1)")
    out: str | None = O.opt(None, "headless: output directory (default out/<config>)", metavar="DIR")
    rrd: str | None = O.opt(None, "record the viewer to FILE.rrd (runs the viewer)", metavar="FILE")
    mcap: str | None = O.opt(None, "record every key of the run to FILE.mcap (as lmsim record)", metavar="FILE")
    scenario: str | None = O.opt(None, "scenario TOML for the simulator, instead of the launch file's (e.g. "
                                 "scenarios/grid.toml)", metavar="FILE")
    goal: O.PAIRS = O.opt((), "goal for the planner (repeatable: goals queue)", metavar="X Y")
    stall_timeout: float = O.opt(STALL_S, "headless: seconds without progress before giving up")
    node_zenoh_config: str | None = O.opt(None, "Zenoh config file for every node (given as --zenoh-config, or "
                                          "LMSIM_ZENOH_CONFIG to exec nodes), e.g. configs/zenoh/driver.json5; "
                                          "default: the embedded router's --zenoh-config", metavar="FILE")

    set_: O.WORDS = O.opt((), "set nodes' options as their launch file would: NODE.OPTION=VALUE ..., NODE a node "
                          "name or a command, VALUE in TOML syntax, e.g. --set filter.association=nearest",
                          metavar="NODE.OPTION=VALUE", flag="--set")

    def check(self) -> None:
        if self.steps is not None and self.steps < 1:
            raise ValueError("--steps must be >= 1")

    def request(self) -> RunRequest:
        return RunRequest(self.config, self.headless, self.steps, self.seed, self.noise, self.scenario, self.goal,
                          self.rrd, self.set_, self.dataset, self.robot)


def _local_listen(listen: tuple[str, ...]) -> str | None:
    """Where this machine's nodes connect when a TCP listen endpoint with a fixed port covers loopback
    (``tcp/0.0.0.0:7447`` -> ``tcp/127.0.0.1:7447``); None when none does."""
    for ep in listen:
        proto, host, port = split_endpoint(ep)
        if proto == "tcp" and port and is_local_endpoint(ep):
            return f"tcp/127.0.0.1:{port}" if host in ("0.0.0.0", "::", "localhost") else ep
    return None


class AliveNodes:
    """The node names with a liveliness token (what ``wait_for`` waits for); fed by the liveliness watch.

    ``names``: the nodes of the run; tokens of any other name (anyone on the bus can declare one) are not
    kept, so the set stays as small as the launch file."""

    def __init__(self, names: frozenset[str] | None = None) -> None:
        self._watch = names
        self._names: set[str] = set()
        self._lock = threading.Lock()

    def on_node(self, key: str, is_alive: bool) -> None:
        name = key.split(P.NODES + "/", 1)[-1].split("/")[0]
        if self._watch is not None and name not in self._watch:
            return
        with self._lock:
            (self._names.add if is_alive else self._names.discard)(name)

    def ready(self, names: tuple[str, ...]) -> bool:
        with self._lock:
            return all(n in self._names for n in names)


def run(o: DemoOptions, bc: BusConfig) -> int:
    if o.node_zenoh_config and not Path(o.node_zenoh_config).is_file():
        raise UsageError(f"--node-zenoh-config: no such file: {o.node_zenoh_config}")
    req = o.request()
    launch = load_run_launch(req)
    out_dir = Path(o.out or Path("out") / launch.path.stem)
    with tempfile.TemporaryDirectory(prefix="lmsim-demo-") as tmp:
        # The journals (the sim's, each planner's) live for this run only: a restarted node resumes them, a
        # new demo starts afresh.
        run_dir = out_dir if o.headless else Path(tmp)
        if o.headless:
            out_dir.mkdir(parents=True, exist_ok=True)
            for old in [out_dir / "sim.journal", *out_dir.glob("planner-*.journal")]:
                old.unlink(missing_ok=True)
        return _run(o, bc, plan_run(req, out_dir, journal=run_dir / "sim.journal", launch=launch))


# What the demo's recorder (tools/scoring.Recorder) keeps per step of a run of known length, allocated up
# front for the whole run: the true pose (float32 with TUM files, headless; else float64) and its arrival
# time, each with a presence byte; per filter a presence byte and, without TUM files, its pose (float64).
STEP_BYTES_TRUTH = {True: 3 * 4 + 1 + 4 + 1, False: 3 * 8 + 1 + 4 + 1}
STEP_BYTES_FILTER = {True: 1, False: 1 + 3 * 8 + 1}
STEP_BUFFER_LIMIT = 4 << 30  # bytes: a longer run is refused at the start (4 GiB: 200 million steps headless)


def check_step_buffers(steps: int | None, filters: int, headless: bool) -> None:
    """UsageError, before anything starts, when the run's per-step buffers would need more than
    STEP_BUFFER_LIMIT (``--steps 10**12`` would end in a MemoryError once the nodes run)."""
    if not steps:
        return
    per_step = STEP_BYTES_TRUTH[headless] + filters * STEP_BYTES_FILTER[headless]
    need = steps * per_step
    if need > STEP_BUFFER_LIMIT:
        raise UsageError(f"--steps {steps} needs about {need / 2**30:,.0f} GiB for the run's per-step buffers "
                         f"({per_step} bytes a step with {filters} filters), over the limit of "
                         f"{STEP_BUFFER_LIMIT / 2**30:.0f} GiB: give at most {STEP_BUFFER_LIMIT // per_step:,} steps")


def _run(o: DemoOptions, bc: BusConfig, plan: RunPlan) -> int:
    launch, steps, out_dir = plan.launch, plan.steps, plan.out_dir
    check_step_buffers(steps, len(plan.filters), o.headless)
    specs = compose(list(plan.specs))  # the processes: a node alone, or the nodes of one `process = NAME`
    endpoint, listen, port = _router_listen(bc)
    router_cfg = replace(bc, listen=listen, mode="router", node_name=bc.node_name or "demo")
    # Headless, the recorder takes the states of the run's own filters only: a name off the wire is never a file.
    rec = Recorder(out_dir if o.headless else None, steps, plan.smoothed if o.headless else (),
                   filters=plan.filters if o.headless else None)
    alive = AliveNodes(frozenset(n for s in plan.specs for n in (s.name, *s.wait_for, *(m.name for m in s.members))))
    # The recording closes after the session: it finishes the file once no callback can write any more.
    with open_writer(o.mcap, bc, metadata={"config": launch.path.name}) if o.mcap else nullcontext() as mcap, \
            Bus(router_cfg, "demo", log) as bus:
        bus.watch_nodes(alive.on_node)
        for port_ in Recorder.INPUTS:
            bus.subscribe(port_.key, rec.on_message, latched=port_.latched, history=port_.history)
        if mcap is not None:  # live: subscribed before the nodes start, so nothing is missed
            subscribe_recording(bus, mcap, ("**",), live=True)
        bus.announce()
        log.info("%s: %s; %d nodes, router on %s%s%s", launch.path.name, launch.description or "no description",
                 len(specs), " ".join(listen), f", {steps} steps" if steps else "",
                 "" if port == DEFAULT_PORT or listen == bc.listen else
                 f" ({DEFAULT_PORT} is busy: give other nodes --connect {endpoint})")
        child_bus, node_cfg = _child_bus(o, bc, endpoint)
        env = {**os.environ, "LMSIM_CONNECT": endpoint, "LMSIM_NAMESPACE": bc.namespace,
               **({"LMSIM_ZENOH_CONFIG": node_cfg} if node_cfg else {})}
        sup = Supervisor(specs, lambda s: _argv_for(s, child_bus), ready=alive.ready, env=env)
        rc = _supervise(sup, rec, o, steps, len(plan.filters))
        if o.headless and rc == 0:
            if mcap is not None:
                _wait_recorded(mcap, rec, steps)
            # The filter states the bus dropped as malformed (a forged name among them) count as ignored too.
            rec.note_ignored("malformed", sum(n for k, n in bus.stats.decode_errors.items()
                                              if k.startswith(tuple(f"{x}/" for x in P.PER_FILTER))))
            _log_written(out_dir, write_outputs(rec, plan, sup.restarts()))
    if mcap is not None and mcap.left_out:
        log.warning("%s: %s", o.mcap, mcap.left_out_status())
    return rc


def _router_listen(bc: BusConfig) -> tuple[str, tuple[str, ...], int | None]:
    """(where this machine's nodes connect, the embedded router's listen endpoints, its port)."""
    # A --listen on every address (tcp/0.0.0.0:7447) or on loopback with a fixed port is where this
    # machine's nodes connect: binding 127.0.0.1 on that port as well would fail ("Address already in use").
    endpoint = _local_listen(bc.listen)
    if endpoint:
        return endpoint, bc.listen, split_endpoint(endpoint)[2]
    # The default router port when it is free, so `lmsim goal`, `echo`, `nodes` and extra filters
    # reach a running demo without flags; otherwise any free port (printed by _run).
    port = DEFAULT_PORT if port_is_free(DEFAULT_PORT) else free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    return endpoint, (endpoint, *bc.listen), port


def _child_bus(o: DemoOptions, bc: BusConfig, endpoint: str) -> tuple[list[str], str | None]:
    """The Zenoh flags of every lmsim child, and the Zenoh config file they get (if any)."""
    child_bus = ["--connect", endpoint, "--log-level", logging.getLevelName(log.getEffectiveLevel()).lower()]
    if bc.namespace:
        child_bus += ["--namespace", bc.namespace]
    # Every child gets a Zenoh config: --node-zenoh-config (its credentials, TLS), else the router's own
    # --zenoh-config, then as a client of the embedded router (a router file's mode and listen
    # endpoints never apply to a node).
    cfg_file = o.node_zenoh_config or bc.zenoh_config
    node_cfg = str(Path(cfg_file).resolve()) if cfg_file else None
    if node_cfg:
        child_bus += ["--zenoh-config", node_cfg] + ([] if o.node_zenoh_config else ["--mode", "client"])
    return child_bus, node_cfg


def _argv_for(s: NodeSpec, child_bus: list[str]) -> list[str]:
    """A process's command line: its exec, or `lmsim <command>` with its options (to_argv) and the Zenoh flags."""
    if s.exec:
        return list(s.exec)
    if s.members:  # a composed process: one command line per node
        return lmsim_argv("compose", *(shlex.join([m.command, *O.to_argv(m.options), "--node-name", m.name])
                                       for m in s.members), *child_bus, "--node-name", s.name)
    return lmsim_argv(s.command, *O.to_argv(s.options), *child_bus, "--node-name", s.name)


def _wait_recorded(mcap: McapWriter, rec: Recorder, steps: int) -> None:
    """The recording's own subscriptions trail the summary's (its writer turns every payload into JSON;
    after a restart in a long --fast run, the replayed steps put it seconds behind): wait for its last
    step of the truth and of every filter the summary has, for as long as the writer makes progress."""
    keys = [P.MEAS, P.TRUTH_POSE] + [f"{P.FILTER_STATE}/{n}" for n in rec.progress()[1]]
    written, since = -1, time.monotonic()
    while time.monotonic() - since < MCAP_TAIL_S:
        if all(mcap.top_step.get(k, -1) >= steps for k in keys):
            return
        if (n := mcap.written()) != written:  # still writing: the deadline counts from its last payload
            written, since = n, time.monotonic()
        time.sleep(0.02)
    log.warning("the recording misses the last steps of %s (its writer stopped %.0f s ago)",
                ", ".join(k for k in keys if mcap.top_step.get(k, -1) < steps), MCAP_TAIL_S)


def _log_written(out_dir: Path, summary: dict) -> None:
    log.info("wrote %s: %.0f steps/s, %s", out_dir, summary["steps_per_s"] or 0,
             ", ".join(f"{n} ate_rmse={m['ate_rmse']:.3f} m" + (f" (smoothed {m['smoothed_ate_rmse']:.3f} m)" if
                                                                   m.get("smoothed_ate_rmse") is not None else "")
                       for n, m in summary["filters"].items() if m.get("ate_rmse") is not None))


def _supervise(sup: Supervisor, rec: Recorder, o: DemoOptions, steps: int | None, expected_filters: int) -> int:
    """Poll the supervisor until the run ends: headless when every step is in, live on Ctrl-C."""
    rc = 0
    tty = sys.stderr.isatty()
    watch = _HeadlessWatch(rec, steps, expected_filters, o.stall_timeout, tty, last_progress=time.monotonic())
    told_done: set[str] = set()
    try:
        while True:
            fatal = sup.poll()
            if fatal:
                log.error("%s; stopping", fatal)
                return 1
            now = time.monotonic()
            top, fs = rec.progress()
            if not o.headless:
                _say_tour_ended(sup, top, told_done)
            if top != watch.last_top:
                watch.last_top, watch.last_progress = top, now
            if o.headless and (end := watch.poll(now, top, fs)) is not None:
                return end
            time.sleep(0.02)
    except (KeyboardInterrupt, Shutdown):
        log.info("stopping all nodes")
    finally:
        sup.stop()
    return rc


@dataclass
class _HeadlessWatch:
    """A headless run's end as :func:`_supervise` watches for it: every step in (then the smoothed trajectories,
    for up to SMOOTHED_WAIT_S), or no progress for ``stall_timeout``; and its progress line meanwhile."""

    rec: Recorder
    steps: int | None
    expected_filters: int
    stall_timeout: float
    tty: bool
    last_progress: float
    last_top: int = -1
    last_line: float = 0.0
    done_at: float | None = None  # when every state was in (then the smoothed trajectories may follow)

    def poll(self, now: float, top: int, fs: dict[str, int]) -> int | None:
        """The run's exit status once it is over, else None."""
        rec, steps = self.rec, self.steps
        if rec.complete(steps, self.expected_filters):
            if self.done_at is None:
                _progress_line(top, steps, fs, rec.rate(steps)[2], self.tty, final=True)
                self.done_at = now
            missing = rec.smoothed_missing()
            if not missing:
                return 0
            if now - self.done_at > SMOOTHED_WAIT_S:
                log.warning("no smoothed trajectory from %s within %.0f s of the last state: the summary "
                            "says missing", ", ".join(missing), SMOOTHED_WAIT_S)
                return 0
            return None
        if now - self.last_progress > self.stall_timeout:
            log.error("no progress for %.0f s (truth at step %d, filters %s); giving up", self.stall_timeout, top, fs)
            return 1
        if now - self.last_line >= (0.5 if self.tty else 2.0):
            _progress_line(top, steps, fs, rec.rate(steps)[2], self.tty)
            self.last_line = now
        return None


def _say_tour_ended(sup: Supervisor, top: int, told: set[str]) -> None:
    """Live: a command source that finished (the landmark tour's --steps, a planner's) leaves the vehicle standing
    while the other nodes idle; say so once, with what to do."""
    for p in sup.procs:
        if p.exited_ok and p.spec.command in ("trajectory", "planner") and p.spec.name not in told:
            told.add(p.spec.name)
            log.info("the %s has ended at step %d: the vehicle stands still and the other nodes idle; Ctrl-C stops "
                     "the demo (lmsim demo --steps N runs a longer one)",
                     "tour" if p.spec.command == "trajectory" else "planner's run", top)


def _progress_line(top: int, steps: int, fs: dict[str, int], rate: float | None, tty: bool,
                   final: bool = False) -> None:
    """``rate``: the recorder's (first to latest true pose, start-up excluded), as summary.json's steps_per_s."""
    filt = " ".join(f"{n}={s}" for n, s in sorted(fs.items()))
    line = f"step {top}/{steps}  {filt}  " + (f"{rate:.0f} steps/s" if rate is not None else "starting")
    sys.stderr.write(("\r" + line + ("\n" if final else "")) if tty else line + "\n")
    sys.stderr.flush()



TOOL = Tool("demo", "launch a set of nodes from a launch file (the supervisor)", DemoOptions, run,
            stop_deadline=8.0)  # after a stop signal: the supervisor's own stop of its nodes takes up to 5 s
