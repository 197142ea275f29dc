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
import math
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
from lmsim_zenoh.launch.headless import RunPlan, goals_end, plan_run, write_outputs
from lmsim_zenoh.launch.launchfile import NodeSpec, RunRequest, compose, load_run_launch
from lmsim_zenoh.launch.supervisor import Supervisor, lmsim_argv
from lmsim_zenoh.nodes.record import RecordingGaps, open_writer, subscribe_recording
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
from lmsim_zenoh.runtime.catchup import CatchUp
from lmsim_zenoh.runtime.node import Tool
from lmsim_zenoh.runtime.runfile import DemoRun, advertised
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
    hide_ids: bool | None = O.opt(None, "the sim sends ids = -1 (filters associate detections themselves), as "
                                  "lmsim sim --hide-ids; default: the scenario's")
    foxglove: bool = O.opt(False, "--mcap: also write channels in Foxglove's schemas (as lmsim record --foxglove)")
    scenario: str | None = O.opt(None, "scenario TOML for the simulator, instead of the launch file's (e.g. "
                                 "scenarios/grid.toml)", metavar="FILE")
    goal: O.PAIRS = O.opt((), "goal for the planner (repeatable: goals queue); checked on the sim's map before "
                          "the run starts", metavar="X Y")
    after_goals: str = O.opt("stop", "headless, once the planner reached its last --goal: stop the run there, or "
                             "run on to --steps (summary.json gives the steps after it apart, as after_goals)",
                             choices=("stop", "run"))
    stall_timeout: float = O.opt(STALL_S, "headless: seconds without progress (no new step, live or from a "
                                 "history) before giving up")
    best_effort: bool = O.opt(False, "headless: exit 0 even when steps are missing from the outputs (what no "
                              "history had; summary.json's missing_steps); default: exit status 3")
    node_zenoh_config: str | None = O.opt(None, "Zenoh config file for every node (given as --zenoh-config, or "
                                          "LMSIM_ZENOH_CONFIG to exec nodes), e.g. configs/zenoh/driver.json5; "
                                          "{process} in it is each process's name, so each gets its own user, e.g. "
                                          "configs/zenoh/roles/{process}.json5; default: the embedded router's "
                                          "--zenoh-config", metavar="FILE")

    set_: O.WORDS = O.opt((), "set nodes' options as their launch file would: NODE.OPTION=VALUE ..., NODE a node "
                          "name or a command, VALUE in TOML syntax, e.g. --set filter.association=nearest",
                          metavar="NODE.OPTION=VALUE", flag="--set")

    def check(self) -> None:
        if self.steps is not None and self.steps < 1:
            raise ValueError("--steps must be >= 1")
        if self.foxglove and not self.mcap:
            raise ValueError("--foxglove writes into the --mcap FILE recording: give --mcap too")

    def request(self) -> RunRequest:
        return RunRequest(self.config, self.headless, self.steps, self.seed, self.noise, self.scenario, self.goal,
                          self.rrd, self.set_, self.dataset, self.robot, after_goals=self.after_goals,
                          hide_ids=self.hide_ids)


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
# front for the whole run: the true pose (float32 with TUM files, headless; else float64) with a presence
# byte; per filter a presence byte and, without TUM files, its pose (float64).
STEP_BYTES_TRUTH = {True: 3 * 4 + 1, False: 3 * 8 + 1}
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
    node_cfgs = node_zenoh_configs(o.node_zenoh_config, [s.name for s in specs])
    endpoint, listen, port = _router_listen(bc)
    router_cfg = replace(bc, listen=listen, mode="router", node_name=bc.node_name or "demo")
    # Headless, the recorder takes the states of the run's own filters only: a name off the wire is never a file.
    rec = Recorder(out_dir if o.headless else None, steps, plan.smoothed if o.headless else (),
                   filters=plan.filters if o.headless else None, goals=plan.goals if o.headless else 0)
    alive = AliveNodes(frozenset(n for s in plan.specs for n in (s.name, *s.wait_for, *(m.name for m in s.members))))
    # The recording closes after the session: it finishes the file once no callback can write any more.
    with open_writer(o.mcap, bc, metadata={"config": launch.path.name}, foxglove=o.foxglove) if o.mcap \
            else nullcontext() as mcap, \
            Bus(router_cfg, "demo", log) as bus, \
            advertised(DemoRun(os.getpid(), endpoint, bc.namespace, launch.path.name, time.time())):
        # (the run file: tools given no --connect find this demo's router, on whatever port it got)
        bus.watch_nodes(alive.on_node)
        for port_ in Recorder.INPUTS:
            bus.subscribe(port_.key, rec.on_message, latched=port_.latched, history=port_.history)
        # Whatever the live subscriptions miss (a link closed under load, a cut) is fetched from the histories.
        catch = CatchUp(bus, rec.lacking, rec.on_fetched, run=lambda: rec.init.run if rec.init else None,
                        log=log).start() if o.headless else None
        gaps = mcatch = None
        if mcap is not None:  # live: subscribed before the nodes start; what they miss is fetched as lmsim record does
            subscribe_recording(bus, mcap, ("**",), live=True)
            gaps = RecordingGaps(mcap, lambda k: True, bus, run=lambda: rec.init.run if rec.init else None)
            mcatch = CatchUp(bus, gaps.lacking, gaps.deliver, run=lambda: rec.init.run if rec.init else None,
                             log=log).start()
        bus.announce()
        log.info("%s: %s; %d nodes, router on %s%s%s", launch.path.name, launch.description or "no description",
                 len(specs), " ".join(listen), f", {steps} steps" if steps else "",
                 "" if port == DEFAULT_PORT or listen == bc.listen else
                 f" ({DEFAULT_PORT} is busy: give other nodes --connect {endpoint})")
        child_bus = _child_bus(bc, endpoint)
        cfg_of = {s.name: node_cfgs.get(s.name) or (str(Path(bc.zenoh_config).resolve()) if bc.zenoh_config else None)
                  for s in specs}
        # Without --node-zenoh-config a child gets the router's own file, then as a client of the embedded
        # router (a router file's mode and listen endpoints never apply to a node).
        cfg_flags = {n: ["--zenoh-config", c] + ([] if o.node_zenoh_config else ["--mode", "client"]) if c else []
                     for n, c in cfg_of.items()}
        env = {**os.environ, "LMSIM_CONNECT": endpoint, "LMSIM_NAMESPACE": bc.namespace}

        def env_for(s: NodeSpec) -> dict[str, str]:
            return {**env, **({"LMSIM_ZENOH_CONFIG": cfg_of[s.name]} if cfg_of[s.name] else {})}

        sup = Supervisor(specs, lambda s: _argv_for(s, child_bus + cfg_flags[s.name]), ready=alive.ready, env=env_for)
        try:
            rc, stopped = _supervise(sup, rec, o, plan, catch, alive)
        finally:
            if catch is not None:
                catch.stop()
        if o.headless and rc == 0:
            plan = replace(plan, steps=goals_end(rec, plan) or steps)  # a run that ended at its last goal
            steps = plan.steps
            if mcap is not None:
                _wait_recorded(mcap, rec, steps, gaps)
        if mcatch is not None:
            mcatch.stop()
        if o.headless and rc == 0:
            # The filter states the bus dropped as malformed (a forged name among them) count as ignored too.
            rec.note_ignored("malformed", sum(n for k, n in bus.stats.decode_errors.items()
                                              if k.startswith(tuple(f"{x}/" for x in P.PER_FILTER))))
            summary = write_outputs(rec, plan, sup.restarts())
            _log_written(out_dir, summary)
            # Stopped by a signal, the outputs end where the run was stopped (states in flight then are not
            # missing data): the completeness verdict is for runs that ended by themselves.
            rc = 0 if stopped else _completeness(summary, catch, o.best_effort)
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


def _child_bus(bc: BusConfig, endpoint: str) -> list[str]:
    """The Zenoh flags every lmsim child gets (its config file comes on top: node_zenoh_configs)."""
    child_bus = ["--connect", endpoint, "--log-level", logging.getLevelName(log.getEffectiveLevel()).lower()]
    if bc.namespace:
        child_bus += ["--namespace", bc.namespace]
    return child_bus


def node_zenoh_configs(template: str | None, processes: list[str]) -> dict[str, str]:
    """Each process's --node-zenoh-config file, resolved: one file for all, or one per process where the
    template says ``{process}`` (a user per process: configs/zenoh/roles/{process}.json5). UsageError
    naming the missing files, before anything starts."""
    if not template:
        return {}
    per = "{process}" in template
    files = {p: Path(template.replace("{process}", p) if per else template) for p in processes}
    if missing := sorted({str(f) for f in files.values() if not f.is_file()}):
        raise UsageError(f"--node-zenoh-config: no such file: {', '.join(missing)}"
                         + (f" (one per process of the launch file: {', '.join(processes)})" if per else ""))
    return {p: str(f.resolve()) for p, f in files.items()}


def _argv_for(s: NodeSpec, child_bus: list[str]) -> list[str]:
    """A process's command line: its exec, or `lmsim <command>` with its options (to_argv) and the Zenoh flags."""
    if s.exec:
        return list(s.exec)
    if s.members:  # a composed process: one command line per node
        return lmsim_argv("compose", *(shlex.join([m.command, *O.to_argv(m.options), "--node-name", m.name])
                                       for m in s.members), *child_bus, "--node-name", s.name)
    return lmsim_argv(s.command, *O.to_argv(s.options), *child_bus, "--node-name", s.name)


def _wait_recorded(mcap: McapWriter, rec: Recorder, steps: int, gaps: RecordingGaps | None = None) -> None:
    """The recording's own subscriptions trail the summary's (its writer turns every payload into JSON;
    after a restart in a long --fast run, the replayed steps put it seconds behind): wait for its last
    step of the truth and of every filter the summary has, and for the steps it is catching up (``gaps``),
    for as long as the writer makes progress."""
    keys = [P.MEAS, P.TRUTH_POSE] + [f"{P.FILTER_STATE}/{n}" for n in rec.progress()[1]]
    written, since = -1, time.monotonic()
    while time.monotonic() - since < MCAP_TAIL_S:
        lacking = gaps is not None and gaps.lacking(math.inf, probe=False)  # the catch-up thread probes
        if all(mcap.top_step.get(k, -1) >= steps for k in keys) and not lacking:
            return
        if (n := mcap.written()) != written:  # still writing: the deadline counts from its last payload
            written, since = n, time.monotonic()
        time.sleep(0.02)
    log.warning("the recording misses the last steps of %s (its writer stopped %.0f s ago)",
                ", ".join(k for k in keys if mcap.top_step.get(k, -1) < steps), MCAP_TAIL_S)


INCOMPLETE = 3  # headless: exit status of a run whose outputs miss steps (unless --best-effort)


def _completeness(summary: dict, catch: CatchUp | None, best_effort: bool) -> int:
    """The exit status of a finished headless run: 0 when every step of truth and of every filter is in the
    outputs, else INCOMPLETE (0 with ``best_effort``), with one line saying what is missing and why."""
    short = {n: m["missing_steps"] for n, m in summary["filters"].items() if m.get("missing_steps")}
    smoothed = [n for n, m in summary["filters"].items() if m.get("smoothed") == "missing"]
    if not short and not smoothed:
        return 0
    gone = catch.unavailable() if catch is not None else {}
    dead = catch.gone(time.monotonic()) if catch is not None else []  # unreachable for GONE_S: not asked to the end
    what = ", ".join([*(f"{n} misses {k} step(s)" for n, k in sorted(short.items())),
                      *(f"no smoothed trajectory from {n}" for n in smoothed)])
    (log.warning if best_effort else log.error)(
        "incomplete outputs: %s (summary.json's missing_steps; no history had them%s%s)%s", what,
        f": {', '.join(f'{k} {v}' for k, v in sorted(gone.items()))}" if gone else "",
        f"; the history of {', '.join(dead)} is gone (unreachable)" if dead else "",
        "" if best_effort else f"; exit status {INCOMPLETE} (--best-effort: 0)")
    return 0 if best_effort else INCOMPLETE


def _log_written(out_dir: Path, summary: dict) -> None:
    log.info("wrote %s: %.0f steps/s, %s", out_dir, summary["steps_per_s"] or 0,
             ", ".join(f"{n} ate_rmse={m['ate_rmse']:.3f} m" + (f" (smoothed {m['smoothed_ate_rmse']:.3f} m)" if
                                                                   m.get("smoothed_ate_rmse") is not None else "")
                       for n, m in summary["filters"].items() if m.get("ate_rmse") is not None))


def _supervise(sup: Supervisor, rec: Recorder, o: DemoOptions, plan: RunPlan, catch: CatchUp | None = None,
               alive: AliveNodes | None = None) -> tuple[int, bool]:
    """Poll the supervisor until the run ends: headless when every step is in (or the step of the last goal,
    with --after-goals stop), live on Ctrl-C."""
    rc = 0
    tty = sys.stderr.isatty()
    watch = _HeadlessWatch(rec, plan.steps, len(plan.filters), o.stall_timeout, tty, last_progress=time.monotonic(),
                           plan=plan, catch=catch, alive=alive, names=tuple(p.spec.name for p in sup.procs))
    told_done: set[str] = set()
    try:
        while True:
            fatal = sup.poll()
            if fatal:
                log.error("%s; stopping", fatal)
                return 1, False
            now = time.monotonic()
            top, fs = rec.progress()
            if not o.headless:
                _say_tour_ended(sup, top, told_done)
            got = rec.received() + (catch.fetched() if catch is not None else 0)
            if got != watch.last_got:  # a step came, live or from a history: slow, not stalled
                watch.last_top, watch.last_got, watch.last_progress = top, got, now
            if o.headless and (end := watch.poll(now, top, fs)) is not None:
                return end, False
            time.sleep(0.02)
    except (KeyboardInterrupt, Shutdown):
        log.info("stopping all nodes")
    finally:
        sup.stop()
    return rc, True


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
    last_got: int = -1
    last_line: float = 0.0
    done_at: float | None = None  # when every state was in (then the smoothed trajectories may follow)
    plan: RunPlan | None = None
    catch: CatchUp | None = None
    alive: AliveNodes | None = None
    names: tuple[str, ...] = ()  # the run's processes (for the stall verdict)

    def _all_in(self, now: float, steps: int) -> bool:
        """Every step of truth and of each filter is in, or (caught up) truly cannot be had."""
        rec, c = self.rec, self.catch
        if c is None:
            return rec.complete(steps, self.expected_filters)
        top, fs = rec.progress()
        there = top >= steps and len(fs) >= self.expected_filters
        # (the smoothed trajectories have their own wait, SMOOTHED_WAIT_S, below; the catch-up asks for them too)
        settled = c.settled(now, lambda key: not key.startswith(P.FILTER_SMOOTHED))
        return there and settled and (rec.complete(steps, self.expected_filters) or rec.quiet(now))

    def poll(self, now: float, top: int, fs: dict[str, int]) -> int | None:
        """The run's exit status once it is over, else None."""
        rec, steps = self.rec, self.steps
        if self.plan is not None and (end := goals_end(rec, self.plan)) is not None:
            steps = end
        if self._all_in(now, steps):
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
            log.error("no progress for %.0f s (truth at step %d, filters %s%s); %s; giving up", self.stall_timeout,
                      top, fs, f", {self.catch.status()}" if self.catch and self.catch.status() else "",
                      self._verdict())
            return 1
        if now - self.last_line >= (0.5 if self.tty else 2.0):
            _progress_line(top, steps, fs, rec.rate(steps)[2], self.tty,
                           catching=self.catch.status() if self.catch is not None else "")
            self.last_line = now
        return None

    def _verdict(self) -> str:
        """Which nodes are gone (no liveliness token) and which are alive yet made no progress (wedged)."""
        if self.alive is None or not self.names:
            return "no node named"
        gone = [n for n in self.names if not self.alive.ready((n,))]
        live = [n for n in self.names if n not in gone]
        return "; ".join([*([f"gone (no liveliness): {', '.join(gone)}"] if gone else []),
                          *([f"alive but not progressing (wedged): {', '.join(live)}"] if live else [])])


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
                   final: bool = False, catching: str = "") -> None:
    """``rate``: the recorder's (first to latest true pose, start-up excluded), as summary.json's steps_per_s."""
    filt = " ".join(f"{n}={s}" for n, s in sorted(fs.items()))
    line = f"step {top}/{steps}  {filt}  " + (f"{rate:.0f} steps/s" if rate is not None else "starting") + \
        (f"  {catching}" if catching else "")
    sys.stderr.write(("\r" + line + ("\n" if final else "")) if tty else line + "\n")
    sys.stderr.flush()



TOOL = Tool("demo", "launch a set of nodes from a launch file (the supervisor)", DemoOptions, run,
            stop_deadline=8.0)  # after a stop signal: the supervisor's own stop of its nodes takes up to 5 s
