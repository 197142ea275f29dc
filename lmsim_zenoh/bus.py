"""The Zenoh bus: session setup, namespaced keys, typed publishers and subscribers.

Everything that touches Zenoh lives here (and only the unstable ``zenoh.ext``
calls for latched keys live in :func:`_latched_publisher` and
:func:`_latched_subscriber`), so nodes stay a few lines of wiring.

* Lossless keys (``sim/cmd``, ``sim/meas``, ...) are published reliably with
  ``CongestionControl.BLOCK``: a slow subscriber slows the publisher instead of
  losing samples.
* Latched keys (``sim/truth/landmarks``, ``sim/truth/init``, ``sim/grid``) use an
  advanced publisher with a one-sample cache, and subscribers ask for history, so
  a node started later still gets the last value.
* Every received payload is decoded by the key's codec; a malformed one is
  counted, logged (rate-limited, with the key and the reason) and dropped.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import signal
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from lmsim_zenoh import protocol
from lmsim_zenoh.session import DEFAULT_CONNECT_TIMEOUT, SessionError, close_with_deadline, open_session

DEFAULT_PORT = 7447
DEFAULT_ROUTER = f"tcp/127.0.0.1:{DEFAULT_PORT}"
log = logging.getLogger("lmsim.bus")


@dataclass(frozen=True)
class BusConfig:
    """How a node joins the Zenoh network (see ``lmsim <node> --help``)."""

    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    mode: str | None = None  # peer | client | router; None: the file's, else peer
    namespace: str = ""
    zenoh_config: str | None = None
    node_name: str | None = None  # name in `lmsim nodes`; default: the command's
    connect_timeout: float = DEFAULT_CONNECT_TIMEOUT  # seconds to reach the router (inf: for ever)


def add_bus_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("Zenoh network")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help=f"endpoint to connect to, e.g. tcp/HOST:7447 (repeatable; default {DEFAULT_ROUTER}, "
                        "where `lmsim router` listens)")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable; default tcp/127.0.0.1:0 for peers: loopback only)")
    g.add_argument("--mode", choices=("peer", "client", "router"), default=None,
                   help="Zenoh session mode (default: peer, or the --zenoh-config file's)")
    g.add_argument("--namespace", default="", metavar="NS",
                   help="prefix of every key, so several simulations share one network (NS/sim/cmd, ...)")
    g.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="Zenoh JSON5 config file (TLS, authentication, access control, scouting); "
                        "command-line endpoints and mode override it")
    g.add_argument("--node-name", default=None, metavar="NAME",
                   help="this node's name in `lmsim nodes` (default: the command's name)")
    g.add_argument("--connect-timeout", type=float, default=DEFAULT_CONNECT_TIMEOUT, metavar="S",
                   help="give up (exit 1) when no router accepted us within S seconds (inf: wait for ever); "
                        "default %(default)s")


def bus_config_from_args(a: argparse.Namespace) -> BusConfig:
    if a.zenoh_config and not Path(a.zenoh_config).is_file():
        raise UsageError(f"--zenoh-config: no such file: {a.zenoh_config}")
    for ep in list(a.connect) + list(a.listen):
        if not re.fullmatch(r"[a-z0-9]+/.+", ep):
            raise UsageError(f"bad endpoint {ep!r}: expected PROTO/ADDRESS, e.g. tcp/127.0.0.1:7447")
    ns = a.namespace.strip("/")
    if ns and not re.fullmatch(r"[A-Za-z0-9_\-.]+(/[A-Za-z0-9_\-.]+)*", ns):
        raise UsageError(f"bad --namespace {a.namespace!r}: use letters, digits, '_', '-', '.' and '/'")
    name = a.node_name
    if name is not None and not re.fullmatch(r"[A-Za-z0-9_\-.]+", name):
        raise UsageError(f"bad --node-name {name!r}: use letters, digits, '_', '-' and '.'")
    timeout = getattr(a, "connect_timeout", DEFAULT_CONNECT_TIMEOUT)
    if not timeout >= 0:
        raise UsageError(f"bad --connect-timeout {timeout}: expected seconds >= 0 (or inf)")
    return BusConfig(tuple(a.connect), tuple(a.listen), a.mode, ns, a.zenoh_config, name, timeout)


class UsageError(Exception):
    """A user mistake on the command line: reported as one line, exit status 2."""


def zenoh_config(bc: BusConfig) -> zenoh.Config:
    """Build the session config: the user's file first, then our defaults and overrides."""
    if bc.zenoh_config:
        conf = zenoh.Config.from_file(bc.zenoh_config)
        text = Path(bc.zenoh_config).read_text()
    else:
        conf, text = zenoh.Config(), ""
    mode = bc.mode or ("" if '"mode"' in text or re.search(r"\bmode\s*:", text) else "peer")
    if mode:
        conf.insert_json5("mode", json.dumps(mode))
    effective_mode = mode or json.loads(conf.get_json("mode"))
    # Multicast scouting stays off unless the user's file turns it on.
    if "multicast" not in text:
        conf.insert_json5("scouting/multicast/enabled", "false")
    connect = list(bc.connect)
    if not connect and "connect" not in text and effective_mode != "router":
        connect = [DEFAULT_ROUTER]
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    listen = list(bc.listen)
    if not listen and "listen" not in text:
        listen = [DEFAULT_ROUTER] if effective_mode == "router" else (
            ["tcp/127.0.0.1:0"] if effective_mode == "peer" else [])
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if effective_mode == "client" and "timeout_ms" not in text:
        # A client waits for its router instead of failing at once (the router may start later).
        conf.insert_json5("connect/timeout_ms", "-1")
    return conf


def port_is_free(port: int) -> bool:
    """True when nothing listens on 127.0.0.1:port and we may bind it."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a recently closed listener is free
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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


class Publisher:
    """Encodes protocol messages and puts them on one key."""

    def __init__(self, zpub: Any, key: str) -> None:
        self._pub = zpub
        self.key = key

    def put(self, msg: Any) -> None:
        self._pub.put(protocol.encode(msg))

    def put_raw(self, payload: bytes) -> None:
        self._pub.put(payload)

    def matched(self) -> bool:
        try:
            return bool(self._pub.matching_status.matching)
        except Exception:  # advanced publishers in some versions lack matching_status
            return True

    def wait_matched(self, timeout: float, stop: threading.Event | None = None) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.matched():
                return True
            if stop is not None and stop.is_set():
                return False
            time.sleep(0.01)
        return self.matched()

    def undeclare(self) -> None:
        self._pub.undeclare()


Handler = Callable[[str, Any], None]


@dataclass
class BusStats:
    received: Counter = field(default_factory=Counter)
    decode_errors: Counter = field(default_factory=Counter)


class Bus:
    """One node's Zenoh session. Use as a context manager: the session closes on exit.

    ``name`` identifies the node in ``lmsim nodes`` (liveliness token
    ``NS/lmsim/nodes/<name>/<host>/<pid>``).
    """

    def __init__(self, cfg: BusConfig, name: str, logger: logging.Logger | None = None) -> None:
        self.cfg = cfg
        self.name = cfg.node_name or name
        self.log = logger or logging.getLogger(f"lmsim.{name}")
        self.stats = BusStats()
        self._errlog = RateLimitedLog(self.log)
        self._session: zenoh.Session | None = None
        self._decls: list[Any] = []
        self._token: Any = None

    # -- lifecycle
    def __enter__(self) -> Bus:
        try:
            self._session = open_session(zenoh_config(self.cfg), self.cfg.connect_timeout, self.log)
        except (SessionError, Shutdown):
            raise
        except Exception as e:
            raise UsageError(f"cannot open Zenoh session: {e}") from None
        return self

    def __exit__(self, *exc: Any) -> None:
        close_with_deadline(self.close, self.log)

    def announce(self) -> None:
        """Declare the liveliness token; call it once the node's subscribers are in place."""
        key = self.key(f"{protocol.NODES}/{self.name}/{_chunk(socket.gethostname())}/{os.getpid()}")
        self._token = self.session.liveliness().declare_token(key)

    def close(self) -> None:
        if self._session is None:
            return
        for d in reversed(self._decls):
            try:
                d.undeclare()
            except Exception:
                pass
        self._decls.clear()
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception:
                pass
            self._token = None
        try:
            self._session.close()
        finally:
            self._session = None

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("bus is not open")
        return self._session

    # -- keys
    def key(self, rel: str) -> str:
        return protocol.namespaced(self.cfg.namespace, rel)

    def rel(self, key: str) -> str:
        ns = self.cfg.namespace
        return key[len(ns) + 1:] if ns and key.startswith(ns + "/") else key

    # -- publishing
    def publisher(self, rel: str, *, latched: bool = False, lossless: bool = True,
                  express: bool = False) -> Publisher:
        key = self.key(rel)
        if latched:
            zpub = _latched_publisher(self.session, key)
        else:
            cc = zenoh.CongestionControl.BLOCK if lossless else zenoh.CongestionControl.DROP
            zpub = self.session.declare_publisher(key, congestion_control=cc, express=express)
        self._decls.append(zpub)
        return Publisher(zpub, key)

    # -- subscribing
    def subscribe(self, rel: str, handler: Handler, *, latched: bool = False) -> None:
        """Call ``handler(rel_key, message)`` for each valid payload on ``rel`` (may be a wildcard).

        The handler runs on a Zenoh thread, one per subscription and in arrival order: handlers of a
        node that share state take one lock. While a handler runs, that key's delivery waits, so a
        slow node pushes back on lossless publishers instead of losing samples.
        """
        key = self.key(rel)

        def on_sample(sample: zenoh.Sample) -> None:
            k = self.rel(str(sample.key_expr))
            msg = self.decode(k, sample.payload.to_bytes())
            if msg is None:
                return
            try:
                handler(k, msg)
            except Exception:  # a handler bug must not kill the Zenoh thread silently
                self.log.exception("handler for %s failed", k)

        if latched:
            sub = _latched_subscriber(self.session, key, on_sample)
        else:
            sub = self.session.declare_subscriber(key, on_sample)
        self._decls.append(sub)

    def subscribe_ring(self, rel: str, capacity: int = 20_000) -> Mailbox:
        """Samples on ``rel`` held in a Zenoh ring buffer of the newest ``capacity``, read with
        :meth:`Mailbox.drain`. The Zenoh thread never waits for Python (no GIL, no handler), so a slow
        reader such as the viewer never pushes back on lossless publishers; it loses the oldest samples
        instead, once it is ``capacity`` behind."""
        zsub = self.session.declare_subscriber(self.key(rel), zenoh.handlers.RingChannel(capacity))
        self._decls.append(zsub)
        return Mailbox(self, zsub)

    def decode(self, key: str, payload: bytes) -> Any | None:
        """Decode a payload of relative key ``key``; a malformed one is counted, logged and None."""
        self.stats.received[key] += 1
        try:
            return protocol.decode(key, payload)
        except (protocol.DecodeError, KeyError) as e:
            self.stats.decode_errors[key] += 1
            self._errlog.warning(key, f"dropped malformed payload on {key}: {e}")
            return None

    def subscribe_raw(self, rel: str, handler: Callable[[str, bytes], None]) -> None:
        """Raw payloads (for ``lmsim echo``, which reports decode errors itself)."""
        def on_sample(sample: zenoh.Sample) -> None:
            handler(self.rel(str(sample.key_expr)), sample.payload.to_bytes())
        self._decls.append(self.session.declare_subscriber(self.key(rel), on_sample))

    def subscribe_raw_latched(self, rel: str, handler: Callable[[str, bytes], None]) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            handler(self.rel(str(sample.key_expr)), sample.payload.to_bytes())
        self._decls.append(_latched_subscriber(self.session, self.key(rel), on_sample))

    # -- liveliness
    def watch_nodes(self, on_change: Callable[[str, bool], None]) -> None:
        """``on_change(node_key, alive)`` for every node joining (True) or leaving (False)."""
        def cb(sample: zenoh.Sample) -> None:
            on_change(self.rel(str(sample.key_expr)), sample.kind == zenoh.SampleKind.PUT)
        self._decls.append(self.session.liveliness().declare_subscriber(
            self.key(f"{protocol.NODES}/**"), cb, history=True))

    def list_nodes(self, timeout: float = 1.0, all_namespaces: bool = False) -> list[str]:
        pattern = f"**/{protocol.NODES}/**" if all_namespaces else self.key(f"{protocol.NODES}/**")
        out = []
        for reply in self.session.liveliness().get(pattern, timeout=timeout):
            if reply.ok is not None:
                out.append(str(reply.ok.key_expr))
        return sorted(set(out))

    def warn(self, topic: str, msg: str) -> None:
        """A warning rate-limited per ``topic`` (use for anything that can repeat every step)."""
        self._errlog.warning(topic, msg)

    def error_summary(self) -> str:
        if not self.stats.decode_errors:
            return "no malformed payloads"
        return "malformed payloads dropped: " + ", ".join(
            f"{k}={n}" for k, n in sorted(self.stats.decode_errors.items()))


def _chunk(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_\-.]", "_", s) or "host"


def _latched_publisher(session: zenoh.Session, key: str) -> Any:
    import zenoh.ext as zx

    return zx.declare_advanced_publisher(
        session, key, cache=zx.CacheConfig(max_samples=1),
        sample_miss_detection=zx.MissDetectionConfig(heartbeat=0.5), publisher_detection=True)


def _latched_subscriber(session: zenoh.Session, key: str, cb: Callable) -> Any:
    import zenoh.ext as zx

    return zx.declare_advanced_subscriber(
        session, key, cb, history=zx.HistoryConfig(detect_late_publishers=True, max_samples=1))


class Mailbox:
    """The reading end of :meth:`Bus.subscribe_ring`."""

    def __init__(self, bus: Bus, zsub: Any) -> None:
        self._bus = bus
        self._sub = zsub

    def drain(self, limit: int = 1_000_000) -> list[tuple[str, Any]]:
        """Every valid message received since the last call (at most ``limit``), oldest first."""
        out: list[tuple[str, Any]] = []
        while len(out) < limit:
            sample = self._sub.try_recv()
            if sample is None:
                break
            k = self._bus.rel(str(sample.key_expr))
            msg = self._bus.decode(k, sample.payload.to_bytes())
            if msg is not None:
                out.append((k, msg))
        return out


class Shutdown(Exception):
    """Raised in the main thread on SIGTERM, so ``with`` blocks close the session."""


def install_signal_handlers() -> None:
    """SIGTERM raises :class:`Shutdown` in the main thread (SIGINT already raises KeyboardInterrupt)."""
    def on_term(signum: int, frame: Any) -> None:
        raise Shutdown(signal.Signals(signum).name)
    signal.signal(signal.SIGTERM, on_term)
    if hasattr(signal, "SIGHUP"):
        signal.signal(signal.SIGHUP, on_term)
