"""The node runtime (lmsim_zenoh.runtime.adapter.NodeRuntime) on a fake bus, no Zenoh: the order of a chain of
direct calls (as LocalBus), the ticks, deadlines and progress lines that run within a long chain, the one
exception policy (also LocalBus's), the history events as methods, and logics that do not subclass LogicBase."""

from __future__ import annotations

import logging
import math
import threading
from collections import Counter, deque
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import pytest
from conftest import wait_for

from lmsim_zenoh.core.options import UsageError
from lmsim_zenoh.runtime.adapter import NodeRuntime
from lmsim_zenoh.runtime.node import LocalBus, LogicBase, NodeDef, Port, part
from lmsim_zenoh.wire import protocol as P

PING, PONG, IN = "t/ping", "t/pong", "t/in"


@dataclass(frozen=True)
class M:
    step: int


class FakePub:
    def __init__(self, bus: FakeBus, key: str) -> None:
        self.bus, self.key = bus, key

    def put(self, msg: Any) -> None:
        self.bus.puts.append((self.key, msg))

    def matched(self) -> bool:
        return True


class FakeRing:
    def __init__(self) -> None:
        self.items: deque[tuple[str, Any]] = deque()

    def drain(self, limit: int = 1_000_000) -> list[tuple[str, Any]]:
        out = list(self.items)
        self.items.clear()
        return out


class FakeBus:
    """What the runtime asks of a bus, recorded in memory: puts, subscriptions (their handlers, to call from a
    test's thread as Zenoh would), rings, the liveliness watch, announcements; ``fetch`` answers from
    ``history``."""

    trace = None

    def __init__(self, history: dict[str, list[Any]] | None = None) -> None:
        self.puts: list[tuple[str, Any]] = []
        self.subs: dict[str, SimpleNamespace] = {}
        self.rings: dict[str, FakeRing] = {}
        self.watchers: list[Any] = []
        self.announced: list[Any] = []
        self.fetched: list[P.Fetch] = []
        self.history = history or {}
        self.warnings: list[tuple[str, str]] = []
        self.stats = SimpleNamespace(decode_errors=Counter())
        self.subscribed = threading.Event()

    def publisher(self, key: str, *, latched: bool = False, history: str = "", cache: int | None = None,
                  store: int = 0) -> FakePub:
        return FakePub(self, key)

    def subscribe(self, key: str, handler, *, latched: bool = False, history: str = "", on_miss=None,
                  remote_only: bool = False) -> None:
        self.subs[key] = SimpleNamespace(handler=handler, on_miss=on_miss, remote_only=remote_only)

    def subscribe_ring(self, key: str, capacity: int = 20_000, newest: bool = False) -> FakeRing:
        ring = self.rings[key] = FakeRing()
        return ring

    def watch_nodes(self, on_change) -> None:
        self.watchers.append(on_change)

    def announce(self, names: list[str] | None = None) -> None:
        self.announced.append(names)
        self.subscribed.set()

    def fetch(self, f: P.Fetch) -> list[Any]:
        self.fetched.append(f)
        return [m for m in self.history.get(f.key, []) if f.lo <= m.step <= f.hi]

    def warn(self, topic: str, msg: str) -> None:
        self.warnings.append((topic, msg))

    def error_summary(self) -> str:
        return "no malformed payloads"


def node(command: str, logic: Any, inputs: tuple[Port, ...] = (), outputs: tuple[Port, ...] = ()) -> NodeDef:
    return NodeDef(command, command, object, lambda o: inputs, lambda o: outputs, lambda o: logic)


class Ping(LogicBase):
    """Sends ping 1, and ping k+1 for each pong k, up to ``n``; records its ticks and says where it is."""

    def __init__(self, n: int, always_due: bool = False) -> None:
        self.n, self.k, self.always_due = n, 0, always_due
        self.ticks: list[int] = []
        self.closed = 0

    def start(self, ctx, now):
        super().start(ctx, now)
        self.k = 1
        return [(PING, M(1))]

    def handle(self, key, msg, now):
        if msg.step >= self.n:
            self.finished = True
            return []
        self.k = msg.step + 1
        return [(PING, M(self.k))]

    def tick(self, now):
        self.ticks.append(self.k)
        return []

    def deadline(self):
        return 0.0 if self.always_due else math.inf

    def status(self):
        return f"ping at {self.k}"

    def close(self):
        self.closed += 1


class Pong(LogicBase):
    """Answers ping k with pong k; finished at ping ``n``; ``fail_at``: raises there."""

    def __init__(self, n: int, fail_at: int | None = None) -> None:
        self.n, self.fail_at, self.closed = n, fail_at, 0

    def handle(self, key, msg, now):
        if msg.step == self.fail_at:
            raise ValueError(f"pong cannot take ping {msg.step}")
        self.finished = msg.step >= self.n
        return [(PONG, M(msg.step))]

    def close(self):
        self.closed += 1


def ping_pong(n: int, fail_at: int | None = None, always_due: bool = False):
    ping, pong = Ping(n, always_due), Pong(n, fail_at)
    members = [(node("ping", ping, (Port(PONG),), (Port(PING),)), None, None),
               (node("pong", pong, (Port(PING),), (Port(PONG),)), None, None)]
    return ping, pong, members


def expected(n: int) -> list[tuple[str, Any]]:
    return [(k, M(s)) for s in range(1, n + 1) for k in (PING, PONG)]


def test_a_composed_chain_delivers_in_publication_order_as_localbus():
    ping, pong, members = ping_pong(500)
    bus = FakeBus()
    assert NodeRuntime(members, signals=False).run(bus) == 0
    assert bus.puts == expected(500)
    assert bus.announced == [["ping", "pong"]]
    assert bus.subs[PING].remote_only and bus.subs[PONG].remote_only  # delivered by direct calls, not twice
    assert ping.closed == pong.closed == 1
    local, seen = LocalBus(), []
    local.taps.append(lambda k, m: seen.append((k, m)))
    lp, lq, _ = ping_pong(500)
    local.add(lp, (Port(PONG),), "ping")
    local.add(lq, (Port(PING),), "pong")
    local.run()
    assert seen == bus.puts


def test_a_long_chain_ticks_and_reports_while_it_runs(caplog):
    """The whole run is one chain of direct calls (as a --fast closed loop in one process): the logics are ticked
    and the progress line printed within it, and the order of the messages is the same as without."""
    caplog.set_level(logging.INFO, logger="lmsim")
    n = 2000
    ping, _, members = ping_pong(n)
    bus = FakeBus()
    assert NodeRuntime(members, report_s=0.0, tick_max_s=0.0, signals=False).run(bus) == 0
    assert bus.puts == expected(n)
    assert ping.ticks and min(ping.ticks) < n // 2, "no tick within the chain"
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("ping: ping at ")]
    steps = [int(ln.split()[3].rstrip(",")) for ln in lines]
    assert steps and min(steps) < n // 2, lines[:3]


def test_a_due_deadline_ticks_within_a_chain():
    ping, _, members = ping_pong(1000, always_due=True)
    bus = FakeBus()
    assert NodeRuntime(members, signals=False).run(bus) == 0  # default tick_max_s and report_s
    assert bus.puts == expected(1000)
    assert ping.ticks and min(ping.ticks) < 500


def test_an_exception_in_a_chain_ends_the_node_with_exit_1_logged_with_node_and_key(caplog):
    caplog.set_level(logging.INFO, logger="lmsim")
    ping, pong, members = ping_pong(500, fail_at=5)
    bus = FakeBus()
    rt = NodeRuntime(members, signals=False)
    assert rt.run(bus) == 1
    assert rt.errors == {"pong": 1}
    assert bus.puts == expected(4) + [(PING, M(5))]  # nothing after the failure, what came before went out
    err = [r for r in caplog.records if r.levelno == logging.ERROR]
    assert len(err) == 1 and "node pong: handle(t/ping) raised" in err[0].getMessage()
    assert err[0].exc_info is not None and "pong cannot take ping 5" in str(err[0].exc_info[1])
    assert ping.closed == pong.closed == 1  # both closed
    assert "logic exceptions: pong=1" in caplog.records[-1].getMessage()


class Sink(LogicBase):
    """Takes ``t/in``; raises on a message of step < 0."""

    def __init__(self) -> None:
        self.got: list[int] = []

    def handle(self, key, msg, now):
        if msg.step < 0:
            raise RuntimeError("negative step")
        self.got.append(msg.step)
        return []


def run_in_thread(rt: NodeRuntime, bus: FakeBus):
    out: dict[str, Any] = {}

    def target() -> None:
        try:
            out["rc"] = rt.run(bus)
        except BaseException as e:
            out["exc"] = e

    t = threading.Thread(target=target, daemon=True)
    t.start()
    assert bus.subscribed.wait(10), "the runtime did not subscribe"
    return t, out


def test_an_exception_on_a_callback_thread_ends_the_process_with_exit_1(caplog):
    """An input on another thread (a Zenoh callback) whose logic raises: no longer swallowed, the node stops."""
    sink = Sink()
    bus = FakeBus()
    rt = NodeRuntime([(node("sink", sink, (Port(IN),)), None, None)], signals=False)
    t, out = run_in_thread(rt, bus)
    bus.subs[IN].handler(IN, M(1))
    bus.subs[IN].handler(IN, M(-1))  # raises in the logic, caught by the runtime
    bus.subs[IN].handler(IN, M(2))  # the node has stopped: not taken
    t.join(10)
    assert not t.is_alive() and out == {"rc": 1}
    assert sink.got == [1] and rt.errors == {"sink": 1}
    assert any("node sink: handle(t/in) raised" in r.getMessage() and r.exc_info for r in caplog.records)


def test_a_failure_outside_the_logics_reported_by_the_bus_ends_the_process():
    bus = FakeBus()
    rt = NodeRuntime([(node("sink", Sink(), (Port(IN),)), None, None)], signals=False)
    t, out = run_in_thread(rt, bus)
    bus.on_handler_error(IN)  # what Bus does after logging an exception out of a handler
    t.join(10)
    assert not t.is_alive() and out == {"rc": 1}


class Raises(LogicBase):
    def __init__(self, hook: str, exc: type[Exception] = ValueError) -> None:
        self.hook, self.exc, self.closed = hook, exc, 0

    def _maybe(self, hook: str) -> None:
        if hook == self.hook:
            raise self.exc(f"{hook} failed")

    def start(self, ctx, now):
        super().start(ctx, now)
        self._maybe("start")
        return []

    def tick(self, now):
        self._maybe("tick")
        return []

    def deadline(self):
        self._maybe("deadline")
        return math.inf

    def status(self):
        self._maybe("status")
        return "ok"

    def close(self):
        self.closed += 1
        self._maybe("close")


@pytest.mark.parametrize("hook", ["start", "tick", "deadline", "status"])
def test_every_hook_follows_the_one_policy(hook, caplog):
    lg = Raises(hook)
    rt = NodeRuntime([(node("x", lg), None, None)], report_s=0.0, tick_max_s=0.01, signals=False)
    bus = FakeBus()
    t, out = run_in_thread(rt, bus)
    t.join(10)
    assert not t.is_alive() and out == {"rc": 1}, out
    assert rt.errors == {"x": 1} and lg.closed == 1
    assert any(f"node x: {hook}() raised" in r.getMessage() and r.exc_info for r in caplog.records)


def test_an_exception_in_close_is_counted_and_fails_the_process(caplog):
    lg = Raises("close")
    lg.finished = True
    rt = NodeRuntime([(node("x", lg), None, None)], signals=False)
    assert rt.run(FakeBus()) == 1 and rt.errors == {"x": 1}
    assert any("node x: close() raised" in r.getMessage() for r in caplog.records)


def test_a_user_mistake_in_start_goes_up_to_the_command():
    with pytest.raises(UsageError):
        NodeRuntime([(node("x", Raises("start", UsageError)), None, None)], signals=False).run(FakeBus())
    bus = LocalBus()
    with pytest.raises(UsageError):
        bus.add(Raises("start", UsageError), (), "x")


class Historian(LogicBase):
    """Asks the history for steps 1..3 of sim/meas at start; records its inputs and the history events."""

    def __init__(self) -> None:
        self.events: list[tuple] = []

    def start(self, ctx, now):
        super().start(ctx, now)
        return [(P.FETCH, P.Fetch(P.MEAS, 1, 3))]

    def handle(self, key, msg, now):
        self.events.append(("handle", key, msg.step))
        return []

    def on_fetched(self, key, fetched, now):
        self.events.append(("fetched", key, fetched))
        return []

    def on_missed(self, key, n, now):
        self.events.append(("missed", key, n))
        self.finished = True
        return []


def test_history_events_are_methods_on_the_bus():
    lg = Historian()
    bus = FakeBus(history={P.MEAS: [M(1), M(2), M(3), M(4)]})
    rt = NodeRuntime([(node("h", lg, (Port(P.MEAS),)), None, None)], signals=False)
    t, out = run_in_thread(rt, bus)
    # The fetcher answers on its own thread: wait for its end (on_fetched) before reporting samples missed.
    wait_for(lambda: ("fetched", P.MEAS, P.Fetched(1, 3, 3)) in lg.events, 10, "the history's answer")
    bus.subs[P.MEAS].on_miss(P.MEAS, 7)
    t.join(10)
    assert out == {"rc": 0}
    assert bus.fetched == [P.Fetch(P.MEAS, 1, 3)]
    assert lg.events == [("handle", P.MEAS, 1), ("handle", P.MEAS, 2), ("handle", P.MEAS, 3),
                         ("fetched", P.MEAS, P.Fetched(1, 3, 3)), ("missed", P.MEAS, 7)]


def test_history_events_are_methods_on_localbus():
    lg = Historian()
    bus = LocalBus()
    bus.add(lg, (Port(P.MEAS),), "h")
    bus.run(max_ticks=10)
    assert lg.events == [("fetched", P.MEAS, P.Fetched(1, 3, 0))]  # nothing is lost in-process: an empty answer


class Bare:
    """A logic written from the docs without LogicBase: only what it needs."""

    def __init__(self) -> None:
        self.finished = False
        self.got: list[int] = []

    def start(self, ctx, now):
        return [(P.FETCH, P.Fetch(P.MEAS, 1, 1))]

    def handle(self, key, msg, now):
        self.got.append(msg.step)
        self.finished = msg.step >= 2
        return []


def test_a_logic_without_logicbase_gets_the_defaults():
    assert part(Bare(), "linger_s") == 0.0 and part(Bare(), "deadline")() == math.inf
    with pytest.raises(AttributeError):
        part(Bare(), "no_such_hook")
    lg = Bare()
    bus = FakeBus(history={P.MEAS: [M(1), M(2)]})
    rt = NodeRuntime([(node("bare", lg, (Port(P.MEAS),)), None, None)], signals=False)
    t, out = run_in_thread(rt, bus)
    wait_for(lambda: lg.got == [1], 10, "step 1 from the history")  # no on_fetched: the default does nothing
    bus.subs[P.MEAS].on_miss(P.MEAS, 3)  # no on_missed either
    bus.subs[P.MEAS].handler(P.MEAS, M(2))
    t.join(10)
    assert out == {"rc": 0} and lg.got == [1, 2] and rt.errors == {}
    local = LocalBus()
    local.add(Bare(), (Port(P.MEAS),), "bare")
    local.run(max_ticks=10)
    assert local.failed() == [] and local.errors == {}
    local.close()


def test_localbus_ends_a_node_that_raises_and_runs_on(caplog):
    bus, seen = LocalBus(), []
    bus.taps.append(lambda k, m: seen.append((k, m)))
    ping, pong, _ = ping_pong(100, fail_at=5)
    bus.add(ping, (Port(PONG),), "ping")
    bus.add(pong, (Port(PING),), "pong")
    bus.run(max_ticks=10)  # does not raise
    assert bus.failed() == [("pong", 1)] and bus.errors == {"pong": 1}
    assert seen == expected(4) + [(PING, M(5))]
    err = [r for r in caplog.records if r.levelno == logging.ERROR]
    assert len(err) == 1 and "node pong: handle(t/ping) raised" in err[0].getMessage() and err[0].exc_info
    bus.close()
    assert ping.closed == pong.closed == 1


class Warner(LogicBase):
    def start(self, ctx, now):
        super().start(ctx, now)
        for _ in range(3):
            ctx.warn("gap", "step gap")
        ctx.warn("collision", "a collision")
        self.finished = True
        return []


def test_localbus_warnings_are_logged_at_warning_level_rate_limited_per_topic(caplog):
    caplog.set_level(logging.DEBUG, logger="lmsim")
    bus = LocalBus()
    bus.add(Warner(), (), "w")
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING and r.name == "lmsim.w"]
    assert warnings == ["step gap", "a collision"]
