"""``lmsim demo``: the supervisor. Starts an embedded Zenoh router and every node of a launch file.

Live (default): the nodes run until Ctrl-C, with the Rerun viewer when the
launch file has one. ``--headless --steps N --out DIR``: runs N steps as fast as
the pipeline goes, then writes DIR/truth.tum, DIR/<filter>.tum, DIR/summary.json
(and DIR/summary.png) and exits 0.

Each node is its own OS process; its log lines are prefixed with its name. On
Ctrl-C or SIGTERM every node gets SIGTERM, then SIGKILL, within 5 s.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

from lmsim_zenoh import protocol as P
from lmsim_zenoh.bus import (
    DEFAULT_PORT,
    Bus,
    BusConfig,
    Shutdown,
    UsageError,
    bus_config_from_args,
    free_tcp_port,
    port_is_free,
)
from lmsim_zenoh.config import load_sim_config, resolve_path
from lmsim_zenoh.recorder import Recorder
from lmsim_zenoh.report import write_summary_png
from lmsim_zenoh.session import set_stop_deadline
from lmsim_zenoh.supervisor import LaunchSpec, NodeSpec, Supervisor, lmsim_argv, load_launch

log = logging.getLogger("lmsim.demo")
STALL_S = 60.0  # headless: fail when no step has progressed for this long


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="ekf_demo.toml", metavar="FILE",
                   help="launch file (TOML; looked up as given, then in configs/); default %(default)s")
    p.add_argument("--headless", action="store_true", help="no viewer (unless --rrd); run --steps fast and exit")
    p.add_argument("--steps", type=int, default=None, help="steps to run (headless default 1000)")
    p.add_argument("--seed", type=int, default=None, help="seed passed to the simulator and the command source")
    p.add_argument("--out", default=None, metavar="DIR", help="headless: output directory (default out/<config>)")
    p.add_argument("--rrd", default=None, metavar="FILE", help="record the viewer to FILE.rrd (runs the viewer)")
    p.add_argument("--scenario", default=None, metavar="FILE",
                   help="scenario TOML for the simulator, instead of the launch file's (e.g. scenarios/grid.toml)")
    p.add_argument("--goal", nargs=2, type=float, action="append", default=[], metavar=("X", "Y"),
                   help="goal for the planner (repeatable: goals queue)")
    p.add_argument("--stall-timeout", type=float, default=STALL_S,
                   help="headless: seconds without progress before giving up; default %(default)s")
    p.add_argument("--node-zenoh-config", default=None, metavar="FILE",
                   help="Zenoh config file for every node (given as --zenoh-config, or LMSIM_ZENOH_CONFIG to exec "
                        "nodes), e.g. configs/zenoh/driver.json5; --zenoh-config is the embedded router's")


def _filter_names(spec: NodeSpec) -> list[str]:
    if spec.exec:
        return list(spec.filters)
    if spec.command != "filter":
        return []
    a = list(spec.args)
    val = lambda flag, default: a[a.index(flag) + 1] if flag in a and a.index(flag) + 1 < len(a) else default  # noqa: E731
    return [n.strip() for n in val("--name", val("--type", "ekf_slam")).split(",") if n.strip()]


def _inject(spec: NodeSpec, launch: LaunchSpec, args: argparse.Namespace, endpoint: str, ns: str,
            steps: int | None) -> list[str]:
    out = ["--connect", endpoint, "--node-name", spec.name, "--log-level", args.log_level]
    if ns:
        out += ["--namespace", ns]
    has = set(spec.args)
    if spec.command == "sim" and launch.scenario and "--scenario" not in has:
        out += ["--scenario", launch.scenario]
    if args.seed is not None and spec.command in ("sim", "trajectory", "planner") and "--seed" not in has:
        out += ["--seed", str(args.seed)]
    if spec.command in ("trajectory", "planner") and steps is not None:
        out += ["--steps", str(steps)]
    if spec.command in ("trajectory", "planner") and args.headless and "--fast" not in has:
        out.append("--fast")
    if spec.command == "planner":
        for x, y in args.goal:
            out += ["--goal", str(x), str(y)]
    if spec.command == "viewer" and args.rrd:
        out += ["--save", args.rrd]  # headless: --save alone means no live output
    return out


def run(args: argparse.Namespace) -> int:
    set_stop_deadline(8.0)  # the supervisor's own stop takes up to 5 s
    node_cfg = args.node_zenoh_config and str(Path(args.node_zenoh_config).resolve())
    if node_cfg and not Path(node_cfg).is_file():
        raise UsageError(f"--node-zenoh-config: no such file: {args.node_zenoh_config}")
    launch = load_launch(args.config)
    if args.scenario:
        launch = replace(launch, scenario=str(resolve_path(args.scenario)))
    if args.steps is not None and args.steps < 1:
        raise UsageError("--steps must be >= 1")
    steps = args.steps if args.steps is not None else (1000 if args.headless else None)
    if args.goal and not any(n.command == "planner" for n in launch.nodes):
        raise UsageError(f"--goal needs a planner node; {launch.path.name} has none")
    mode = "headless" if args.headless else "live"
    specs = [n for n in launch.nodes if n.when in ("always", mode)
             and not (n.command == "viewer" and args.headless and not args.rrd)]
    if args.headless:
        out_dir = Path(args.out or Path("out") / launch.path.stem)
        out_dir.mkdir(parents=True, exist_ok=True)
    bc = bus_config_from_args(args)
    # The default router port when it is free, so `lmsim goal`, `echo`, `nodes` and extra filters
    # reach a running demo without flags; otherwise any free port (printed below).
    port = DEFAULT_PORT if port_is_free(DEFAULT_PORT) else free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router_cfg = BusConfig(connect=bc.connect, listen=(endpoint, *bc.listen), mode="router",
                           namespace=bc.namespace, zenoh_config=bc.zenoh_config, node_name=bc.node_name or "demo")
    expected_filters = sum(len(_filter_names(n)) for n in specs)
    rec = Recorder()
    alive: set[str] = set()
    alive_lock = threading.Lock()

    def on_node(key: str, is_alive: bool) -> None:
        name = key.split(P.NODES + "/", 1)[-1].split("/")[0]
        with alive_lock:
            (alive.add if is_alive else alive.discard)(name)

    def ready(names: tuple[str, ...]) -> bool:
        with alive_lock:
            return all(n in alive for n in names)

    with Bus(router_cfg, "demo", log) as bus:
        bus.watch_nodes(on_node)
        for key in (P.TRUTH_INIT, P.TRUTH_LANDMARKS, P.GRID):
            bus.subscribe(key, rec.on_message, latched=True)
        for key in (P.TRUTH_POSE, f"{P.FILTER_STATE}/*", P.PLAN_PATH):
            bus.subscribe(key, rec.on_message)
        bus.announce()
        log.info("%s: %d nodes, router on %s%s%s", launch.path.name, len(specs), endpoint,
                 f", {steps} steps" if steps else "",
                 "" if port == DEFAULT_PORT else f" ({DEFAULT_PORT} is busy: give other nodes --connect {endpoint})")
        def argv_for(s: NodeSpec) -> list[str]:
            if s.exec:
                return list(s.exec)
            own = ["--zenoh-config", node_cfg] if node_cfg and "--zenoh-config" not in s.args else []
            return lmsim_argv(s.command, *s.args, *_inject(s, launch, args, endpoint, bc.namespace, steps), *own)

        env = {**os.environ, "LMSIM_CONNECT": endpoint, "LMSIM_NAMESPACE": bc.namespace,
               **({"LMSIM_ZENOH_CONFIG": node_cfg} if node_cfg else {})}
        sup = Supervisor(specs, argv_for, ready=ready, env=env)
        rc = 0
        t0 = time.monotonic()
        last_progress, last_top, last_line = t0, -1, 0.0
        tty = sys.stderr.isatty()
        try:
            while True:
                fatal = sup.poll()
                if fatal:
                    log.error("%s; stopping", fatal)
                    rc = 1
                    break
                now = time.monotonic()
                top, fs = rec.progress()
                if top != last_top:
                    last_top, last_progress = top, now
                if args.headless:
                    if rec.complete(steps, expected_filters):
                        _progress_line(top, steps, fs, now - t0, tty, final=True)
                        break
                    if now - last_progress > args.stall_timeout:
                        log.error("no progress for %.0f s (truth at step %d, filters %s); giving up",
                                  args.stall_timeout, top, fs)
                        rc = 1
                        break
                    if now - last_line >= (0.5 if tty else 2.0):
                        _progress_line(top, steps, fs, now - t0, tty)
                        last_line = now
                time.sleep(0.02)
        except (KeyboardInterrupt, Shutdown):
            log.info("stopping all nodes")
        finally:
            sup.stop()
        if args.headless and rc == 0:
            seed = args.seed if args.seed is not None else (
                load_sim_config(launch.scenario).seed if launch.scenario else None)
            summary = rec.write(out_dir, steps, seed, extra={"config": launch.path.name})
            write_summary_png(rec, out_dir / "summary.png")
            log.info("wrote %s: %.0f steps/s, %s", out_dir, summary["steps_per_s"] or 0,
                     ", ".join(f"{n} ate_rmse={m['ate_rmse']:.3f} m" for n, m in summary["filters"].items()
                               if m.get("ate_rmse") is not None))
    return rc


def _progress_line(top: int, steps: int, fs: dict[str, int], elapsed: float, tty: bool, final: bool = False) -> None:
    filt = " ".join(f"{n}={s}" for n, s in sorted(fs.items()))
    line = f"step {top}/{steps}  {filt}  {top / max(elapsed, 1e-9):.0f} steps/s"
    sys.stderr.write(("\r" + line + ("\n" if final else "")) if tty else line + "\n")
    sys.stderr.flush()

