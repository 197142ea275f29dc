"""The one bus adapter: runs a declared node (:class:`~lmsim_zenoh.runtime.node.NodeDef`) on Zenoh.

From the declaration it declares a publisher per output key (latched keys with the history cache)
and a subscription per input: callbacks for ordinary inputs, a ring buffer read by the main
thread for observed ones (``Port.observe``), the liveliness watch for ``lmsim/nodes/**``. The
logic is called under one lock, so it sees one message at a time; an input is answered on its
subscriber thread, with no hand-off to another thread on the critical path. The main thread
ticks the logic at its deadline, reports progress every 10 s and leaves when the logic finishes
(or on Ctrl-C / SIGTERM).
"""

from __future__ import annotations

import functools
import logging
import math
import queue
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from lmsim_zenoh.runtime.bus import Bus, BusConfig, Publisher
from lmsim_zenoh.runtime.node import LogicHooks, NodeDef, Out, Port, matches
from lmsim_zenoh.wire import protocol as P

TICK_MAX_S = 0.2  # the main thread looks at the logic at least this often
OBSERVE_PERIOD_S = 0.02  # how often observed inputs are drained
OBSERVE_EVERY = 16  # ... and every this many outputs of a chain of co-located nodes that holds the lock
REPORT_S = 10.0


class _BusContext:
    def __init__(self, bus: Bus, pubs: dict[str, Publisher], log: logging.Logger,
                 local: Callable[[str], bool] = lambda key: False) -> None:
        self.bus, self.pubs, self.log, self._local = bus, pubs, log, local

    def matched(self, key: str) -> bool:
        return self._local(key) or self.pubs[key].matched()

    def warn(self, topic: str, msg: str) -> None:
        self.bus.warn(topic, msg)

    def decode_errors(self) -> dict[str, int]:
        return dict(self.bus.stats.decode_errors)


@dataclass
class _Unit:
    """One node of the process: its logic, its declared ports and its publishers."""

    nd: NodeDef
    opts: Any
    name: str
    logic: Any
    inputs: tuple[Port, ...]
    hooks: LogicHooks
    pubs: dict[str, Publisher] = field(default_factory=dict)
    rings: list[Any] = field(default_factory=list)


def run_node(nd: NodeDef, opts: Any, bc: BusConfig) -> int:
    """Run ``nd`` with options ``opts`` on the bus until it finishes; returns its exit status."""
    return run_nodes([(nd, opts, None)], bc)


def run_nodes(members: list[tuple[NodeDef, Any, str | None]], bc: BusConfig) -> int:
    """Run several nodes in this process (a composed process, as a ROS 2 component container) on one
    Zenoh session, each ``(definition, options, name or None)``; returns the first failing exit status.

    Every output is published on the bus as a node alone would. A co-located node whose input matches
    it gets it by a direct call instead (no serialisation, no network), in publication order from one
    FIFO under the process's lock: the delivery order of :class:`~lmsim_zenoh.runtime.node.LocalBus`. Its bus
    subscription of such a key takes only samples of other processes (``remote_only``), so nothing is
    delivered twice. The process stops when every node has finished, or one failed (exit status != 0).
    """
    log = logging.getLogger(f"lmsim.{members[0][0].command}")
    units = []
    for nd, opts, name in members:
        logic = nd.make(opts)
        units.append(_Unit(nd, opts, name or nd.name(opts) or nd.command, logic, tuple(nd.inputs(opts)),
                           LogicHooks(logic)))
    composed = len(units) > 1
    lock = threading.Lock()
    local_q: deque[tuple[str, Any, Publisher]] = deque()  # outputs for co-located nodes, then the bus
    targets: dict[str, list[_Unit]] = {}  # key -> the co-located units whose inputs match it

    def local_targets(key: str) -> list[_Unit]:
        t = targets.get(key)
        if t is None:
            t = targets[key] = [u for u in units if any(matches(p.key, key) for p in u.inputs)] if composed else []
        return t

    out_keys = {p.key for nd, opts, _ in members for p in nd.outputs(opts)} if composed else set()

    def published_here(pattern: str) -> bool:
        """Whether a co-located node publishes a key ``pattern`` matches (then the bus delivers only remote
        samples of it)."""
        return any(matches(pattern, k) or matches(k, pattern) for k in out_keys)

    bus_name = units[0].name if not composed else "+".join(u.name for u in units)
    with Bus(bc, bus_name, log) as bus:
        tr = bus.trace
        shared: dict[str, Publisher] = {}
        for u in units:
            for p in u.nd.outputs(u.opts):
                if p.key not in shared:
                    shared[p.key] = bus.publisher(p.key, latched=p.latched, history=p.history, cache=p.cache)
                u.pubs[p.key] = shared[p.key]

        fetches: queue.SimpleQueue[tuple[_Unit, P.Fetch] | None] = queue.SimpleQueue()

        def publish(u: _Unit, outs: Iterable[Out] | None) -> None:
            for key, msg in outs or ():
                if key == P.FETCH:
                    fetches.put((u, msg))  # answered by the fetcher thread, not under the lock
                elif composed and local_targets(key):
                    # The co-located nodes first (the critical path: the planner's answer goes out before
                    # the state is even encoded), then the bus, in order per key.
                    if tr is not None:
                        tr.mark("local", key, getattr(msg, "step", None))
                    local_q.append((key, msg, u.pubs[key]))
                else:
                    u.pubs[key].put(msg)  # a KeyError here is a node publishing a key it did not declare

        def call(u: _Unit, key: str, msg: Any) -> None:
            """Hand one input to a logic (the lock is held) and publish what it returns."""
            if u.hooks.finished:
                return
            if tr is None:
                publish(u, u.hooks.handle(key, msg, time.monotonic()))
                return
            step = getattr(msg, "step", None)
            tr.mark("locked", key, step)
            outs = list(u.hooks.handle(key, msg, time.monotonic()) or ())
            tr.mark("handled", key, step)
            publish(u, outs)

        observers = [u for u in units if any(p.observe for p in u.inputs)] if composed else []

        stop = threading.Event()

        def deliver_local() -> None:
            # Each output goes on the bus right after its co-located nodes took it, not once the queue is
            # empty: nodes that feed each other (the sim and its tour) would otherwise run the whole tour
            # before anything left the process. Such a chain holds the lock for as long as it goes on (a
            # --fast closed loop in one process: the whole run), so the observed inputs (a fast tour's view
            # of the filters' progress, the planner's goals) are read within it, and a stop ends it.
            n = 0
            while local_q:
                key, msg, pub = local_q.popleft()
                for t in local_targets(key):
                    call(t, key, msg)
                pub.put(msg)
                n += 1
                if n % OBSERVE_EVERY == 0:
                    _drain_rings(observers, call)
                    if stop.is_set():
                        return

        # Until the main thread has begun delivering start()'s outputs, an input only queues what it yields: the
        # chain of direct calls must not begin on a Zenoh callback thread (a liveliness callback comes as soon
        # as the watch is declared), which it would hold for as long as it runs, and with it the delivery of
        # what the chain's own observed rings wait for (a fast tour's view of the filters).
        chain_open = threading.Event()

        def on_message(u: _Unit, key: str, msg: Any) -> None:
            with lock:
                call(u, key, msg)
                if chain_open.is_set():
                    deliver_local()

        def on_history(u: _Unit, hook: str, key: str, arg: Any) -> None:
            """``on_missed`` or ``on_fetched`` of a logic."""
            with lock:
                if not u.hooks.finished:
                    publish(u, getattr(u.hooks, hook)(key, arg, time.monotonic()))
                if chain_open.is_set():
                    deliver_local()

        fetcher = threading.Thread(target=_fetcher, args=(bus, fetches, on_message, on_history, log), daemon=True,
                                   name="lmsim-fetch")
        fetcher.start()

        # Ring buffers first: they queue samples by themselves while start() does slow set-up.
        for u in units:
            u.rings = [bus.subscribe_ring(p.key, p.keep, p.newest) for p in u.inputs
                       if p.observe and not p.key.startswith(P.NODES)]
        restore = _stop_on_signals(stop)  # before the chain below, which a stop must be able to end
        try:
            with lock:
                for u in units:
                    ulog = logging.getLogger(f"lmsim.{u.nd.command}")
                    publish(u, u.hooks.start(_BusContext(bus, u.pubs, ulog, lambda k: bool(local_targets(k))),
                                             time.monotonic()))
        except BaseException:
            restore()
            raise
        try:
            # Subscribed and announced before the co-located nodes take what start() gave them: from there a
            # chain of direct calls may run a whole --fast closed loop, and until it ends nothing declared
            # after it would exist (no goal could reach the planner, `lmsim nodes` would not list it).
            for u in units:
                for p in u.inputs:
                    if p.key.startswith(P.NODES):
                        bus.watch_nodes(functools.partial(on_message, u))
                    elif not p.observe:
                        bus.subscribe(p.key, functools.partial(on_message, u), latched=p.latched,
                                      history=p.history, on_miss=functools.partial(on_history, u, "on_missed"),
                                      remote_only=composed and published_here(p.key))
            bus.announce([u.name for u in units] if composed else None)
            with lock:
                chain_open.set()
                deliver_local()  # latched keys of a co-located node (the sim's world) reach the others here
            _main_loop(units, lock, publish, deliver_local, on_message, bus, log, stop)
        finally:
            restore()
            fetches.put(None)
            _linger(units, lock)
            with lock:
                for u in units:
                    u.logic.finished = True
                    u.hooks.close()
            for u in units:
                parts = [f"{u.name}: " * composed + u.hooks.status()] if u.hooks.status() else []
                if u is units[-1]:
                    parts.append(bus.error_summary())
                log.info("%s", ", ".join(parts))
    return next((u.hooks.exit_code for u in units if u.hooks.exit_code), 0)


def _fetcher(bus: Bus, fetches: queue.SimpleQueue, on_message, on_history, log: logging.Logger) -> None:
    """Answers the logic's :class:`~lmsim_zenoh.wire.protocol.Fetch` requests from the publishers'
    histories: each message is handed to the logic as an input of its key (one at a time, so live
    inputs interleave), then its ``on_fetched`` says how many came."""
    while (item := fetches.get()) is not None:
        u, f = item
        try:
            msgs = bus.fetch(f)
        except Exception as e:  # the session is closing, or no route: the logic sees an empty answer
            log.debug("history query for %s %d..%d failed: %s", f.key, f.lo, f.hi, e)
            msgs = []
        for m in msgs:
            on_message(u, f.key, m)
        on_history(u, "on_fetched", f.key, P.Fetched(f.lo, f.hi, len(msgs)))


def _drain_rings(units: list[_Unit], take: Callable[[_Unit, str, Any], Any]) -> int:
    """Hand what the units' observed rings hold to ``take(unit, key, message)``; returns how many."""
    n = 0
    for u in units:
        for ring in u.rings:
            for key, msg in ring.drain():
                take(u, key, msg)
                n += 1
    return n


def _linger(units: list[_Unit], lock) -> None:
    """On stop, keep taking observed inputs (the last steps of a run) until they go quiet for
    ``linger_quiet_s`` or ``linger_s`` has passed."""
    units = [u for u in units if u.rings]
    if not units:
        return
    end = time.monotonic() + max(u.hooks.linger_s for u in units)
    quiet_s = max(u.hooks.linger_quiet_s for u in units)
    last = time.monotonic()

    def handle(u: _Unit, key: str, msg: Any) -> None:  # stopping: what the logic answers is not published
        u.hooks.handle(key, msg, time.monotonic())

    while True:
        got = 0
        with lock:
            for u in units:
                got += _drain_rings([u], handle)
                u.hooks.tick(time.monotonic())
        now = time.monotonic()
        last = now if got else last
        if now >= end or now - last >= quiet_s:
            return
        time.sleep(OBSERVE_PERIOD_S)


def _stop_on_signals(stop: threading.Event):
    """SIGINT, SIGTERM and SIGHUP set ``stop`` (the main loop waits on it) instead of raising somewhere in
    the middle of a step or of a library call. (A clean stop that hangs, e.g. a publisher blocked on a
    link that died with the router, is cut short by :func:`lmsim_zenoh.runtime.session.install_stop_deadline`.)
    Returns the function that puts the old handlers back."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    sigs = [s for s in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None)) if s is not None]
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in sigs}
    return lambda: [signal.signal(s, h) for s, h in old.items()]


def _done(units: list[_Unit]) -> bool:
    return all(u.hooks.finished for u in units) or any(u.hooks.finished and u.hooks.exit_code for u in units)


def _main_loop(units: list[_Unit], lock, publish, deliver_local, on_message, bus: Bus, log: logging.Logger,
               stop: threading.Event) -> None:
    t_report, last_status = time.monotonic(), [""] * len(units)
    rings = any(u.rings for u in units)
    while not stop.is_set():
        with lock:
            if _done(units):
                return
            deadline = min(u.hooks.deadline() for u in units if not u.hooks.finished)
        now = time.monotonic()
        wait = min(TICK_MAX_S, max(0.0, deadline - now) if math.isfinite(deadline) else TICK_MAX_S)
        if rings:
            wait = min(wait, OBSERVE_PERIOD_S)
        if wait > 0 and stop.wait(wait):
            return
        _drain_rings(units, on_message)
        with lock:
            if _done(units):
                return
            now = time.monotonic()
            for u in units:
                if not u.hooks.finished:
                    publish(u, u.hooks.tick(now))
            deliver_local()
            if now - t_report >= REPORT_S:
                for i, u in enumerate(units):
                    status = u.hooks.status()
                    if status and status != last_status[i]:
                        log.info("%s%s, %s", f"{u.name}: " if len(units) > 1 else "", status, bus.error_summary())
                    last_status[i] = status
                t_report = now
