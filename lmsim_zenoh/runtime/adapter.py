"""The one bus adapter: runs declared nodes (:class:`~lmsim_zenoh.runtime.node.NodeDef`) on Zenoh.

:class:`NodeRuntime` is one process of nodes (one, or several composed) on one bus. From the declarations
it declares a publisher per output key (latched keys with the history cache) and a subscription per input:
callbacks for ordinary inputs, a ring buffer read by the main thread for observed ones (``Port.observe``),
the liveliness watch for ``lmsim/nodes/**``. The logics are called under one lock, so each sees one message
at a time; an input is answered on its subscriber thread, with no hand-off to another thread on the critical
path. The main thread ticks the logics at their deadlines, reports progress every ``report_s`` (10 s) and
leaves when they finish (or on Ctrl-C / SIGTERM). A chain of direct calls between co-located nodes (a
``--fast`` closed loop in one process) holds the lock for as long as it runs, so it does that work itself
between deliveries: every ``observe_every`` messages it reads the observed rings, ticks the logics when one's
deadline or ``tick_max_s`` has passed, and prints the progress report when it is due. The order in which
messages are delivered does not depend on it. :func:`run_node` and :func:`run_nodes` open the Zenoh bus and
run a :class:`NodeRuntime` on it; the runtime takes any object with the bus's methods (the tests' fake bus).

Exceptions: one policy for every hook of every logic (``start``, ``handle``, ``tick``, ``deadline``,
``status``, ``close``, ``on_missed``, ``on_fetched``) and for publishing what it returned, on whichever
thread it runs (a Zenoh callback, the history fetcher, the main thread): the exception is logged at error
level with the node's name, the hook and the key, with its traceback, counted (``NodeRuntime.errors``, and
in the process's last line), and ends that node with exit status 1; the process then stops as when a node
fails. :class:`~lmsim_zenoh.runtime.node.LocalBus` does the same in-process. Not logic failures: a user
mistake (``USER_ERRORS``) raised by ``start()`` goes up to the command (one line, exit status 2), and a
malformed payload is counted and dropped by the bus before any logic sees it. An exception out of a bus
handler outside any logic (see ``Bus.on_handler_error``) also ends the process with exit status 1.
"""

from __future__ import annotations

import functools
import logging
import math
import queue
import signal
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from lmsim_zenoh.runtime.bus import Bus, BusConfig, Publisher
from lmsim_zenoh.runtime.node import USER_ERRORS, LogicHooks, NodeDef, Out, Port, logic_failed, matches
from lmsim_zenoh.runtime.retry import fetch_answer
from lmsim_zenoh.wire import protocol as P

TICK_MAX_S = 0.2  # the logics are ticked at least this often
OBSERVE_PERIOD_S = 0.02  # how often observed inputs are drained
OBSERVE_EVERY = 16  # ... and every this many outputs of a chain of co-located nodes that holds the lock
REPORT_S = 10.0  # the progress report

Member = tuple[NodeDef, Any, str | None]  # definition, options, name (None: the node's default)


class _BusContext:
    def __init__(self, bus: Any, pubs: dict[str, Publisher], log: logging.Logger,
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
    """One node of the process: its logic (and its hooks), its declared ports and its publishers."""

    nd: NodeDef
    opts: Any
    name: str
    logic: Any
    inputs: tuple[Port, ...]
    hooks: LogicHooks
    log: logging.Logger
    pubs: dict[str, Publisher] = field(default_factory=dict)
    rings: list[Any] = field(default_factory=list)
    failed: bool = False  # one of its hooks raised
    stopped: bool = False  # the process is stopping: no more inputs

    @classmethod
    def make(cls, nd: NodeDef, opts: Any, name: str | None) -> _Unit:
        logic = nd.make_logic(opts)  # on the node's fleet robot's keys (robot/<k>/...) for a robot k >= 1
        return cls(nd, opts, name or nd.default_name(opts), logic, nd.wire_inputs(opts), LogicHooks(logic),
                   logging.getLogger(f"lmsim.{nd.command}"))

    @property
    def finished(self) -> bool:
        return self.failed or self.stopped or self.hooks.finished

    @property
    def exit_code(self) -> int:
        return 1 if self.failed else self.hooks.exit_code


def run_node(nd: NodeDef, opts: Any, bc: BusConfig) -> int:
    """Run ``nd`` with options ``opts`` on the bus until it finishes; returns its exit status."""
    return run_nodes([(nd, opts, None)], bc)


def run_nodes(members: list[Member], bc: BusConfig) -> int:
    """Run several nodes in this process (a composed process, as a ROS 2 component container) on one
    Zenoh session, each ``(definition, options, name or None)``; returns the first failing exit status
    (see :class:`NodeRuntime`)."""
    rt = NodeRuntime(members)
    with Bus(bc, rt.name, rt.log) as bus:
        return rt.run(bus)


class NodeRuntime:
    """The nodes of one process on one bus.

    Every output is published on the bus as a node alone would. A co-located node whose input matches
    it gets it by a direct call instead (no serialisation, no network), in publication order from one
    FIFO under the process's lock: the delivery order of :class:`~lmsim_zenoh.runtime.node.LocalBus`. Its bus
    subscription of such a key takes only samples of other processes (``remote_only``), so nothing is
    delivered twice. The process stops when every node has finished, or one failed (exit status != 0).

    The logics are made (``NodeDef.make``) here; :meth:`run` takes the bus: :class:`~lmsim_zenoh.runtime.bus.Bus`
    or anything with its ``publisher``, ``subscribe``, ``subscribe_ring``, ``watch_nodes``, ``announce``,
    ``fetch``, ``warn``, ``error_summary``, ``stats`` and ``trace``. ``report_s``, ``tick_max_s``,
    ``observe_period_s`` and ``observe_every``: see the module docstring; ``signals``: whether SIGINT, SIGTERM
    and SIGHUP stop it (on the main thread only).
    """

    def __init__(self, members: list[Member], *, report_s: float = REPORT_S, tick_max_s: float = TICK_MAX_S,
                 observe_period_s: float = OBSERVE_PERIOD_S, observe_every: int = OBSERVE_EVERY,
                 signals: bool = True) -> None:
        self.log = logging.getLogger(f"lmsim.{members[0][0].command}")
        self.units = [_Unit.make(nd, opts, name) for nd, opts, name in members]
        self.composed = len(self.units) > 1
        self.name = "+".join(u.name for u in self.units) if self.composed else self.units[0].name
        self.report_s, self.tick_max_s, self.observe_period_s = report_s, tick_max_s, observe_period_s
        self.observe_every, self.signals = observe_every, signals
        self.lock = threading.Lock()
        self.stop = threading.Event()  # set by a stop signal, or by anyone who wants the process to end
        self.errors: Counter[str] = Counter()  # exceptions raised by the logics' hooks, per node name
        self.bus_failed = False  # an exception out of a bus handler, outside any logic
        self.bus: Any = None
        self._trace: Any = None
        self._local_q: deque[tuple[str, Any, Publisher, _Unit]] = deque()  # for co-located nodes, then the bus
        self._targets: dict[str, list[_Unit]] = {}  # key -> the co-located units whose inputs match it
        self._out_keys = {p.key for u in self.units for p in u.nd.wire_outputs(u.opts)} if self.composed else set()
        self._observers = [u for u in self.units if any(p.observe for p in u.inputs)] if self.composed else []
        self._fetches: queue.SimpleQueue[tuple[_Unit, P.Fetch] | None] = queue.SimpleQueue()
        # Until the main thread has begun delivering start()'s outputs, an input only queues what it yields: the
        # chain of direct calls must not begin on a Zenoh callback thread (a liveliness callback comes as soon as
        # the watch is declared), which it would hold for as long as it runs, and with it the delivery of what the
        # chain's own observed rings wait for (a fast tour's view of the filters).
        self._chain_open = threading.Event()
        self._t_tick = self._t_report = time.monotonic()  # the last ticks and progress report (from run())
        self._last_status = [""] * len(self.units)

    # -- the run
    def run(self, bus: Any) -> int:
        """Run the nodes on ``bus`` until they finish, one fails or a stop; returns the exit status."""
        self.bus, self._trace = bus, bus.trace
        self._t_tick = self._t_report = time.monotonic()
        bus.on_handler_error = self._bus_handler_failed
        self._declare_publishers()
        threading.Thread(target=self._fetcher, daemon=True, name="lmsim-fetch").start()
        # Ring buffers first: they queue samples by themselves while start() does slow set-up.
        for u in self.units:
            u.rings = [bus.subscribe_ring(p.key, p.keep, p.newest) for p in u.inputs
                       if p.observe and not p.key.startswith(P.NODES)]
        restore = _stop_on_signals(self.stop) if self.signals else (lambda: None)  # before the chain, which a
        try:  # stop must be able to end
            self._start()
        except BaseException:
            restore()
            self._fetches.put(None)
            raise
        try:
            # Subscribed and announced before the co-located nodes take what start() gave them: from there a
            # chain of direct calls may run a whole --fast closed loop, and until it ends nothing declared
            # after it would exist (no goal could reach the planner, `lmsim nodes` would not list it).
            self._subscribe()
            bus.announce([u.name for u in self.units] if self.composed else None)
            with self.lock:
                self._chain_open.set()
                self._deliver_local()  # latched keys of a co-located node (the sim's world) reach the others here
            self._main_loop()
        finally:
            restore()
            self._fetches.put(None)
            self._linger()
            self._close()
        return self.exit_code()

    def exit_code(self) -> int:
        """The first failing node's exit status (1 for a failure outside the logics), else 0."""
        return next((u.exit_code for u in self.units if u.exit_code), 1 if self.bus_failed else 0)

    def _declare_publishers(self) -> None:
        shared: dict[str, Publisher] = {}
        for u in self.units:
            for p in u.nd.wire_outputs(u.opts):
                if p.key not in shared:
                    shared[p.key] = self.bus.publisher(p.key, latched=p.latched, history=p.history, cache=p.cache,
                                                       store=p.stored_steps)
                u.pubs[p.key] = shared[p.key]

    def _start(self) -> None:
        with self.lock:
            for u in self.units:
                ctx = _BusContext(self.bus, u.pubs, u.log, self._is_local)
                try:
                    self._publish(u, u.hooks.start(ctx, time.monotonic()))
                except USER_ERRORS:
                    raise  # a user mistake: the command reports it as one line
                except Exception:
                    self._failed(u, "start", "")

    def _subscribe(self) -> None:
        for u in self.units:
            for p in u.inputs:
                if p.key.startswith(P.NODES):
                    self.bus.watch_nodes(functools.partial(self._on_message, u))
                elif not p.observe:
                    self.bus.subscribe(p.key, functools.partial(self._on_message, u), latched=p.latched,
                                       history=p.history, on_miss=functools.partial(self._on_missed, u),
                                       remote_only=self.composed and self._published_here(p.key))

    def _main_loop(self) -> None:
        rings = any(u.rings for u in self.units)
        while not self.stop.is_set():
            with self.lock:
                if self._done():
                    return
                deadline = self._next_deadline()
            wait = min(self.tick_max_s, max(0.0, deadline - time.monotonic()) if math.isfinite(deadline)
                       else self.tick_max_s)
            if rings:
                wait = min(wait, self.observe_period_s)
            if wait > 0 and self.stop.wait(wait):
                return
            _drain_rings(self.units, self._on_message)
            with self.lock:
                if self._done():
                    return
                now = time.monotonic()
                self._tick(now)
                self._deliver_local()
                self._report(now)

    def _linger(self) -> None:
        """On stop, keep taking observed inputs (the last steps of a run) until they go quiet for
        ``linger_quiet_s`` or ``linger_s`` has passed (the longest of the logics')."""
        units = [u for u in self.units if u.rings and not u.failed]
        if not units:
            return
        end = time.monotonic() + max(u.hooks.linger_s for u in units)
        quiet_s = max(u.hooks.linger_quiet_s for u in units)
        last = time.monotonic()
        while True:
            got = 0
            with self.lock:
                for u in units:
                    got += _drain_rings([u], self._take_stopping)
                    self._invoke(u, "tick", "", time.monotonic(), publish=False)
            now = time.monotonic()
            last = now if got else last
            if now >= end or now - last >= quiet_s:
                return
            time.sleep(self.observe_period_s)

    def _take_stopping(self, u: _Unit, key: str, msg: Any) -> None:
        """An observed input while stopping: what the logic answers is not published."""
        self._invoke(u, "handle", key, key, msg, time.monotonic(), publish=False)

    def _close(self) -> None:
        with self.lock:
            for u in self.units:
                u.stopped = True
                try:  # a failed node too: it may have files to flush
                    u.hooks.close()
                except Exception:
                    self._failed(u, "close", "")
        for u in self.units:
            status = self._ask(u, "status", "")
            parts = [f"{u.name}: " * self.composed + status] if status else []
            if u is self.units[-1]:
                parts.append(self.bus.error_summary())
                if self.errors:
                    parts.append("logic exceptions: " + ", ".join(f"{n}={k}" for n, k in sorted(self.errors.items())))
            self.log.info("%s", ", ".join(parts))

    def _done(self) -> bool:
        return self.bus_failed or all(u.finished for u in self.units) or \
            any(u.finished and u.exit_code for u in self.units)

    def _failing(self) -> bool:
        return self.bus_failed or any(u.finished and u.exit_code for u in self.units)

    # -- calling the logics (the lock is held)
    def _call(self, u: _Unit, key: str, msg: Any) -> None:
        """Hand one input to a logic and publish what it returns."""
        if u.finished:
            return
        tr = self._trace
        try:
            if tr is None:
                self._publish(u, u.hooks.handle(key, msg, time.monotonic()))
                return
            step = getattr(msg, "step", None)
            tr.mark("locked", key, step)
            outs = list(u.hooks.handle(key, msg, time.monotonic()) or ())
            tr.mark("handled", key, step)
            self._publish(u, outs)
        except Exception:
            self._failed(u, "handle", key)

    def _invoke(self, u: _Unit, hook: str, key: str, *args: Any, publish: bool = True) -> None:
        """Call ``hook`` of ``u`` (about input ``key``) with ``args`` and publish its outputs."""
        if u.failed:
            return
        try:
            outs = getattr(u.hooks, hook)(*args)
            if publish:
                self._publish(u, outs)
        except Exception:
            self._failed(u, hook, key)

    def _ask(self, u: _Unit, hook: str, default: Any) -> Any:
        """What ``hook()`` of ``u`` returns (``deadline``, ``status``); ``default`` once it failed."""
        if u.failed:
            return default
        try:
            return getattr(u.hooks, hook)()
        except Exception:
            self._failed(u, hook, "")
            return default

    def _failed(self, u: _Unit, hook: str, key: str) -> None:
        """The exception policy (see the module docstring); called in the ``except`` block."""
        logic_failed(u.log, u.name, hook, key)
        self.errors[u.name] += 1
        u.failed = True

    def _bus_handler_failed(self, key: str) -> None:
        self.bus_failed = True  # the bus logged it (with its traceback) and counted it

    def _publish(self, u: _Unit, outs: Iterable[Out] | None) -> None:
        tr = self._trace
        for key, msg in outs or ():
            if key == P.FETCH:
                self._fetches.put((u, msg))  # answered by the fetcher thread, not under the lock
            elif self.composed and self._local_targets(key):
                # The co-located nodes first (the critical path: the planner's answer goes out before the state is
                # even encoded), then the bus, in order per key.
                if tr is not None:
                    tr.mark("local", key, getattr(msg, "step", None))
                self._local_q.append((key, msg, u.pubs[key], u))
            else:
                u.pubs[key].put(msg)  # a KeyError here is a node publishing a key it did not declare

    def _deliver_local(self) -> None:
        """Deliver the queued outputs to the co-located nodes, each put on the bus right after they took it.

        Not once the queue is empty: nodes that feed each other (the sim and its tour) would otherwise run the
        whole tour before anything left the process. Such a chain holds the lock for as long as it goes on (a
        --fast closed loop in one process: the whole run), so every ``observe_every`` messages it does what the
        main loop cannot meanwhile (:meth:`_between_deliveries`); a stop or a failed node ends it."""
        q, n = self._local_q, 0
        while q:
            key, msg, pub, src = q.popleft()
            for t in self._local_targets(key):
                self._call(t, key, msg)
            try:
                pub.put(msg)
            except Exception:
                if self.stop.is_set():  # a stop closes the session under a running chain: it ends, nothing failed
                    q.clear()
                    return
                self._failed(src, "publish", key)
            n += 1
            if n % self.observe_every == 0 and self._between_deliveries():
                return

    def _between_deliveries(self) -> bool:
        """Within a chain: the observed inputs (a fast tour's view of the filters' progress, the planner's goals),
        the ticks that are due and the progress report. True when the chain must end."""
        _drain_rings(self._observers, self._call)
        if self.stop.is_set() or self._failing():
            return True
        now = time.monotonic()
        if now - self._t_tick >= self.tick_max_s or self._next_deadline() <= now:
            self._tick(now)
        self._report(now)
        return False

    def _next_deadline(self) -> float:
        return min((self._ask(u, "deadline", math.inf) for u in self.units if not u.finished), default=math.inf)

    def _tick(self, now: float) -> None:
        self._t_tick = now
        for u in self.units:
            if not u.finished:
                self._invoke(u, "tick", "", now)

    def _report(self, now: float) -> None:
        """Each node's progress line every ``report_s`` (when it changed)."""
        if now - self._t_report < self.report_s:
            return
        for i, u in enumerate(self.units):
            status = self._ask(u, "status", "")
            if status and status != self._last_status[i]:
                self.log.info("%s%s, %s", f"{u.name}: " if self.composed else "", status, self.bus.error_summary())
            self._last_status[i] = status
        self._t_report = now

    # -- the co-located nodes
    def _local_targets(self, key: str) -> list[_Unit]:
        t = self._targets.get(key)
        if t is None:
            t = self._targets[key] = [u for u in self.units if any(matches(p.key, key) for p in u.inputs)] \
                if self.composed else []
        return t

    def _is_local(self, key: str) -> bool:
        return bool(self._local_targets(key))

    def _published_here(self, pattern: str) -> bool:
        """Whether a co-located node publishes a key ``pattern`` matches (then the bus delivers only remote
        samples of it)."""
        return any(matches(pattern, k) or matches(k, pattern) for k in self._out_keys)

    # -- what comes from other threads (Zenoh callbacks, the fetcher)
    def _on_message(self, u: _Unit, key: str, msg: Any) -> None:
        with self.lock:
            self._call(u, key, msg)
            if self._chain_open.is_set():
                self._deliver_local()

    def _on_missed(self, u: _Unit, key: str, n: int) -> None:
        self._on_history(u, "on_missed", key, n)

    def _on_history(self, u: _Unit, hook: str, key: str, arg: Any) -> None:
        with self.lock:
            if not u.finished:
                self._invoke(u, hook, key, key, arg, time.monotonic())
            if self._chain_open.is_set():
                self._deliver_local()

    def _fetcher(self) -> None:
        """Answers the logics' :class:`~lmsim_zenoh.wire.protocol.Fetch` requests from the publishers'
        histories: each message is handed to the logic as an input of its key (one at a time, so live
        inputs interleave), then ``on_fetched`` says how many came."""
        while (item := self._fetches.get()) is not None:
            u, f = item
            msgs, res = fetch_answer(self.bus, f, self.log)
            for m in msgs:
                self._on_message(u, f.key, m)
            self._on_history(u, "on_fetched", f.key, res)


def _drain_rings(units: list[_Unit], take: Callable[[_Unit, str, Any], Any]) -> int:
    """Hand what the units' observed rings hold to ``take(unit, key, message)``; returns how many."""
    n = 0
    for u in units:
        for ring in u.rings:
            for key, msg in ring.drain():
                take(u, key, msg)
                n += 1
    return n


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
