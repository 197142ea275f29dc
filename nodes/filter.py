"""``lmsim filter``: runs one or more filters on the same ``sim/meas`` stream.

Each step's measurement carries the command the simulator executed, so a step is
one (predict, update) pair. Steps are processed strictly in order: an early
one waits in a small reorder buffer; a gap that doesn't fill is logged and
skipped, never mis-paired. Each filter publishes ``filter/state/<name>``.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from collections import deque

import numpy as np

from lmsim_zenoh import protocol as P
from lmsim_zenoh.bus import Bus, UsageError, bus_config_from_args
from lmsim_zenoh.config import NOISE_PROFILES
from lmsim_zenoh.filters import FILTERS, make_filter

log = logging.getLogger("lmsim.filter")
REORDER_WINDOW = 64  # measurements held while waiting for a missing step
REORDER_WAIT_S = 1.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--type", default="ekf_slam",
                   help=f"filter kind(s), comma-separated, e.g. ekf_slam,naive (kinds: {', '.join(FILTERS)})")
    p.add_argument("--name", default=None,
                   help="state key name(s), comma-separated, one per --type (default: the kind): "
                        "publishes filter/state/<name>")
    p.add_argument("--noise", choices=tuple(NOISE_PROFILES), default=None,
                   help="the filter's noise model V, W from a profile (default: the sim's, from sim/truth/init)")
    for k, what in (("fwd", "forward motion (m/step)"), ("ang", "turn (rad/step)"),
                    ("range", "range (m)"), ("bearing", "bearing (rad)")):
        p.add_argument(f"--sigma-{k}", type=float, default=None, help=f"std dev of the {what} noise in the model")
    p.add_argument("--association", choices=("known", "nearest"), default=None,
                   help="ekf_slam data association: known ids, or Mahalanobis nearest neighbour "
                        "(default: nearest when the sim hides ids, else known)")
    p.add_argument("--gate", type=float, default=None, help="nearest: chi-square gate (2 DOF)")
    p.add_argument("--confirm", type=int, default=None,
                   help="nearest: detections needed before a candidate becomes a landmark")


def _names(args: argparse.Namespace) -> list[tuple[str, str]]:
    kinds = [k.strip() for k in args.type.split(",") if k.strip()]
    for k in kinds:
        if k not in FILTERS:
            raise UsageError(f"unknown filter type {k!r} (choose from {', '.join(FILTERS)})")
    names = [n.strip() for n in args.name.split(",")] if args.name else kinds
    if len(names) != len(kinds):
        raise UsageError("--name needs one name per --type")
    if len(set(names)) != len(names):
        raise UsageError("filter names must be unique; give --name")
    for n in names:
        if not n or any(c in n for c in "/*$?#"):
            raise UsageError(f"bad filter name {n!r}")
    return list(zip(kinds, names, strict=True))


def _noise(args: argparse.Namespace, init: P.TruthInit) -> tuple[np.ndarray, np.ndarray]:
    if args.noise:
        base = vars(NOISE_PROFILES[args.noise])
    elif init.noise:
        base = dict(init.noise)
    else:
        base = vars(NOISE_PROFILES["low"])
    s = {k: (getattr(args, k) if getattr(args, k) is not None else base[k])
         for k in ("sigma_fwd", "sigma_ang", "sigma_range", "sigma_bearing")}
    V = np.diag([s["sigma_fwd"] ** 2, s["sigma_ang"] ** 2])
    W = np.diag([s["sigma_range"] ** 2, s["sigma_bearing"] ** 2])
    return V, W


class FilterRunner:
    """Holds the filters and the ordering logic; the node feeds it decoded messages."""

    def __init__(self, specs: list[tuple[str, str]], args: argparse.Namespace, init: P.TruthInit) -> None:
        V, W = _noise(args, init)
        self.filters = []
        for kind, name in specs:
            opts = {}
            if kind == "ekf_slam":
                opts["association"] = args.association or ("nearest" if init.hide_ids else "known")
                if args.gate is not None:
                    opts["gate"] = args.gate
                if args.confirm is not None:
                    opts["confirm"] = args.confirm
            self.filters.append((name, make_filter(kind, init.pose, V, W, **opts)))
        self.next_step = 1
        self.pending: dict[int, P.Meas] = {}
        self.truth_poses: dict[int, np.ndarray] = {}
        self.truth_landmarks: P.TruthLandmarks | None = None
        self.need_pose = any(f.needs_truth_pose for _, f in self.filters)
        self.need_map = any(f.needs_truth_landmarks for _, f in self.filters)
        self.gap_since: float | None = None
        self.gaps = 0

    def states(self, step: int, t: float) -> list[tuple[str, P.FilterState]]:
        out = []
        for name, f in self.filters:
            out.append((name, f.estimate().to_filter_state(step, t, name)))
        return out

    def set_landmarks(self, msg: P.TruthLandmarks) -> None:
        self.truth_landmarks = msg
        for _, f in self.filters:
            if f.needs_truth_landmarks:
                f.set_true_landmarks(msg.ids, msg.xy)

    def add_meas(self, m: P.Meas) -> str | None:
        """Queue a measurement; returns a warning for a stale one."""
        if m.step < self.next_step or m.step in self.pending:
            return f"dropped sim/meas for step {m.step}: already processed (next is {self.next_step})"
        self.pending[m.step] = m
        return None

    def ready(self, now: float, log_gap) -> list[P.Meas]:
        """The measurements that can be processed now, in step order."""
        out = []
        while self.pending:
            m = self.pending.get(self.next_step)
            if m is None:
                first = min(self.pending)
                if self.gap_since is None:
                    self.gap_since = now
                if len(self.pending) < REORDER_WINDOW and now - self.gap_since < REORDER_WAIT_S:
                    break
                log_gap(f"step gap: expected step {self.next_step}, next received is {first} "
                        f"({first - self.next_step} step(s) missing); continuing from {first}")
                self.gaps += 1
                self.next_step = first
                continue
            if self.need_pose and m.step not in self.truth_poses:
                break  # mapping filters wait for the true pose of this step
            if self.need_map and self.truth_landmarks is None:
                break
            self.gap_since = None
            out.append(self.pending.pop(self.next_step))
            self.next_step += 1
        return out

    def process(self, m: P.Meas) -> None:
        pose = self.truth_poses.pop(m.step, None)
        for _, f in self.filters:
            f.predict(*m.cmd)
            if f.needs_truth_pose and pose is not None:
                f.set_true_pose(pose)
            f.update(m.ids, m.ranges, m.bearings)
        # Truth poses of steps already processed are no longer needed.
        for s in [s for s in self.truth_poses if s < self.next_step]:
            del self.truth_poses[s]


class _Node:
    """The filter process's state machine. Subscriber callbacks run on Zenoh threads, one per key:
    every entry point takes ``lock``, so the filters see one message at a time, in arrival order,
    with no hand-off to another thread on the measurement's critical path."""

    def __init__(self, specs: list[tuple[str, str]], args: argparse.Namespace, bus: Bus) -> None:
        self.specs, self.args, self.bus = specs, args, bus
        self.lock = threading.Lock()
        self.pubs = {name: bus.publisher(f"{P.FILTER_STATE}/{name}") for _, name in specs}
        self.runner: FilterRunner | None = None
        self.early: deque[tuple[str, object]] = deque(maxlen=REORDER_WINDOW * 64)  # before init arrives
        self.processed = 0

    def on_message(self, key: str, msg) -> None:
        with self.lock:
            if key == P.TRUTH_INIT:
                if self.runner is None:
                    self._start(msg)
                return
            if self.runner is None:
                self.early.append((key, msg))
                return
            _feed(self.runner, key, msg, self.bus)
            self._drain()

    def tick(self) -> None:
        """Periodic: a gap in steps that did not fill in time is skipped (and logged) here."""
        with self.lock:
            if self.runner is not None:
                self._drain()

    def _start(self, init: P.TruthInit) -> None:
        self.runner = FilterRunner(self.specs, self.args, init)
        log.info("initialised at pose %s", np.round(init.pose, 3).tolist())
        for name, st in self.runner.states(0, 0.0):
            self.pubs[name].put(st)
        for key, msg in self.early:
            _feed(self.runner, key, msg, self.bus)
        self.early.clear()
        self._drain()

    def _drain(self) -> None:
        for m in self.runner.ready(time.monotonic(), lambda s: self.bus.warn("gap", s)):
            self.runner.process(m)
            for name, st in self.runner.states(m.step, m.t):
                self.pubs[name].put(st)
            self.processed += 1


def run(args: argparse.Namespace) -> int:
    specs = _names(args)
    with Bus(bus_config_from_args(args), "filter-" + "-".join(n for _, n in specs), log) as bus:
        node = _Node(specs, args, bus)
        bus.subscribe(P.TRUTH_INIT, node.on_message, latched=True)
        bus.subscribe(P.TRUTH_LANDMARKS, node.on_message, latched=True)
        bus.subscribe(P.MEAS, node.on_message)
        if any(FILTERS[k].needs_truth_pose for k, _ in specs):
            bus.subscribe(P.TRUTH_POSE, node.on_message)
        bus.announce()
        reported, t_report = 0, time.monotonic()
        log.info("filters %s waiting for sim/truth/init", ", ".join(f"{n} ({k})" for k, n in specs))
        while True:
            time.sleep(0.2)
            node.tick()
            now = time.monotonic()
            if now - t_report >= 10.0 and node.processed != reported and node.runner is not None:
                log.info("processed %d steps (next %d), %d gap(s), %s", node.processed, node.runner.next_step,
                         node.runner.gaps, bus.error_summary())
                t_report, reported = now, node.processed


def _feed(runner: FilterRunner, key: str, msg, bus: Bus) -> None:
    if key == P.MEAS:
        warn = runner.add_meas(msg)
        if warn:
            bus.warn("stale", warn)
    elif key == P.TRUTH_LANDMARKS:
        runner.set_landmarks(msg)
    elif key == P.TRUTH_POSE:
        if msg.step >= runner.next_step:
            runner.truth_poses[msg.step] = msg.pose
