"""Declared node interfaces (as dora's node-hub): a node states its options, its input and output
keys and a step logic that knows nothing of Zenoh. Everything else is derived from that:

* ``lmsim <command>`` flags (:mod:`lmsim_zenoh.core.options`), the ``[node.options]`` tables of launch
  files and the argv the supervisor passes;
* the subscriptions and publishers the bus adapter (:mod:`lmsim_zenoh.runtime.adapter`) declares;
* the in-process wiring (:class:`LocalBus`), which drives the same logic by direct calls.

A logic object has three entry points, all called from one thread at a time with the current
monotonic time; each returns the messages to publish as ``(relative key, message)`` pairs::

    start(ctx, now)            once, before the inputs are subscribed (ring buffers excepted)
    handle(key, msg, now)      one decoded input message
    tick(now)                  periodically (timeouts, real-time pacing); ``deadline()`` says when next

``finished`` (and ``exit_code``) end the node; ``status()`` is its periodic progress line.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Protocol

from lmsim_zenoh.wire import protocol as P

Out = tuple[str, Any]


@dataclass(frozen=True)
class Port:
    """One input or output key of a node (relative to the namespace; inputs may be wildcards).

    ``observe``: an input delivered through a ring buffer read by the node's own thread, so a slow
    node never pushes back on the publishers (the viewer); it may lose the oldest samples instead.
    Latched-ness comes from the protocol's key table.
    """

    key: str
    observe: bool = False
    live: bool = False  # an input that does not ask for the key's history (what comes from now on)
    cache: int | None = None  # outputs of a key with history: samples kept for late joiners (default 1 or
    # DEFAULT_HISTORY, by the key's history kind)
    keep: int = 20_000  # observed inputs: the newest samples the ring holds between two reads
    newest: bool = False  # observed inputs: only the newest valid message of each key per read is decoded and
    # handed over (a node that needs to know where a stream is, not every message: a --fast tour's pacing)

    @property
    def latched(self) -> bool:
        return P.is_latched(self.key)

    @property
    def history(self) -> str:
        return "" if self.live else P.history_of(self.key)


class Context(Protocol):
    """What a logic may ask of whatever runs it (the bus adapter or :class:`LocalBus`)."""

    log: logging.Logger

    def matched(self, key: str) -> bool:
        """Whether some subscriber listens on output ``key`` (always true in-process)."""

    def warn(self, topic: str, msg: str) -> None:
        """A warning rate-limited per topic."""

    def decode_errors(self) -> dict[str, int]:
        """Malformed payloads dropped so far, per key."""


class Logic(Protocol):
    finished: bool
    exit_code: int

    def start(self, ctx: Context, now: float) -> Iterable[Out]: ...
    def handle(self, key: str, msg: Any, now: float) -> Iterable[Out]: ...
    def tick(self, now: float) -> Iterable[Out]: ...
    def deadline(self) -> float: ...
    def status(self) -> str: ...


class LogicBase:
    """Defaults for the optional parts of :class:`Logic`."""

    finished = False
    exit_code = 0
    ctx: Context

    def start(self, ctx: Context, now: float) -> Iterable[Out]:
        self.ctx = ctx
        return ()

    def tick(self, now: float) -> Iterable[Out]:
        return ()

    def deadline(self) -> float:
        return math.inf

    def status(self) -> str:
        return ""

    def close(self) -> None:
        """Called once when the node stops (flush files, final drawing)."""

    def fail(self, msg: str) -> tuple[Out, ...]:
        """End the node with exit status 1 and one error line."""
        self.ctx.log.error("%s", msg)
        self.finished, self.exit_code = True, 1
        return ()


@dataclass(frozen=True)
class NodeDef:
    """Everything that defines a node kind. ``inputs``/``outputs`` may depend on the options
    (the filter node's state keys are named by its options)."""

    command: str
    summary: str
    options: type
    inputs: Callable[[Any], tuple[Port, ...]]
    outputs: Callable[[Any], tuple[Port, ...]]
    make: Callable[[Any], Any]  # options -> logic
    name: Callable[[Any], str] = field(default=lambda o: "")  # default liveliness name from the options
    options_for: Callable[[list[str] | dict[str, Any]], type] | None = None  # options type from argv / table

    def options_type(self, given: list[str] | dict[str, Any] | None = None) -> type:
        return self.options_for(given or []) if self.options_for is not None else self.options


@dataclass(frozen=True)
class Tool:
    """A command that is not a pipeline node (the supervisor, the router, echo, ...): declared options
    and a ``run(options, bus_config) -> exit status``; ``stop_deadline``: the seconds it may take to stop
    after a stop signal, if it needs more than a node (see :mod:`lmsim_zenoh.runtime.session`)."""

    command: str
    summary: str
    options: type
    run: Callable[[Any, Any], int]
    stop_deadline: float | None = None

    def options_type(self, given: list[str] | dict[str, Any] | None = None) -> type:
        return self.options


def matches(pattern: str, key: str) -> bool:
    """Key-expression match for the patterns nodes declare: ``*`` is one chunk, ``**`` any chunks."""
    return _match(pattern.split("/"), key.split("/"))


def _match(p: list[str], k: list[str]) -> bool:
    if not p:
        return not k
    if p[0] == "**":
        return any(_match(p[1:], k[i:]) for i in range(len(k) + 1))
    if not k:
        return False
    return (p[0] == "*" or p[0] == k[0]) and _match(p[1:], k[1:])


class RateLimitedLog:
    """Logs one line per key at most every ``period`` seconds, with the count suppressed meanwhile."""

    def __init__(self, logger: logging.Logger, period: float = 5.0) -> None:
        self._log = logger
        self._period = period
        self._last: dict[str, float] = {}
        self._suppressed: Counter[str] = Counter()
        self._lock = threading.Lock()

    def warning(self, key: str, msg: str) -> None:
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(key, -1e9) < self._period:
                self._suppressed[key] += 1
                return
            self._last[key] = now
            n = self._suppressed.pop(key, 0)
        self._log.warning("%s%s", msg, f" (+{n} similar suppressed)" if n else "")


class _LocalContext:
    def __init__(self, name: str, log: logging.Logger) -> None:
        self.name, self.log = name, log
        self._warnings = RateLimitedLog(log)

    def matched(self, key: str) -> bool:
        return True

    def warn(self, topic: str, msg: str) -> None:
        self._warnings.warning(topic, msg)

    def decode_errors(self) -> dict[str, int]:
        return {}  # nothing is decoded in-process


class LocalBus:
    """Several node logics wired by direct calls in one process, no Zenoh and no serialisation.

    Messages are delivered in publication order (a FIFO, not recursion), each to every logic whose
    inputs match its key; latched keys are kept and given to logics added later. ``clock`` is the
    time the logics see: by default a counter, so runs are deterministic, that moves 1 us per call
    and ``idle_s`` per round of ticks in which nothing was published (what a logic waits for by the
    clock, e.g. the planner's kick-off without a grid, comes after a bounded number of rounds).
    """

    def __init__(self, clock: Callable[[], float] | None = None, idle_s: float = 0.01) -> None:
        self._nodes: list[tuple[Any, tuple[Port, ...], _LocalContext]] = []
        self._queue: deque[tuple[str, Any, Any]] = deque()  # key, message, the one logic it is for (or None)
        self._latched: dict[str, Any] = {}
        self._t = 0.0
        self._clock = clock
        self._idle_s = idle_s
        self._routes: dict[str, tuple[list[Any], bool]] = {}  # key -> (logics it goes to, latched)
        self.published: dict[str, int] = {}
        self.taps: list[Callable[[str, Any], None]] = []  # see every message (recorders)

    def now(self) -> float:
        if self._clock is not None:
            return self._clock()
        self._t += 1e-6
        return self._t

    def add(self, logic: Any, inputs: Iterable[Port], name: str = "node") -> Any:
        ports = tuple(inputs)
        ctx = _LocalContext(name, logging.getLogger(f"lmsim.{name}"))
        self._nodes.append((logic, ports, ctx))
        self._routes.clear()
        self._emit(logic.start(ctx, self.now()), logic)
        for key, msg in list(self._latched.items()):
            if any(matches(p.key, key) for p in ports):
                self._emit(logic.handle(key, msg, self.now()), logic)
        return logic

    def add_node(self, nd: NodeDef, opts: Any) -> Any:
        return self.add(nd.make(opts), nd.inputs(opts), nd.command)

    def _emit(self, outs: Iterable[Out] | None, source: Any) -> None:
        for key, msg in outs or ():
            if key == P.FETCH:
                # Nothing is ever lost in-process, so there is no history to ask: say it holds nothing.
                self._queue.append((f"{P.FETCHED}/{msg.key}", P.Fetched(msg.lo, msg.hi, 0), source))
            else:
                self._queue.append((key, msg, None))

    def run(self, until: Callable[[], bool] | None = None, max_ticks: int = 1_000_000) -> None:
        """Deliver queued messages and tick every logic until all finished, ``until()`` holds, or
        nothing is left to do (no message queued and ticks produce none ``max_ticks`` times)."""
        idle = 0
        while idle < max_ticks:
            if until is not None and until():
                return
            if self._queue:
                idle = 0
                self._deliver(*self._queue.popleft())
                continue
            if all(lg.finished for lg, _, _ in self._nodes):
                return
            for lg, _, _ in self._nodes:
                if not lg.finished:
                    self._emit(lg.tick(self.now()), lg)
            if not self._queue:
                idle += 1
                self._t += self._idle_s

    def _route(self, key: str) -> tuple[list[Any], bool]:
        """The logics whose inputs match ``key`` (in the order they were added), worked out once per key."""
        r = self._routes.get(key)
        if r is None:
            r = self._routes[key] = ([lg for lg, ports, _ in self._nodes if any(matches(p.key, key) for p in ports)],
                                     P.is_latched(key))
        return r

    def _deliver(self, key: str, msg: Any, target: Any = None) -> None:
        if target is not None:  # an answer to one logic (not a publication)
            if not target.finished:
                self._emit(target.handle(key, msg, self.now()), target)
            return
        self.published[key] = self.published.get(key, 0) + 1
        logics, latched = self._route(key)
        if latched:
            self._latched[key] = msg
        for tap in self.taps:
            tap(key, msg)
        for lg in logics:
            if not lg.finished:
                self._emit(lg.handle(key, msg, self.now()), lg)

    def failed(self) -> list[tuple[str, int]]:
        """The logics that ended with a non-zero exit status, as (name, status)."""
        return [(ctx.name, int(lg.exit_code)) for lg, _, ctx in self._nodes if lg.finished and lg.exit_code]

    def close(self) -> None:
        for lg, _, _ in self._nodes:
            close = getattr(lg, "close", None)
            if close is not None:
                close()
