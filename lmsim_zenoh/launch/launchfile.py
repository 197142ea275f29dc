"""Launch files (like roslaunch's): what a run starts, with which options, without Zenoh.

A launch file (TOML) lists nodes::

    description = "what this launch file shows"   # printed when the demo starts
    scenario = "scenarios/default.toml"   # passed to the sim (relative to this file or configs/)

    [[node]]
    name = "sim"                 # unique; also the node's liveliness name
    command = "sim"              # an `lmsim` subcommand
    args = ["--noise", "low"]    # its options as command-line words, and/or:
    options = { noise = "low" }  # its options as a table (the names of its flags, with '_')
    restart = "on-failure"       # never | on-failure
    max_restarts = 3
    required = true              # the launch fails when this node fails for good
    wait_for = ["sim"]           # start after these nodes are alive
    when = "always"              # always | live | headless
    process = "nav"              # run in one OS process with the other nodes of process "nav" (composed)
    cpus = [1]                   # run only on these CPUs (Linux; e.g. a closed loop's processes on one)

    [[node]]                     # any program, e.g. your own filter in another language
    name = "myfilter"
    exec = ["python3", "myfilter.py", "--fast"]   # instead of command; relative to the launch file
    filters = ["myfilter"]       # filter/state/<name> keys it publishes (the demo waits for them)

A command node's options are checked when the file is loaded, by the node's own declaration (an
unknown option or a wrong type is an error naming the file and the node): its ``args`` are read exactly
as ``lmsim <command>`` reads the same words, then its ``options`` table goes over them. Nodes with the
same ``process`` run composed in one process (``lmsim compose``, see :func:`compose`); ``cpus`` pins the
node's process (with every thread it starts) to those CPUs; the nodes of one ``process`` that give
``cpus`` must give the same.

A run of a launch file (``lmsim demo``, a sweep's run) then applies its ``--set NODE.OPTION=VALUE``
overrides (:func:`apply_overrides`, as if the file set them) and fills in the run-wide values
(:func:`run_values`, :func:`node_options`) of every option declared ``opt(run=...)`` that the file leaves
unset. Running the nodes is :mod:`lmsim_zenoh.launch.supervisor`'s (processes) or
:mod:`lmsim_zenoh.launch.headless`'s (in one process).
"""

from __future__ import annotations

import os
import shutil
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from lmsim_zenoh.core import options as O
from lmsim_zenoh.core.config import ConfigError, load_sim_config, resolve_path
from lmsim_zenoh.runtime import registry
from lmsim_zenoh.runtime.node import NodeDef
from lmsim_zenoh.wire.protocol import valid_name

RESTART_POLICIES = ("never", "on-failure")
WHEN = ("always", "live", "headless")
LAUNCH_KEYS = {"scenario", "description", "node"}
NODE_KEYS = {"name", "command", "args", "options", "restart", "max_restarts", "required", "wait_for", "when",
             "exec", "filters", "process", "cpus"}
# command, launch-file args, launch-file options table -> the command's typed options (raises ValueError)
OptionsResolver = Callable[[str, list[str], dict[str, Any]], Any]


@dataclass(frozen=True)
class NodeSpec:
    name: str
    command: str
    options: Any = None  # the command's typed options (see lmsim_zenoh.core.options)
    set_options: frozenset[str] = frozenset()  # the options the launch file gives (the demo won't override them)
    restart: str = "never"
    max_restarts: int = 3
    required: bool = True
    wait_for: tuple[str, ...] = ()
    when: str = "always"
    exec: tuple[str, ...] = ()  # a program to run instead of an lmsim command
    filters: tuple[str, ...] = ()  # filter/state names an exec node publishes
    process: str = ""  # composed: the OS process this node shares with the others of the same name
    members: tuple[NodeSpec, ...] = ()  # a composed process's nodes (its own spec then runs `lmsim compose`)
    cpus: tuple[int, ...] = ()  # the CPUs its process may run on (empty: any)


@dataclass(frozen=True)
class LaunchSpec:
    path: Path
    nodes: tuple[NodeSpec, ...]
    scenario: str | None = None
    description: str = ""


# --------------------------------------------------------------------------- a node's options

def launch_options(command: str, args: list[str], table: dict[str, Any], words: bool = False) -> Any:
    """A launch-file node's options: its ``args`` words, read as ``lmsim <command>`` reads them (the same
    ``options_type(words)``, the same parser: what the CLI rejects, a launch file rejects), then its
    ``options`` table over them. With ``words`` the table's values are command-line words (``lmsim demo
    --set``), read in each option's type.

    The table may change what the options are (the filter's ``type``): the args' values with the table
    over them then decide the options type, as one table would."""
    d = _node_def(command)
    merged = dict(table)
    if args or not table:  # (with a table alone, its values are those of required positionals too: goal x y)
        given = O.parse_argv(d.options_type(args), args, prog=command)
        if not table:
            return given
        merged = {**O.to_table(given), **table}
    cls = d.options_type(merged)
    if words:
        by_name = {s.name: s for s in O.specs(cls)}
        merged.update({k: O.word_value(by_name.get(k), v) for k, v in table.items()})
    return O.from_table(cls, merged)


def _node_def(command: str) -> NodeDef:
    if command not in registry.commands():
        raise O.OptionError(f"unknown command {command!r} (commands: {', '.join(registry.commands())})")
    d = registry.definition(command)
    if not isinstance(d, NodeDef):
        raise O.OptionError(f"{command!r} is not a node a launch file can start")
    return d


def _flag_names(options: Any, args) -> frozenset[str]:
    """The names of the options that command-line words give (``--seed 3`` -> ``seed``, ``--no-fast`` ->
    ``fast``), by the flags ``options`` declares."""
    by_flag = {f: s.name for s in O.specs(type(options)) if not s.positional
               for f in (s.flag, s.short, O.negation(s.flag) if s.type is bool else None) if f}
    out = set()
    for a in map(str, args):
        if a == "--":
            break
        flag = a.split("=")[0]
        if flag in by_flag:
            out.add(by_flag[flag])
        elif a.startswith("--"):
            out.add(flag[2:].replace("-", "_"))
    return frozenset(out)


# --------------------------------------------------------------------------- the file

def load_launch(path: str | Path, resolve: OptionsResolver = launch_options) -> LaunchSpec:
    """Read and check a launch file; ``resolve`` turns a command node's args and options into its options."""
    p = resolve_path(path)
    try:
        data = tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"{p}: {e}") from None
    unknown = set(data) - LAUNCH_KEYS
    if unknown:
        raise ConfigError(f"{p}: unknown key(s) {', '.join(sorted(unknown))}")
    nodes = [_node_spec(p, i, nd, resolve) for i, nd in enumerate(data.get("node", []))]
    _check_nodes(p, nodes)
    scenario = data.get("scenario")
    if scenario is not None:
        scenario = str(resolve_path(scenario, p.parent))
    return LaunchSpec(p, tuple(nodes), scenario, str(data.get("description", "")))


def _check_nodes(p: Path, nodes: list[NodeSpec]) -> None:
    """What holds between the nodes of one file: unique names, known waits, one set of cpus per process."""
    names = [n.name for n in nodes]
    if len(set(names)) != len(names):
        raise ConfigError(f"{p}: node names must be unique")
    for n in nodes:
        for w in n.wait_for:
            if w not in names:
                raise ConfigError(f"{p}: node {n.name!r} waits for unknown node {w!r}")
    for n in nodes:
        if n.process and n.process in names:
            raise ConfigError(f"{p}: node {n.name!r}: process {n.process!r} is also a node's name")
    for proc in {n.process for n in nodes if n.process}:
        if len({n.cpus for n in nodes if n.process == proc and n.cpus}) > 1:
            raise ConfigError(f"{p}: the nodes of process {proc!r} give different cpus (one process, one set)")


def _node_spec(p: Path, i: int, nd: dict[str, Any], resolve: OptionsResolver) -> NodeSpec:
    bad = set(nd) - NODE_KEYS
    if bad:
        raise ConfigError(f"{p}: node #{i + 1}: unknown key(s) {', '.join(sorted(bad))}")
    if "name" not in nd or ("command" in nd) == ("exec" in nd):
        raise ConfigError(f"{p}: node #{i + 1} needs a name and either a command or an exec")
    name = str(nd["name"])
    argv = _exec_argv(p, name, nd)
    options, given = _command_options(p, name, nd, resolve) if "command" in nd else (None, frozenset())
    if "command" not in nd and ("args" in nd or "options" in nd):
        raise ConfigError(f"{p}: node {name!r}: an exec node takes its arguments in exec")
    spec = NodeSpec(name=name, command=str(nd.get("command", "")), options=options, set_options=given, exec=argv,
                    filters=tuple(str(f) for f in nd.get("filters", ())),
                    restart=str(nd.get("restart", "never")), max_restarts=int(nd.get("max_restarts", 3)),
                    required=bool(nd.get("required", True)),
                    wait_for=tuple(str(w) for w in nd.get("wait_for", ())), when=str(nd.get("when", "always")),
                    process=str(nd.get("process", "")), cpus=_cpus(p, name, nd["cpus"]) if "cpus" in nd else ())
    if "process" in nd and (spec.exec or not valid_name(spec.process)):
        raise ConfigError(f"{p}: node {spec.name!r}: process must be a name (letters, digits, '_', '-', '.') and "
                          "only lmsim commands can share one")
    if spec.restart not in RESTART_POLICIES:
        raise ConfigError(f"{p}: node {spec.name!r}: restart must be one of {', '.join(RESTART_POLICIES)}")
    if spec.when not in WHEN:
        raise ConfigError(f"{p}: node {spec.name!r}: when must be always, live or headless")
    return spec


def _command_options(p: Path, name: str, nd: dict[str, Any], resolve: OptionsResolver) -> tuple[Any, frozenset]:
    """A command node's options, and the names of those its args and options table give."""
    table = nd.get("options", {})
    if not isinstance(table, dict):
        raise ConfigError(f"{p}: node {name!r}: options must be a table")
    args = [str(a) for a in nd.get("args", ())]
    try:
        options = resolve(str(nd["command"]), args, dict(table))
    except ValueError as e:
        raise ConfigError(f"{p}: node {name!r}: {e}") from None
    return options, frozenset(table) | _flag_names(options, args)


def _cpus(p: Path, name: str, value: Any) -> tuple[int, ...]:
    """A node's ``cpus`` (a CPU number or a list of them), checked against the CPUs this process may use."""
    items = value if isinstance(value, list) else [value]
    if not items or any(isinstance(c, bool) or not isinstance(c, int) or c < 0 for c in items):
        raise ConfigError(f"{p}: node {name!r}: cpus must be a CPU number or a non-empty list of them, "
                          f"got {value!r}")
    if not hasattr(os, "sched_setaffinity"):
        raise ConfigError(f"{p}: node {name!r}: cpus needs CPU affinity (Linux); drop it on this system")
    allowed = os.sched_getaffinity(0)
    missing = sorted(set(items) - allowed)
    if missing:
        raise ConfigError(f"{p}: node {name!r}: no CPU {', '.join(map(str, missing))} here "
                          f"(the CPUs this demo may use: {', '.join(map(str, sorted(allowed)))})")
    return tuple(sorted(set(items)))


def _exec_argv(p: Path, name: str, nd: dict[str, Any]) -> tuple[str, ...]:
    argv = tuple(str(a) for a in nd.get("exec", ()))
    if "exec" in nd and not argv:
        raise ConfigError(f"{p}: node {name!r}: exec must be a non-empty list")
    if len(argv) > 1 and not Path(argv[1]).is_absolute() and (p.parent / argv[1]).exists():
        argv = (argv[0], str(p.parent / argv[1]), *argv[2:])  # a script next to the launch file
    if argv and shutil.which(argv[0]) is None:
        raise ConfigError(f"{p}: node {name!r}: program not found: {argv[0]}")
    return argv


def compose(specs: list[NodeSpec]) -> list[NodeSpec]:
    """The processes to start: a node alone, or one spec per ``process`` whose ``members`` are its nodes
    (in launch order, at the place of its first node). It restarts when any of its nodes would (as often
    as the most patient of those), is required when any is, waits for what its nodes wait for outside it, and
    runs on its nodes' cpus."""
    out: list[NodeSpec] = []
    groups: dict[str, list[NodeSpec]] = {}
    for s in specs:
        if not s.process:
            out.append(s)
            continue
        if s.process not in groups:
            groups[s.process] = []
            out.append(NodeSpec(name=s.process, command="compose"))
        groups[s.process].append(s)
    for i, s in enumerate(out):
        ms = groups.get(s.name) if s.command == "compose" and not s.members else None
        if ms is None:
            continue
        inside = {m.name for m in ms}
        waits = tuple(dict.fromkeys(w for m in ms for w in m.wait_for if w not in inside))
        out[i] = NodeSpec(name=s.name, command="compose", members=tuple(ms),
                          restart="on-failure" if any(m.restart == "on-failure" for m in ms) else "never",
                          max_restarts=max((m.max_restarts for m in ms if m.restart == "on-failure"), default=0),
                          required=any(m.required for m in ms),
                          wait_for=waits, when=ms[0].when, cpus=next((m.cpus for m in ms if m.cpus), ()))
    return out


# --------------------------------------------------------------------------- a run of it

@dataclass(frozen=True)
class RunRequest:
    """What a run is asked for: the launch file and the run-wide values ``lmsim demo`` takes."""

    config: str = "ekf_demo.toml"
    headless: bool = True
    steps: int | None = None
    seed: int | None = None
    noise: str | None = None
    scenario: str | None = None
    goal: O.PAIRS = ()
    rrd: str | None = None
    overrides: O.WORDS = ()  # NODE.OPTION=VALUE, as the launch file would set them
    dataset: str | None = None  # KIND:DIR: a recorded dataset drives the run instead of the sim (with_dataset)
    robot: int | None = None  # the dataset's robot


def parse_override(word: str) -> tuple[str, str, str]:
    """``NODE.OPTION=VALUE`` -> (node name or command, option, raw value)."""
    target, eq, raw = word.partition("=")
    node, dot, option = target.partition(".")
    if not (eq and dot and node and option):
        raise O.OptionError(f"--set {word!r}: expected NODE.OPTION=VALUE (NODE: a node name or a command)")
    return node, option.replace("-", "_"), raw


def apply_overrides(launch: LaunchSpec, words: tuple[str, ...]) -> LaunchSpec:
    """The launch with ``NODE.OPTION=VALUE`` overrides applied to every node of that name or command, as if
    its launch file set them (so the run-wide values do not replace them). An override no node takes is an
    error."""
    sets = [parse_override(w) for w in words]
    for node, option, _ in sets:
        if not any(node in (n.name, n.command) for n in launch.nodes):
            raise O.OptionError(f"--set {node}.{option}: {launch.path.name} has no node named or running {node!r} "
                                f"(nodes: {', '.join(n.name for n in launch.nodes)})")
    nodes = []
    for n in launch.nodes:
        table = {option: raw for node, option, raw in sets if node in (n.name, n.command)}
        if table and n.exec:
            raise O.OptionError(f"--set {n.name}.*: {n.name} is an exec node; its options are in its exec line")
        if table:
            try:
                opts = launch_options(n.command, O.to_argv(n.options), table, words=True)
            except ValueError as e:
                raise O.OptionError(f"--set for node {n.name!r}: {e}") from None
            n = replace(n, options=opts, set_options=n.set_options | frozenset(table))
        nodes.append(n)
    return replace(launch, nodes=tuple(nodes))


def load_run_launch(req: RunRequest) -> LaunchSpec:
    """The launch file of ``req`` with its scenario and overrides; a mistake is a ConfigError/OptionError."""
    launch = load_launch(req.config)
    if req.scenario:
        launch = replace(launch, scenario=str(resolve_path(req.scenario)))
    if launch.scenario:
        load_sim_config(launch.scenario)  # a mistake in the scenario is one line, before any node starts
    if req.dataset or req.robot is not None:
        launch = with_dataset(launch, req.dataset, req.robot)
    if req.noise == "calibrate" and not any(n.command == "dataset" for n in launch.nodes):
        raise O.UsageError("--noise calibrate needs a dataset (--dataset KIND:DIR, or a dataset node in the launch "
                           "file): a simulated run has its scenario's noise")
    if req.goal and not any(n.command == "planner" for n in launch.nodes):
        raise O.UsageError(f"--goal needs a planner node; {launch.path.name} has none")
    return apply_overrides(launch, req.overrides) if req.overrides else launch


# The nodes a recorded dataset replaces: the simulator and whatever commands it (the data drives the run).
DRIVING = ("sim", "trajectory", "planner", "goal", "click_goal")


def parse_dataset(source: str) -> tuple[str, str]:
    """``KIND:DIR`` (``mrclam:/data/MRCLAM6``) -> (kind, directory)."""
    kind, sep, directory = source.partition(":")
    if not (sep and kind and directory):
        raise O.UsageError(f"--dataset {source!r}: expected KIND:DIR, e.g. mrclam:/data/MRCLAM_Dataset6")
    return kind, directory


def with_dataset(launch: LaunchSpec, source: str | None, robot: int | None) -> LaunchSpec:
    """The launch with a dataset node (``lmsim dataset``) in place of the simulator and its command sources.

    A launch file that has a dataset node keeps it (``source``/``robot`` given are set on it); otherwise the
    sim, tour, planner and goal nodes go and a node ``dataset`` comes in their place, waiting for the nodes they
    waited for and, headless, paced by the filters the tour followed (else by every filter of the launch)."""
    own = [n for n in launch.nodes if n.command == "dataset"]
    table: dict[str, Any] = {}
    if source:
        table["kind"], table["directory"] = parse_dataset(source)
    if robot is not None:
        table["robot"] = robot
    if own:
        nodes = tuple(_set_options(n, table) if n.command == "dataset" else n for n in launch.nodes)
        return replace(launch, nodes=nodes)
    if not source:
        raise O.UsageError(f"--robot needs a dataset: --dataset KIND:DIR, or a dataset node in {launch.path.name}")
    gone = [n for n in launch.nodes if n.command in DRIVING]
    kept = [n for n in launch.nodes if n.command not in DRIVING]
    names = {n.name for n in kept}
    follow = [f for n in gone if n.command == "trajectory" for f in O.comma_list(getattr(n.options, "follow", ""))]
    if not follow:
        follow = [f for n in kept if n.command == "filter" for f in _filter_states(n)]
    waits = tuple(dict.fromkeys(w for n in gone for w in n.wait_for if w in names)) or \
        tuple(n.name for n in kept if n.command == "filter")
    name = "dataset" if "dataset" not in names else "dataset-source"
    table["follow"] = ",".join(dict.fromkeys(follow))
    try:
        options = launch_options("dataset", [], table)
    except ValueError as e:
        raise O.OptionError(f"--dataset {source}: {e}") from None
    spec = NodeSpec(name=name, command="dataset", options=options, set_options=frozenset(table),
                    restart="on-failure", max_restarts=2, wait_for=waits)
    kept = [replace(n, wait_for=tuple(w for w in n.wait_for if w in names)) for n in kept]
    return replace(launch, nodes=(spec, *kept), description=f"{source}, robot {options.robot}, in place of the "
                   f"simulator and its command sources ({', '.join(n.name for n in gone) or 'none'})")


def _filter_states(spec: NodeSpec) -> list[str]:
    prefix = "filter/state/"
    return [p.key[len(prefix):] for p in _node_def(spec.command).outputs(spec.options) if p.key.startswith(prefix)]


def _set_options(n: NodeSpec, table: dict[str, Any]) -> NodeSpec:
    """``n`` with the options of ``table`` set as its launch file would set them."""
    if not table:
        return n
    try:
        opts = launch_options(n.command, O.to_argv(n.options), table)
    except ValueError as e:
        raise O.OptionError(f"node {n.name!r}: {e}") from None
    return replace(n, options=opts, set_options=n.set_options | frozenset(table))


def run_values(req: RunRequest, launch: LaunchSpec, steps: int | None, journal: Path | None) -> dict[str, Any]:
    """The run-wide values (one per name of :data:`~lmsim_zenoh.core.options.RUN_VALUES`) given to every node
    whose options declare them (``opt(run=...)``); a callable value is one per node, of its name. ``journal``
    is the sim's; each planner keeps its own next to it."""
    return {"seed": req.seed, "steps": steps, "fast": True if req.headless else None, "scenario": launch.scenario,
            "noise": req.noise, "goal": req.goal or None, "save": req.rrd,
            "journal": str(journal) if journal is not None else None,
            "planner_journal": (lambda name: str(journal.with_name(f"planner-{name}.journal")))
            if journal is not None else None}


def node_options(spec: NodeSpec, values: dict[str, Any]) -> Any:
    """A node's options with the run-wide values filled in, except those its launch file sets."""
    fill = {s.name: values[s.run] for s in O.specs(type(spec.options))
            if s.run and values.get(s.run) is not None and s.name not in spec.set_options}
    return replace(spec.options, **{k: v(spec.name) if callable(v) else v for k, v in fill.items()})
