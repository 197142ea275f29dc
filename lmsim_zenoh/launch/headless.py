"""One run of a launch file, whatever wires its nodes: the plan (which nodes it starts, by ``when``, with
the options :mod:`lmsim_zenoh.launch.launchfile` gives them: ``--set`` overrides applied, the run-wide
values filled in), the filters it waits for, and the files a headless run writes (truth.tum,
<filter>.tum, summary.json, summary.png).

``lmsim demo`` runs a plan's nodes as processes on Zenoh; :func:`run_inproc` runs the very same node
logics (each node's ``NodeDef.make``) by direct calls in one process (:class:`~lmsim_zenoh.runtime.node.LocalBus`),
fed to the same :class:`~lmsim_zenoh.tools.scoring.Recorder` and written by the same :func:`write_outputs`,
so both write the same files. No Zenoh here.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from lmsim_zenoh.core import options as O
from lmsim_zenoh.core.config import ConfigError, load_sim_config
from lmsim_zenoh.core.geometry import WORLD_BOUND
from lmsim_zenoh.core.motion import Constraints
from lmsim_zenoh.core.mrclam import load_mrclam
from lmsim_zenoh.launch.launchfile import (
    LaunchSpec,
    NodeSpec,
    RunRequest,
    compose,
    load_run_launch,
    node_options,
    run_values,
)
from lmsim_zenoh.planning.goal_planner import Planner
from lmsim_zenoh.planning.occupancy import OccupancyGrid
from lmsim_zenoh.runtime.node import LocalBus, NodeDef
from lmsim_zenoh.runtime.registry import definition
from lmsim_zenoh.tools.scoring import RESERVED, Recorder, output_path, reserved_name
from lmsim_zenoh.wire import protocol as P

log = logging.getLogger("lmsim.headless")
INPROC_IDLE_ROUNDS = 20_000  # in-process: rounds without a message (200 s of the LocalBus clock) = stalled


class RunError(Exception):
    """A run that could not complete (a node failed, the pipeline stalled); ``str(e)`` says why."""


@dataclass(frozen=True)
class RunPlan:
    launch: LaunchSpec
    steps: int | None
    seed: int | None  # what the summary records (the scenario's when none is given)
    specs: tuple[NodeSpec, ...]
    out_dir: Path
    filters: tuple[str, ...] = field(default=())  # the filter/state/<name> keys the run waits for
    smoothed: tuple[str, ...] = field(default=())  # the filter/smoothed/<name> trajectories that follow the last step
    goals: int = 0  # headless: the goals its planner is given (the run ends at the last one with after_goals stop)
    after_goals: str = "stop"


def filter_names(spec: NodeSpec, key: str = P.FILTER_STATE) -> list[str]:
    """The ``key``/<name> keys a node publishes (its declared outputs, or an exec node's list of states)."""
    if spec.members:
        return [n for m in spec.members for n in filter_names(m, key)]
    if spec.exec:
        return list(spec.filters) if key == P.FILTER_STATE else []
    d = definition(spec.command)
    prefix = key + "/"
    return [p.key[len(prefix):] for p in d.outputs(spec.options) if p.key.startswith(prefix)]


def smoothed_names(spec: NodeSpec) -> list[str]:
    """The filter/smoothed/<name> trajectories a node will send at the end of a run of known length."""
    if spec.members:
        return [n for m in spec.members for n in smoothed_names(m)]
    steps = getattr(spec.options, "steps", None) if spec.options is not None else None
    return filter_names(spec, P.FILTER_SMOOTHED) if steps else []


def plan_run(req: RunRequest, out_dir: Path, journal: Path | None = None, launch: LaunchSpec | None = None) -> RunPlan:
    """The nodes this run starts (by ``when``; the viewer headless only with --rrd), with the run's values.
    ``journal``: where the sim keeps its journal (the bus demo's restarts resume from it)."""
    launch = launch or load_run_launch(req)
    steps = req.steps if req.steps is not None else (1000 if req.headless else None)
    logged = dataset_steps(launch)
    if logged is not None:  # a recorded run is as long as its log: --steps may shorten it
        steps = min(req.steps, logged) if req.steps is not None else (logged if req.headless else None)
    mode = "headless" if req.headless else "live"
    values = run_values(req, launch, steps, journal)
    specs = tuple(replace(n, options=node_options(n, values)) if n.options is not None else n for n in launch.nodes
                  if n.when in ("always", mode) and not (n.command == "viewer" and req.headless and not req.rrd))
    seed = req.seed
    if seed is None and launch.scenario:
        seed = load_sim_config(launch.scenario).seed
    filters = tuple(f for s in specs for f in filter_names(s))
    _check_filter_names(launch, filters)
    goals = check_goals(launch, specs, req.headless and req.after_goals == "stop")
    return RunPlan(launch, steps, seed, specs, out_dir, filters,
                   tuple(f for s in specs for f in smoothed_names(s)) if req.headless else (), goals, req.after_goals)


GOAL_MODES = ("goal", "direct")  # the planner modes that follow the user's goals


def check_goals(launch: LaunchSpec, specs: tuple[NodeSpec, ...], need_goals: bool) -> int:
    """The number of goals the run's goal planner is given, after checking them on the map the sim publishes
    (the planner would reject them one by one once running, leaving the vehicle standing and the metrics
    meaningless): a goal off the map or in an obstacle is a UsageError, and so is a goal planner without
    goals when ``need_goals`` (a headless run that stops at its last goal). A live run, or a headless one
    with ``--after-goals run``, may take its goals from ``lmsim goal`` and clicks while it runs."""
    all_planners = [s for s in specs if s.command == "planner" and s.options is not None]
    for s in all_planners:
        if s.options.goal and s.options.plan_mode not in GOAL_MODES:
            raise O.UsageError(f"--goal: planner {s.name!r} of {launch.path.name} chooses its own goals "
                               f"({s.options.plan_mode} mode) and would reject it; give --set "
                               f"{s.name}.plan_mode=goal, or no --goal")
    planners = [s for s in all_planners if s.options.plan_mode in GOAL_MODES]
    if not planners:
        return 0
    core = _planner_core(specs, planners[0].options)
    for s in planners:
        goals = s.options.goal
        if not goals and need_goals:
            raise O.UsageError(f"{launch.path.name}: planner {s.name!r} ({s.options.plan_mode} mode) has no goal, so "
                               "a headless run would stand still: give --goal X Y (repeatable; goals queue), "
                               f"--set {s.name}.plan_mode=auto for random goals, or --after-goals run to send goals "
                               "with `lmsim goal X Y` while it runs")
        for x, y in goals:
            why = core.check_goal(float(x), float(y))
            if why:
                raise O.UsageError(f"--goal {x:g} {y:g}: {why} ({_map_name(specs)}); the planner would reject it "
                                   "and the vehicle would not move")
    return max(len(s.options.goal) for s in planners)


def _sim_world(specs: tuple[NodeSpec, ...]):
    sim = next((s for s in specs if s.command == "sim" and s.options is not None), None)
    if sim is None or not getattr(sim.options, "scenario", None):
        return None, None
    world = load_sim_config(sim.options.scenario).world
    return world, (sim.options.map or world.occ_map)


def _map_name(specs: tuple[NodeSpec, ...]) -> str:
    world, occ = _sim_world(specs)
    if world is None:
        return "the planner's default map"
    return f"map {Path(occ).name}" if occ else "no occupancy map"


def _planner_core(specs: tuple[NodeSpec, ...], opts: Any) -> Planner:
    """The planner core as the run's planner will build it: on the grid of the sim's occupancy map (its
    scenario's, or the sim's --map), else on a blank map of the world's bound."""
    world, occ = _sim_world(specs)
    grid = None
    bound = world.bound if world is not None else WORLD_BOUND
    if occ:
        try:
            grid = OccupancyGrid.from_image(occ, bound=world.bound, size=world.occ_map_size,
                                            threshold=world.occ_threshold, balloon=world.occ_map_balloon_amt)
        except (OSError, ValueError) as e:
            raise ConfigError(f"occupancy map {occ}: {e}") from None
    params = replace(opts.params(), bound=bound)
    return Planner(grid, Constraints(), opts.plan_mode, params=params)


def dataset_steps(launch: LaunchSpec) -> int | None:
    """The steps the launch's dataset node plays (its log's, or its own ``steps`` when shorter); None without one.
    The log is read here too: a run of unknown length has no end to wait for."""
    node = next((n for n in launch.nodes if n.command == "dataset"), None)
    if node is None:
        return None
    o = node.options
    try:
        n = load_mrclam(Path(o.directory).expanduser(), o.robot, o.dt).steps
    except ValueError as e:
        raise ConfigError(f"dataset: {e}") from None
    return min(n, o.steps) if "steps" in node.set_options and o.steps is not None else n


def _check_filter_names(launch: LaunchSpec, filters: tuple[str, ...]) -> None:
    """Every filter of the run has a name that the recorder can write as <name>.tum in the output directory,
    and no two have the same one."""
    for f in filters:
        if not P.valid_name(f) or reserved_name(f):
            raise ConfigError(f"{launch.path.name}: filter name {f!r} cannot be recorded: a filter name is 1-"
                              f"{P.MAX_NAME} of {P.NAME_CHARS}, and none of {', '.join(RESERVED)} or <name>_smoothed "
                              "(the run's own outputs)")
    twice = sorted({f for f in filters if filters.count(f) > 1})
    if twice:
        raise ConfigError(f"{launch.path.name}: two filters named {', '.join(twice)}: each writes <name>.tum")


def goals_end(rec: Recorder, plan: RunPlan) -> int | None:
    """The step a headless run ends at because its planner reached the last of its goals (``after_goals =
    "stop"``: the planner sends no command after it), else None (the run ends at ``plan.steps``)."""
    if plan.goals and plan.after_goals == "stop" and rec.goals_done_step is not None:
        return min(rec.goals_done_step, plan.steps) if plan.steps else rec.goals_done_step
    return None


def write_outputs(rec: Recorder, plan: RunPlan, restarts: dict[str, int], png: bool = True) -> dict:
    """A headless run's TUM files, summary.json and (with ``png``) summary.png; returns the summary."""
    from lmsim_zenoh.tools.report import summary_title, write_summary_png  # OpenCV, only when drawing

    summary = rec.write(plan.out_dir, plan.steps, plan.seed,
                        extra={"config": plan.launch.path.name,
                               "nodes": {n: {"restarts": k} for n, k in restarts.items()}})
    if png:
        write_summary_png(rec, output_path(plan.out_dir, "summary.png"),
                          title=summary_title(rec, plan.launch.path.name, plan.launch.scenario, plan.seed))
    return summary


class _Errors(logging.Handler):
    """The error lines logged by this thread's node logics (why a node failed)."""

    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.thread = threading.get_ident()
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        if record.thread == self.thread:
            self.lines.append(f"{record.name.removeprefix('lmsim.')}: {record.getMessage()}")


def run_inproc(plan: RunPlan, png: bool = True) -> dict:
    """Run ``plan``'s nodes in this process by direct calls (no Zenoh, no serialisation) until every step of
    truth and of every filter is recorded; write the run's files like ``lmsim demo --headless`` does.
    Returns the summary; raises :class:`RunError` when a node fails or the pipeline stalls."""
    if plan.steps is None:
        raise O.UsageError("an in-process run needs a number of steps")
    exec_nodes = [s.name for s in plan.specs if s.exec]
    if exec_nodes:
        raise O.UsageError(f"exec node(s) {', '.join(exec_nodes)} run only as processes: use the bus engine")
    plan.out_dir.mkdir(parents=True, exist_ok=True)
    bus = LocalBus()
    rec = Recorder(plan.out_dir, plan.steps, plan.smoothed, filters=plan.filters, goals=plan.goals)
    bus.taps.append(rec.on_message)
    errors = _Errors()
    logging.getLogger("lmsim").addHandler(errors)
    try:
        for s in plan.specs:
            d = definition(s.command)
            if not isinstance(d, NodeDef):
                raise ConfigError(f"{plan.launch.path.name}: node {s.name!r}: {s.command!r} is not a pipeline node")
            bus.add(d.make_logic(s.options), d.wire_inputs(s.options), s.name)  # a fleet robot's keys: as on the bus
        required = {s.name for s in plan.specs if s.required}
        failed = lambda: [(n, rc) for n, rc in bus.failed() if n in required]  # noqa: E731
        # Checked before every message: the truth's top step first, a cheap test that rules out most. The
        # smoothed trajectories come right after the last states (in the same round of messages).
        steps = lambda: goals_end(rec, plan) or plan.steps  # noqa: E731
        bus.run(until=lambda: (rec.truth.top() >= steps() and rec.complete(steps(), len(plan.filters))
                               and not rec.smoothed_missing()) or bool(failed()), max_ticks=INPROC_IDLE_ROUNDS)
    finally:
        bus.close()
        logging.getLogger("lmsim").removeHandler(errors)
    failed = failed()
    plan = replace(plan, steps=steps())
    if failed or not rec.complete(plan.steps, len(plan.filters)):
        top, fs = rec.progress()
        why = (", ".join(f"required node {n} failed (exit {rc})" for n, rc in failed) if failed
               else f"stalled: truth at step {top}/{plan.steps}, filters {fs}")
        raise RunError("; ".join([why, *errors.lines[-3:]]))
    # Restarts per process, as the bus demo counts them (the nodes of one `process = NAME` are one process).
    return write_outputs(rec, plan, {s.name: 0 for s in compose(list(plan.specs))}, png=png)

