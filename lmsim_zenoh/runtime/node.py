"""Declared node interfaces (as dora's node-hub): a node states its options, its input and output
keys and a step logic that knows nothing of Zenoh. Everything else is derived from that:

* ``lmsim <command>`` flags (:mod:`lmsim_zenoh.core.options`), the ``[node.options]`` tables of launch
  files and the argv the supervisor passes;
* the subscriptions and publishers the bus adapter (:mod:`lmsim_zenoh.runtime.adapter`) declares;
* the in-process wiring (:class:`LocalBus`), which drives the same logic by direct calls.

The logic contract: :class:`Logic` lists every part the runtimes use, :class:`LogicBase` has a default for
each. Every hook is called from one thread at a time with the current monotonic time; those that return
outputs return the messages to publish as ``(relative key, message)`` pairs::

    start(ctx, now)                 once, before the inputs are subscribed (ring buffers excepted)
    handle(key, msg, now)           one decoded input message
    tick(now)                       periodically (timeouts, real-time pacing); ``deadline()`` says when next
    on_missed(key, n, now)          n samples of input ``key`` were lost on the link and no cache had them
    on_fetched(key, fetched, now)   a history query answered (its messages came before, as inputs of ``key``)
    status()                        the periodic progress line
    close()                         once, when the node stops (flush files)

``finished`` (and ``exit_code``) end the node; ``linger_s``/``linger_quiet_s``: on stop, keep taking observed
inputs that long (until they go quiet that long). A logic asks for steps of a per-step key from its publisher's
history with the output ``(protocol.FETCH, protocol.Fetch(key, lo, hi))``: the steps come back as inputs of
``key``, then :meth:`Logic.on_fetched` (in-process nothing is ever lost: the answer is empty at once). A logic
need not subclass :class:`LogicBase`: the runtimes read every part through :func:`part`, which falls back on
the base class's default.

One exception policy (the adapter and :class:`LocalBus` alike): an exception raised by a hook (or while
publishing what it returned) is logged at error level with the node's name, the hook and the key, and a
traceback (:func:`logic_failed`), counted, and ends that node with exit status 1, as :meth:`LogicBase.fail`
does. A user mistake (:data:`USER_ERRORS`) raised by ``start()`` is the exception: it goes up to the command,
which reports it as one line (exit status 2).
"""

from __future__ import annotations

import logging
import math
import re
import socket
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

from lmsim_zenoh.core.config import ConfigError
from lmsim_zenoh.core.options import OptionError, UsageError
from lmsim_zenoh.wire import protocol as P

Out = tuple[str, Any]


def host_chunk() -> str:
    """This host's name as node tokens carry it (``lmsim/nodes/<name>/<host>/<pid>``)."""
    return re.sub(r"[^A-Za-z0-9_\-.]", "_", socket.gethostname()) or "host"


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
    store: int | None = None  # outputs: the steps kept on disk behind history/<key> (0: none; default: the
    # protocol's, DEFAULT_HISTORY for a key it says is stored, see protocol.stored)

    @property
    def latched(self) -> bool:
        return P.is_latched(self.key)

    @property
    def history(self) -> str:
        return "" if self.live else P.history_of(self.key)

    @property
    def stored_steps(self) -> int:
        """The steps an output's publisher keeps on disk (0: no on-disk history)."""
        if self.store is not None:
            return self.store
        return P.DEFAULT_HISTORY if P.stored(self.key) else 0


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
    """Every part of a logic that the runtimes use (see the module docstring); :class:`LogicBase` has the
    defaults, which a logic that does not subclass it gets through :func:`part`."""

    finished: bool
    exit_code: int
    linger_s: float
    linger_quiet_s: float

    def start(self, ctx: Context, now: float) -> Iterable[Out] | None: ...
    def handle(self, key: str, msg: Any, now: float) -> Iterable[Out] | None: ...
    def tick(self, now: float) -> Iterable[Out] | None: ...
    def deadline(self) -> float: ...
    def status(self) -> str: ...
    def close(self) -> None: ...
    def on_missed(self, key: str, n: int, now: float) -> Iterable[Out] | None: ...
    def on_fetched(self, key: str, fetched: P.Fetched, now: float) -> Iterable[Out] | None: ...


class LogicBase:
    """Defaults for every part of :class:`Logic`: a logic overrides what it needs."""

    finished = False
    exit_code = 0
    linger_s = 0.0  # on stop, keep taking observed inputs for up to this long ...
    linger_quiet_s = 0.0  # ... until none came for this long
    ctx: Context

    def start(self, ctx: Context, now: float) -> Iterable[Out]:
        self.ctx = ctx
        return ()

    def handle(self, key: str, msg: Any, now: float) -> Iterable[Out]:
        return ()

    def tick(self, now: float) -> Iterable[Out]:
        return ()

    def deadline(self) -> float:
        return math.inf

    def status(self) -> str:
        return ""

    def close(self) -> None:
        """Called once when the node stops (flush files, final drawing)."""

    def on_missed(self, key: str, n: int, now: float) -> Iterable[Out]:
        """``n`` samples of input ``key`` were lost on the link and no cache still had them (a link closed
        under back-pressure, a cut): what follows them may be asked of the history (a ``Fetch`` output)."""
        return ()

    def on_fetched(self, key: str, fetched: P.Fetched, now: float) -> Iterable[Out]:
        """The answer to this logic's ``(FETCH, Fetch(key, lo, hi))``: ``fetched.count`` of the steps came, as
        inputs of ``key`` handed over before this call."""
        return ()

    def fail(self, msg: str) -> tuple[Out, ...]:
        """End the node with exit status 1 and one error line."""
        self.ctx.log.error("%s", msg)
        self.finished, self.exit_code = True, 1
        return ()


HOOKS = ("start", "handle", "tick", "deadline", "status", "close", "on_missed", "on_fetched")
ATTRIBUTES = ("finished", "exit_code", "linger_s", "linger_quiet_s")
_DEFAULTS = {name: getattr(LogicBase, name) for name in HOOKS + ATTRIBUTES}
_ABSENT = object()


def part(logic: Any, name: str) -> Any:
    """``logic.<name>`` for a hook or attribute of :class:`Logic`, or :class:`LogicBase`'s default when the logic
    does not have it (one that does not subclass LogicBase): the one place the runtimes fill in a missing part."""
    default = _DEFAULTS.get(name, _ABSENT)
    if default is _ABSENT:
        raise AttributeError(f"{name!r} is not part of the logic contract")
    v = getattr(logic, name, _ABSENT)
    if v is not _ABSENT:
        return v
    return default.__get__(logic) if callable(default) else default


class LogicHooks:
    """A logic's hooks bound once (the runtimes call them for every message), defaults filled in by :func:`part`;
    ``finished``, ``exit_code``, ``linger_s`` and ``linger_quiet_s`` are read from the logic at each use."""

    __slots__ = ("logic", *HOOKS)

    def __init__(self, logic: Any) -> None:
        self.logic = logic
        for name in HOOKS:
            setattr(self, name, part(logic, name))

    @property
    def finished(self) -> bool:
        return bool(part(self.logic, "finished"))

    @property
    def exit_code(self) -> int:
        return int(part(self.logic, "exit_code") or 0)

    @property
    def linger_s(self) -> float:
        return float(part(self.logic, "linger_s"))

    @property
    def linger_quiet_s(self) -> float:
        return float(part(self.logic, "linger_quiet_s"))


# A user mistake (a bad option, a missing file, a port in use) raised by a logic's start(): the command reports it
# as one line with exit status 2 (lmsim_zenoh.cli), not as a failed node.
USER_ERRORS: tuple[type[BaseException], ...] = (UsageError, ConfigError, OptionError, FileNotFoundError)


def logic_failed(log: logging.Logger, node: str, hook: str, key: str = "") -> None:
    """The one exception policy of the runtimes, called in the ``except`` block of a hook that raised: one error
    line with the node, the hook, the key and the traceback. The caller counts it and ends the node (exit 1)."""
    log.error("node %s: %s(%s) raised; the node stops (exit status 1)", node, hook, key, exc_info=True)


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


def robot_option(opts: Any) -> int:
    """The fleet robot a node's options say it serves (their ``robot`` field; 0 without one)."""
    return int(getattr(opts, "robot", 0) or 0)


def check_robot(robot: int) -> None:
    """A node's ``--robot``: a fleet robot's id (ValueError, a usage error, otherwise)."""
    if isinstance(robot, bool) or not isinstance(robot, int) or not 0 <= robot <= P.MAX_ROBOT:
        raise ValueError(f"--robot must be an integer in [0, {P.MAX_ROBOT}], got {robot!r}")


def robot_ports(ports: Iterable[Port], robot: int) -> tuple[Port, ...]:
    """``ports`` on robot ``robot``'s keys (:func:`lmsim_zenoh.wire.protocol.robot_key`; robot 0: unchanged)."""
    return tuple(ports) if not robot else tuple(replace(p, key=P.robot_key(p.key, robot)) for p in ports)


class _RobotContext:
    """A context as a robot's logic sees it: its keys without the robot prefix."""

    def __init__(self, ctx: Any, logic: RobotLogic) -> None:
        self._ctx, self._rl = ctx, logic
        self.log = ctx.log

    def matched(self, key: str) -> bool:
        return self._ctx.matched(P.robot_key(key, self._rl.robot))

    def warn(self, topic: str, msg: str) -> None:
        self._ctx.warn(topic, msg)

    def decode_errors(self) -> dict[str, int]:
        return {self._rl.local_key(k): n for k, n in self._ctx.decode_errors().items()}

    def __getattr__(self, name: str) -> Any:
        return getattr(self._ctx, name)


class RobotLogic:
    """A node's logic serving fleet robot ``robot`` >= 1: the logic keeps speaking today's keys (``sim/meas``);
    this maps its per-robot inputs, outputs and history fetches to and from ``robot/<id>/...`` (the protocol's
    PER_ROBOT table), so no node needs to know about fleets. The runtimes wrap a logic in it when its
    NodeDef's ``robot(options)`` is not 0 (:meth:`NodeDef.make_logic`)."""

    def __init__(self, logic: Any, robot: int) -> None:
        self.logic, self.robot = logic, robot
        self._prefix = f"{P.ROBOT}/{robot}/"
        self._h = LogicHooks(logic)

    finished = property(lambda self: self._h.finished)
    exit_code = property(lambda self: self._h.exit_code)
    linger_s = property(lambda self: self._h.linger_s)
    linger_quiet_s = property(lambda self: self._h.linger_quiet_s)

    def local_key(self, key: str) -> str:
        return key[len(self._prefix):] if key.startswith(self._prefix) else key

    def _out(self, outs: Iterable[Out] | None) -> list[Out]:
        r = self.robot
        return [(k, replace(m, key=P.robot_key(m.key, r))) if k == P.FETCH else (P.robot_key(k, r), m)
                for k, m in outs or ()]

    def start(self, ctx: Any, now: float) -> list[Out]:
        return self._out(self._h.start(_RobotContext(ctx, self), now))

    def handle(self, key: str, msg: Any, now: float) -> list[Out]:
        return self._out(self._h.handle(self.local_key(key), msg, now))

    def tick(self, now: float) -> list[Out]:
        return self._out(self._h.tick(now))

    def deadline(self) -> float:
        return self._h.deadline()

    def status(self) -> str:
        return self._h.status()

    def close(self) -> None:
        self._h.close()

    def on_missed(self, key: str, n: int, now: float) -> list[Out]:
        return self._out(self._h.on_missed(self.local_key(key), n, now))

    def on_fetched(self, key: str, fetched: P.Fetched, now: float) -> list[Out]:
        return self._out(self._h.on_fetched(self.local_key(key), fetched, now))


@dataclass(frozen=True)
class NodeDef:
    """Everything that defines a node kind. ``inputs``/``outputs`` may depend on the options
    (the filter node's state keys are named by its options). ``robot``: the fleet robot the options say the
    node serves, declared by the nodes that serve one (``robot=robot_option``: their ``--robot``); for robot
    k >= 1 the runtimes put its per-robot ports on ``robot/<k>/...`` (:meth:`wire_inputs`,
    :meth:`wire_outputs`, :meth:`make_logic`, :class:`RobotLogic`). Not derived from any option named
    ``robot``: the dataset node's ``--robot`` is a subject of the recording, played under today's keys."""

    command: str
    summary: str
    options: type
    inputs: Callable[[Any], tuple[Port, ...]]
    outputs: Callable[[Any], tuple[Port, ...]]
    make: Callable[[Any], Any]  # options -> logic
    name: Callable[[Any], str] = field(default=lambda o: "")  # default liveliness name from the options
    options_for: Callable[[list[str] | dict[str, Any]], type] | None = None  # options type from argv / table
    one_shot: bool = False  # a command that asks once and ends (lmsim goal): see Tool.one_shot
    robot: Callable[[Any], int] = field(default=lambda o: 0)

    def options_type(self, given: list[str] | dict[str, Any] | None = None) -> type:
        return self.options_for(given or []) if self.options_for is not None else self.options

    def wire_inputs(self, opts: Any) -> tuple[Port, ...]:
        """The input ports on the bus: on the node's robot's keys."""
        return robot_ports(self.inputs(opts), self.robot(opts))

    def wire_outputs(self, opts: Any) -> tuple[Port, ...]:
        return robot_ports(self.outputs(opts), self.robot(opts))

    def make_logic(self, opts: Any) -> Any:
        """The logic, speaking the node's robot's keys (:class:`RobotLogic` for a robot >= 1)."""
        logic, robot = self.make(opts), self.robot(opts)
        return RobotLogic(logic, robot) if robot else logic

    def default_name(self, opts: Any) -> str:
        """The liveliness name without a ``--name``: robot k's nodes are ``robot<k>.<name>``."""
        name, robot = self.name(opts) or self.command, self.robot(opts)
        return f"{P.ROBOT}{robot}.{name}" if robot else name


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
    one_shot: bool = False  # asks the bus once and ends (nodes, echo, goal): a refused connection fails at once
    bus_flags: bool = True  # takes the Zenoh flags (not batch: its runs have routers of their own; not configs)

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


class _LocalNode:
    """One logic on a :class:`LocalBus`: its hooks, inputs and context, and whether one of its hooks raised."""

    __slots__ = ("logic", "hooks", "ports", "ctx", "failed")

    def __init__(self, logic: Any, ports: tuple[Port, ...], ctx: _LocalContext) -> None:
        self.logic, self.hooks, self.ports, self.ctx, self.failed = logic, LogicHooks(logic), ports, ctx, False

    @property
    def finished(self) -> bool:
        return self.failed or self.hooks.finished

    @property
    def exit_code(self) -> int:
        return 1 if self.failed else self.hooks.exit_code


class LocalBus:
    """Several node logics wired by direct calls in one process, no Zenoh and no serialisation.

    Messages are delivered in publication order (a FIFO, not recursion), each to every logic whose
    inputs match its key; latched keys are kept and given to logics added later. ``clock`` is the
    time the logics see: by default a counter, so runs are deterministic, that moves 1 us per call
    and ``idle_s`` per round of ticks in which nothing was published (what a logic waits for by the
    clock, e.g. the planner's kick-off without a grid, comes after a bounded number of rounds).

    A hook that raises ends its node with exit status 1 (see the module docstring): :meth:`run` goes on
    with the others, :meth:`failed` lists it and ``errors`` counts the exceptions per node.
    """

    def __init__(self, clock: Callable[[], float] | None = None, idle_s: float = 0.01) -> None:
        self._nodes: list[_LocalNode] = []
        # key, message, and the one node it is for (the answer to its Fetch) or None (a publication)
        self._queue: deque[tuple[str, Any, _LocalNode | None]] = deque()
        self._latched: dict[str, Any] = {}
        self._t = 0.0
        self._clock = clock
        self._idle_s = idle_s
        self._routes: dict[str, tuple[list[_LocalNode], bool]] = {}  # key -> (nodes it goes to, latched)
        self.published: dict[str, int] = {}
        self.taps: list[Callable[[str, Any], None]] = []  # see every message (recorders)
        self.errors: Counter[str] = Counter()  # exceptions raised by the logics' hooks, per node name

    def now(self) -> float:
        if self._clock is not None:
            return self._clock()
        self._t += 1e-6
        return self._t

    def add(self, logic: Any, inputs: Iterable[Port], name: str = "node") -> Any:
        nd = _LocalNode(logic, tuple(inputs), _LocalContext(name, logging.getLogger(f"lmsim.{name}")))
        self._nodes.append(nd)
        self._routes.clear()
        try:
            self._emit(nd.hooks.start(nd.ctx, self.now()), nd)
        except USER_ERRORS:
            raise  # a user mistake: reported by the command as one line
        except Exception:
            self._failed(nd, "start", "")
        for key, msg in list(self._latched.items()):
            if any(matches(p.key, key) for p in nd.ports):
                self._call(nd, "handle", key, key, msg, self.now())
        return logic

    def add_node(self, nd: NodeDef, opts: Any) -> Any:
        return self.add(nd.make_logic(opts), nd.wire_inputs(opts), nd.default_name(opts))

    def _call(self, nd: _LocalNode, hook: str, key: str, *args: Any) -> None:
        """Call hook ``hook`` of ``nd`` (about input ``key``) and queue its outputs; an exception ends the node."""
        if nd.failed:
            return
        try:
            self._emit(getattr(nd.hooks, hook)(*args), nd)
        except Exception:
            self._failed(nd, hook, key)

    def _failed(self, nd: _LocalNode, hook: str, key: str) -> None:
        logic_failed(nd.ctx.log, nd.ctx.name, hook, key)
        self.errors[nd.ctx.name] += 1
        nd.failed = True

    def _emit(self, outs: Iterable[Out] | None, source: _LocalNode) -> None:
        for key, msg in outs or ():
            if key == P.FETCH:
                # Nothing is ever lost in-process, so there is no history to ask: say it holds nothing.
                self._queue.append((msg.key, P.Fetched(msg.lo, msg.hi, 0), source))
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
            if all(nd.finished for nd in self._nodes):
                return
            for nd in self._nodes:
                if not nd.finished:
                    self._call(nd, "tick", "", self.now())
            if not self._queue:
                idle += 1
                self._t += self._idle_s

    def _route(self, key: str) -> tuple[list[_LocalNode], bool]:
        """The nodes whose inputs match ``key`` (in the order they were added), worked out once per key."""
        r = self._routes.get(key)
        if r is None:
            r = self._routes[key] = ([nd for nd in self._nodes if any(matches(p.key, key) for p in nd.ports)],
                                     P.is_latched(key))
        return r

    def _deliver(self, key: str, msg: Any, target: _LocalNode | None = None) -> None:
        if target is not None:  # the answer to a node's Fetch (not a publication)
            if not target.finished:
                self._call(target, "on_fetched", key, key, msg, self.now())
            return
        self.published[key] = self.published.get(key, 0) + 1
        nodes, latched = self._route(key)
        if latched:
            self._latched[key] = msg
        for tap in self.taps:
            tap(key, msg)
        for nd in nodes:
            if not nd.finished:
                self._call(nd, "handle", key, key, msg, self.now())

    def failed(self) -> list[tuple[str, int]]:
        """The logics that ended with a non-zero exit status (a hook that raised: 1), as (name, status)."""
        return [(nd.ctx.name, nd.exit_code) for nd in self._nodes if nd.finished and nd.exit_code]

    def close(self) -> None:
        """Close every logic (each once; one that raises is logged and counted as any hook)."""
        for nd in self._nodes:
            try:
                nd.hooks.close()
            except Exception:
                self._failed(nd, "close", "")
