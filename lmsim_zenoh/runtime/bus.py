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
* Keys with history (``sim/meas``, ``sim/truth/pose``: every step; ``filter/state/*``: the
  newest) use an advanced publisher whose in-memory cache keeps the last ``MEMORY_CACHE``
  samples, with sample-miss heartbeats; their subscribers ask for that history and recover what
  they missed. The full history of a per-step key (``--history`` steps, default 100,000) is on
  disk (:class:`~lmsim_zenoh.runtime.history.StepHistory`) behind a queryable ``history/<key>``: a logic
  that finds steps missing asks for them (:class:`~lmsim_zenoh.wire.protocol.Fetch`). So a filter
  that starts late or restarts replays every step from 1, and one that was cut off gets the
  steps it missed once the link is back, while the publisher's memory stays flat. They are
  lossless (``CongestionControl.BLOCK``: a slow subscriber slows the sim), and a link that stays
  blocked for ``BLOCKED_LINK_S`` (0.8 s; Zenoh's default is 5 s, which a session whose links all stay on
  this machine keeps: ``LOCAL_BLOCKED_LINK_S``) is closed, so a subscriber cut off from the network stalls
  the simulation for less than a second; it reconnects when the network is
  back and recovers the rest from the history.
* Every received payload is decoded by the key's codec; a malformed one is
  counted, logged (rate-limited, with the key and the reason) and dropped.
"""

from __future__ import annotations

import argparse
import ipaddress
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
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import zenoh

from lmsim_zenoh.core.options import UsageError
from lmsim_zenoh.runtime import runfile
from lmsim_zenoh.runtime.endpoints import endpoint_list, split_endpoint, tcp_address
from lmsim_zenoh.runtime.history import StepHistory
from lmsim_zenoh.runtime.node import RateLimitedLog, host_chunk
from lmsim_zenoh.runtime.session import DEFAULT_CONNECT_TIMEOUT, SessionError, close_with_deadline, open_session
from lmsim_zenoh.runtime.trace import Tracer, tracer
from lmsim_zenoh.wire import protocol

DEFAULT_PORT = 7447
HEARTBEAT_S = 0.2  # sample-miss heartbeat of publishers with history
# A link whose queue stays full this long is closed (its peer recovers from history): a subscriber on another
# machine that is cut off stalls the sim this long at most.
BLOCKED_LINK_S = 0.8
# The same for a session whose every link is on this machine (nothing there is "cut off", only slow): on a
# loaded machine 0.8 s and 2 s closed the links of live, descheduled nodes (up to 19,162 of 20,000 filter states
# lost live under 6 CPU hogs), 5 s (Zenoh's default) almost none (docs/faults.md#a-loaded-machine).
LOCAL_BLOCKED_LINK_S = 5.0
RECONNECT = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}  # reconnect within ~1 s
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
    # A one-shot tool (nodes, echo, goal) without --connect-timeout: nothing listening at a local endpoint
    # fails at once instead of waiting connect_timeout for a router that is not coming.
    fail_if_refused: bool = False


def add_bus_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("Zenoh network")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help=f"endpoint to connect to, e.g. tcp/HOST:7447 (repeatable; default {DEFAULT_ROUTER}, "
                        "where `lmsim router` listens)")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable; default tcp/127.0.0.1:0 for peers: loopback only)")
    g.add_argument("--mode", choices=("peer", "client", "router"), default=None,
                   help="Zenoh session mode (default: the --zenoh-config file's, else peer; client when a "
                        "--connect endpoint is on another machine and no --listen is given)")
    g.add_argument("--namespace", default="", metavar="NS",
                   help="prefix of every key, so several simulations share one network (NS/sim/cmd, ...)")
    g.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="Zenoh JSON5 config file (TLS, authentication, access control, scouting); "
                        "command-line endpoints and mode override it")
    g.add_argument("--node-name", default=None, metavar="NAME",
                   help="this node's name in `lmsim nodes` (default: the command's name)")
    g.add_argument("--connect-timeout", type=float, default=None, metavar="S",
                   help="give up (exit 1) when no router accepted us within S seconds (inf: wait for ever); "
                        f"default {DEFAULT_CONNECT_TIMEOUT:g} (one-shot tools: at once when nothing listens)")


def bus_config_from_args(a: argparse.Namespace) -> BusConfig:
    if not hasattr(a, "connect"):  # a command without the Zenoh flags (lmsim batch, configs)
        return BusConfig()
    if a.zenoh_config and not Path(a.zenoh_config).is_file():
        raise UsageError(f"--zenoh-config: no such file: {a.zenoh_config}")
    for ep in list(a.connect) + list(a.listen):
        if not re.fullmatch(r"[a-z0-9]+/.+", ep):
            hint = " (a Rerun viewer URL goes to the viewer's --rerun-connect)" if "://" in ep else ""
            raise UsageError(f"bad endpoint {ep!r}: expected PROTO/ADDRESS, e.g. tcp/127.0.0.1:7447{hint}")
    ns = a.namespace.strip("/")
    if ns and not all(protocol.valid_name(c) for c in ns.split("/")):
        raise UsageError(f"bad --namespace {a.namespace!r}: use {protocol.NAME_CHARS}, chunks separated by '/'")
    name = a.node_name
    if name is not None and not protocol.valid_name(name):
        raise UsageError(f"bad --node-name {name!r}: use {protocol.NAME_CHARS}")
    timeout = getattr(a, "connect_timeout", None)
    if timeout is not None and not timeout >= 0:
        raise UsageError(f"bad --connect-timeout {timeout}: expected seconds >= 0 (or inf)")
    return BusConfig(tuple(a.connect), tuple(a.listen), a.mode, ns, a.zenoh_config, name,
                     DEFAULT_CONNECT_TIMEOUT if timeout is None else timeout,
                     fail_if_refused=timeout is None and getattr(getattr(a, "definition", None), "one_shot", False))


def _find_router(bc: BusConfig) -> tuple[BusConfig, str]:
    """Where a session given no endpoint to connect to goes, and what to tell the user about it ("": they
    chose): the newest running ``lmsim demo`` of its namespace (its run file, :mod:`.runfile`), else the
    default router (whoever holds 7447)."""
    if bc.connect or bc.mode == "router" or bc.listen or _file_connects(bc):
        return bc, ""
    run, others = runfile.find_demo(bc.namespace)
    if run is None:
        return bc, (f"joined the Zenoh router at {DEFAULT_ROUTER} (no lmsim demo advertised in {runfile.run_dir()}; "
                    "--connect to choose)")
    more = f"; also running: {', '.join(r.describe() for r in others)} (--connect to choose)" if others else ""
    return replace(bc, connect=(run.endpoint,)), f"joined {run.describe()}{more}"


def _file_connects(bc: BusConfig) -> bool:
    """Whether the --zenoh-config file says where to connect."""
    if not bc.zenoh_config:
        return False
    try:
        return bool(_endpoints(zenoh.Config.from_file(bc.zenoh_config), "connect"))
    except Exception:  # a bad file is reported when the session opens
        return True


def zenoh_config(bc: BusConfig) -> zenoh.Config:
    """Build the session config: the user's file first, then our defaults where the file left
    Zenoh's own default (read back from the parsed config, not guessed from the file's text),
    then the command line's mode and endpoints."""
    conf = zenoh.Config.from_file(bc.zenoh_config) if bc.zenoh_config else zenoh.Config()
    default = zenoh.Config()

    def user_set(key: str) -> bool:
        return bc.zenoh_config is not None and conf.get_json(key) != default.get_json(key)

    mode = _set_mode(bc, conf, user_set)
    if not user_set("scouting/multicast/enabled"):
        conf.insert_json5("scouting/multicast/enabled", "false")  # off unless the user's file turns it on
    _set_endpoints(bc, conf, user_set, mode)
    _warn_if_peers_are_out_of_reach(conf, mode)
    if not user_set("transport/link/tx/queue/congestion_control/block/wait_before_close"):
        wait = LOCAL_BLOCKED_LINK_S if _machine_local(conf) else BLOCKED_LINK_S
        conf.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close", str(int(wait * 1e6)))
    if not user_set("connect/retry"):
        # Reconnect within a second of a router's return (Zenoh's default backs off to 4 s).
        conf.insert_json5("connect/retry", json.dumps(RECONNECT))
    if mode == "client" and not user_set("connect/timeout_ms"):
        # A client waits for its router (the router may start later): Bus retries bounded attempts.
        conf.insert_json5("connect/timeout_ms", "2000")
    return conf


def _set_mode(bc: BusConfig, conf: zenoh.Config, user_set: Callable[[str], bool]) -> str:
    """The session's mode: the command line's, else the file's, else client, or peer when the user gave a
    listen endpoint (see default_mode)."""
    mode = bc.mode or ("" if user_set("mode") else default_mode(bool(bc.listen) or user_set("listen/endpoints")))
    if mode:
        conf.insert_json5("mode", json.dumps(mode))
    return mode or json.loads(conf.get_json("mode"))


def _set_endpoints(bc: BusConfig, conf: zenoh.Config, user_set: Callable[[str], bool], mode: str) -> None:
    """The command line's endpoints, else the file's, else ours (connect to the default router; a router
    listens there, a peer on a loopback port)."""
    connect = list(bc.connect)
    if not connect and not user_set("connect/endpoints") and mode != "router":
        connect = [DEFAULT_ROUTER]
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    listen = list(bc.listen)
    if not listen and not user_set("listen/endpoints"):
        listen = [DEFAULT_ROUTER] if mode == "router" else (["tcp/127.0.0.1:0"] if mode == "peer" else [])
    if listen or (mode == "client" and user_set("listen/endpoints")):
        # A client listens only where the command line says (a router's file given to a node must not
        # make it bind the router's port).
        conf.insert_json5("listen/endpoints", json.dumps(listen))


def _machine_local(conf: zenoh.Config) -> bool:
    """Whether every link of the session stays on this machine: it connects and listens on loopback only (or
    local sockets) and does not scout."""
    if json.loads(conf.get_json("scouting/multicast/enabled")):
        return False
    return all(is_local_endpoint(e) for e in _endpoints(conf, "connect")) and \
        all(is_local_endpoint(e, listening=True) for e in _endpoints(conf, "listen"))


def _warn_if_peers_are_out_of_reach(conf: zenoh.Config, mode: str) -> None:
    remote = [e for e in _endpoints(conf, "connect") if not is_local_endpoint(e)]
    if mode == "peer" and remote and all(is_local_endpoint(e, listening=True) for e in _endpoints(conf, "listen")):
        log.warning("peer mode, connecting to %s on another machine but listening on loopback only: nothing from "
                    "peers there will arrive (Zenoh routers do not relay between peers); use --mode client or "
                    "--listen tcp/<this machine's address>:0", " ".join(remote))


def is_local_endpoint(ep: str, listening: bool = False) -> bool:
    """True for an endpoint on this machine: loopback, ``localhost``, a local socket, or (connecting, not
    ``listening``) the wildcard address."""
    proto, host, _ = split_endpoint(ep)
    if proto in ("unixsock-stream", "unixpipe"):
        return True
    if host == "localhost":
        return True
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return False  # a host name: assume another machine
    return ip.is_loopback or (ip.is_unspecified and not listening)


def default_mode(listen_given: bool) -> str:
    """``client`` (of the router it connects to), except ``peer`` when the user gave a listen endpoint.

    In Zenoh 1.10 a router does not relay between peers: the peers connected to it form one region,
    assumed fully meshed, and a direct link between two of them that was closed (its queue blocked while
    one was paused, in a debugger, or descheduled for the 5 s of ``LOCAL_BLOCKED_LINK_S``) comes back only
    when gossip meshes them again. After a 7 s pause, a peer got nothing sent after it resumed within 8 s
    in 9 of 9 trials and within 60 s in 3 of 3, where a client was back in 0.2–1.1 s in 11 of 11
    (``benchmarks/peer_pause.py``, interleaved); a paused ``lmsim record`` got no filter state for a minute
    while the filter ran on. A client's one link is to the router, which it re-dials itself within a second
    (``RECONNECT``), and what it missed meanwhile comes from the histories; all its traffic goes through the
    router, where access control applies (peers link past it).
    ``--mode peer`` (with ``--listen`` on an address the other peers reach) keeps the direct links, one hop
    fewer, for a deployment that prefers speed to that recovery.
    """
    return "peer" if listen_given else "client"


def _endpoints(conf: zenoh.Config, key: str) -> list[str]:
    """The endpoints set at ``key`` (``connect`` or ``listen``), every mode's of a mode-dependent value."""
    try:
        v = json.loads(conf.get_json(f"{key}/endpoints"))
    except Exception:
        return []
    return endpoint_list(v)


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


class Publisher:
    """Encodes protocol messages and puts them on one key."""

    def __init__(self, zpub: Any, key: str, history: StepHistory | None = None, trace: Tracer | None = None,
                 rel: str = "") -> None:
        self._pub = zpub
        self.key = key
        self.history = history  # the on-disk history of a per-step key (served by Bus's queryable)
        self._trace, self._rel = trace, rel or key

    def put(self, msg: Any) -> None:
        tr = self._trace
        if tr is not None:
            tr.mark("put", self._rel, getattr(msg, "step", None))
        payload = protocol.encode(msg)
        if self.history is not None:
            self.history.append(msg.step, payload)  # first: whoever sees the sample can fetch it again
        self._pub.put(payload)
        if tr is not None:
            tr.mark("sent", self._rel, getattr(msg, "step", None))

    def put_raw(self, payload: bytes, step: int | None = None) -> None:
        """Put an already encoded payload as it is (``lmsim replay``: the recorded bytes); ``step`` keeps
        it in the key's history as well (a payload of a key with full history)."""
        if self.history is not None and step is not None:
            self.history.append(step, payload)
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
MAX_COUNTED_KEYS = 64  # distinct keys a bus counts one by one (a run has ~20)


@dataclass
class BusStats:
    received: Counter = field(default_factory=Counter)
    decode_errors: Counter = field(default_factory=Counter)
    handler_errors: Counter = field(default_factory=Counter)  # exceptions out of a subscriber's handler, per key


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
        self._stores: list[StepHistory] = []
        self._queriers: dict[str, Any] = {}  # per history key: whether its queryable is reachable (history_alive)
        self._tokens: list[Any] = []
        self._zid = ""  # this session's id: a composed process drops its own samples coming back from history
        self._watch: ReachWatch | None = None
        self.trace = tracer(self.name)  # LMSIM_TRACE: per-message timings (None: off)
        # Told of an exception out of a subscriber's handler (the adapter: the process fails); see _handler_failed.
        self.on_handler_error: Callable[[str], None] | None = None

    # -- lifecycle
    def __enter__(self) -> Bus:
        self.cfg, joined = _find_router(self.cfg)
        conf = zenoh_config(self.cfg)
        try:
            self._session = open_session(conf, self.cfg.connect_timeout, self.log,
                                         fail_if_refused=self.cfg.fail_if_refused)
        except (SessionError, Shutdown):
            raise
        except Exception as e:
            raise UsageError(f"cannot open Zenoh session: {e}") from None
        self._watch = ReachWatch.start_for(conf, self._session, self.log)
        self._zid = str(self._session.info.zid())
        if joined:
            self.log.info("%s", joined)
        return self

    def __exit__(self, *exc: Any) -> None:
        close_with_deadline(self.close, self.log)

    def announce(self, names: list[str] | None = None) -> None:
        """Declare the liveliness token (one per name of a composed process: each node is listed, and
        awaited, by its own name); call it once the node's subscribers are in place."""
        for name in names or [self.name]:
            key = self.key(f"{protocol.NODES}/{name}/{host_chunk()}/{os.getpid()}")
            self._tokens.append(self.session.liveliness().declare_token(key))

    def close(self) -> None:
        if self._watch:
            self._watch.stop()
            self._watch = None
        if self._session is None:
            return
        for d in reversed(self._decls):
            try:
                d.undeclare()
            except Exception:
                pass
        self._decls.clear()
        self._queriers.clear()
        for store in self._stores:
            store.close()
        self._stores.clear()
        for tok in self._tokens:
            try:
                tok.undeclare()
            except Exception:
                pass
        self._tokens.clear()
        if self.trace is not None:  # before the close, which can hang past the process's stop deadline
            self.trace.dump()
        try:
            self._session.close()
        finally:
            self._session = None
            if self.trace is not None:  # what callbacks still marked while the session closed
                self.trace.dump()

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
    def publisher(self, rel: str, *, latched: bool = False, lossless: bool = True, express: bool = False,
                  history: str = "", cache: int | None = None, store: int = 0) -> Publisher:
        """``history`` "full" or "last" (see the module docstring); ``cache`` overrides the samples kept;
        ``store``: the steps kept on disk behind ``history/<rel>`` (a "full" key: ``cache``, whatever this says)."""
        key = self.key(rel)
        steps = None
        if latched:
            zpub = _latched_publisher(self.session, key)
        elif history:
            n = cache if cache is not None else (protocol.DEFAULT_HISTORY if history == "full" else 1)
            zpub = _history_publisher(self.session, key, min(n, protocol.MEMORY_CACHE))
            steps = n if history == "full" else (store or None)
        else:
            cc = zenoh.CongestionControl.BLOCK if lossless else zenoh.CongestionControl.DROP
            zpub = self.session.declare_publisher(key, congestion_control=cc, express=express)
        store_ = None
        if steps:
            store_ = StepHistory(steps)
            self._serve_history(rel, store_)
        self._decls.append(zpub)
        return Publisher(zpub, key, store_, self.trace, rel)

    def _serve_history(self, rel: str, store: StepHistory) -> None:
        """The queryable ``history/<rel>``: the kept payloads of the steps a query asks for."""
        qkey = self.key(f"{protocol.HISTORY}/{rel}")

        def on_query(query: zenoh.Query) -> None:
            try:
                lo, hi = protocol.decode_history_query(query.payload.to_bytes() if query.payload else None)
            except protocol.DecodeError as e:
                self.stats.decode_errors[f"{protocol.HISTORY}/{rel}"] += 1
                self._errlog.warning(qkey, f"dropped malformed query on {qkey}: {e}")
                query.reply_err(str(e))
                return
            try:
                got, none = store.answer(lo, hi, max_count=protocol.MAX_FETCH)
                for _, payload in got:
                    query.reply(qkey, payload)
                # Last, the end-of-answer marker: what of lo..hi is not kept, so a consumer can tell "gone for
                # good" from "no answer" (an error reply: an old consumer skips it).
                query.reply_err(protocol.history_end_payload(none, store.last))
            except Exception as e:  # the querier left, or the session is closing
                self._errlog.warning(qkey, f"history reply on {qkey} failed: {e}")

        self._decls.append(self.session.declare_queryable(qkey, on_query))
        self._stores.append(store)

    def fetch(self, f: protocol.Fetch, timeout: float = 10.0) -> list[Any]:
        """The decoded messages of steps ``f.lo``..``f.hi`` from ``f.key``'s history, in step order
        (what no history keeps is simply absent; malformed replies are counted and dropped)."""
        return self.fetch_answer(f, timeout)[0]

    def fetch_answer(self, f: protocol.Fetch, timeout: float = 10.0) -> tuple[list[Any], protocol.Fetched]:
        """:meth:`fetch`, and how the histories answered (:class:`~lmsim_zenoh.wire.protocol.Fetched`): a step
        is *not kept* only when every history that ended its answer said so (two may answer: a composed
        process, a replay); no end-of-answer marker at all is *no answer*."""
        got: dict[int, Any] = {}
        nones: list[list[tuple[int, int]]] = []
        last: int | None = None
        self.history_alive(f.key)  # its querier first: the matching status is known by the end of the answer
        replies = self.session.get(self.key(f"{protocol.HISTORY}/{f.key}"), payload=f.query_payload(),
                                   consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout)
        for reply in replies:
            if reply.ok is None:
                end = protocol.decode_history_end(reply.err.payload.to_bytes()) if reply.err is not None else None
                if end is not None:
                    nones.append(end[0])
                    last = max(last or 0, end[1])
                continue
            msg = self.decode(f.key, reply.ok.payload.to_bytes())
            step = getattr(msg, "step", None)
            if f.run is not None and getattr(msg, "run", None) not in (None, f.run):
                self.warn(f"fetch-other-run:{f.key}", f"ignored history replies on {f.key} of run "
                          f"{protocol.printable(getattr(msg, 'run', None))}: following run {f.run}")
                continue
            if msg is not None and isinstance(step, int) and f.lo <= step <= f.hi:
                got.setdefault(step, msg)
        none = _common_ranges(nones, f.lo, f.hi, set(got)) if nones else ()
        answered = bool(nones)  # data without the marker: an answer cut short (the rest is asked again)
        return [got[s] for s in sorted(got)], protocol.Fetched(f.lo, f.hi, len(got), none, answered,
                                                                 answered or self.history_alive(f.key), last)

    def history_alive(self, rel: str) -> bool:
        """Whether a history of ``rel`` is reachable now (its producer's ``history/<rel>`` queryable is declared
        and routed here): a consumer keeps asking a live producer that does not answer (slow is not dead)."""
        q = self._queriers.get(rel)
        try:
            if q is None:
                q = self._queriers[rel] = self.session.declare_querier(self.key(f"{protocol.HISTORY}/{rel}"))
                self._decls.append(q)
            return bool(q.matching_status.matching)
        except Exception:  # a session closing, or a version without matching: not known, so not gone
            return True

    def subscribe(self, rel: str, handler: Handler, *, latched: bool = False, history: str = "",
                  on_miss: Callable[[str, int], None] | None = None, remote_only: bool = False) -> None:
        """Call ``handler(rel_key, message)`` for each valid payload on ``rel`` (may be a wildcard).

        ``remote_only``: only samples published by other sessions (a composed process delivers its own
        nodes' publications by direct calls): live ones through Zenoh's ``allowed_origin``, and those
        from the history of this session's own publishers by their source id.

        The handler runs on a Zenoh thread, one per subscription and in arrival order: handlers of a
        node that share state take one lock. While a handler runs, that key's delivery waits, so a
        slow node pushes back on lossless publishers instead of losing samples.
        """
        key = self.key(rel)

        tr = self.trace
        own = self._zid if remote_only else None

        def on_sample(sample: zenoh.Sample) -> None:
            t_wake = time.monotonic_ns() if tr is not None else 0
            if own is not None and _from_session(sample, own):
                return
            k = self.rel(str(sample.key_expr))
            msg = self.decode(k, sample.payload.to_bytes())
            if msg is None:
                return
            if tr is not None:
                step = getattr(msg, "step", None)
                tr.mark_at(t_wake, "wake", k, step)
                tr.mark("decoded", k, step)
            try:
                handler(k, msg)
            except Exception:
                self._handler_failed(k)

        origin = {"allowed_origin": zenoh.Locality.REMOTE} if remote_only else {}
        if latched:
            sub = _latched_subscriber(self.session, key, on_sample, **origin)
        elif history:
            sub = _history_subscriber(self.session, key, on_sample, last_only=history == "last", **origin)
            if on_miss is not None:
                sub.sample_miss_listener(self._miss_listener(rel, on_miss))
        else:
            sub = self.session.declare_subscriber(key, on_sample, **origin)
        self._decls.append(sub)

    def _miss_listener(self, rel: str, on_miss: Callable[[str, int], None]) -> Callable[[Any], None]:
        def missed(miss: Any) -> None:
            try:
                on_miss(rel, int(miss.nb))
            except Exception:
                self._handler_failed(rel)
        return missed

    def _handler_failed(self, key: str) -> None:
        """An exception out of a handler (called in its ``except`` block): it must neither kill the Zenoh thread nor
        pass unseen, so it is logged with its traceback, counted, and ``on_handler_error`` is told (the adapter
        catches its logics' exceptions itself; for anything else it ends the process with exit status 1)."""
        self.stats.handler_errors[key] += 1
        self.log.error("handler for %s failed", key, exc_info=True)
        if self.on_handler_error is not None:
            self.on_handler_error(key)

    def subscribe_ring(self, rel: str, capacity: int = 20_000, newest: bool = False) -> Mailbox:
        """Samples on ``rel`` held in a Zenoh ring buffer of the newest ``capacity``, read with
        :meth:`Mailbox.drain`. The Zenoh thread never waits for Python (no GIL, no handler), so a slow
        reader such as the viewer never pushes back on lossless publishers; it loses the oldest samples
        instead, once it is ``capacity`` behind. ``newest``: a drain decodes only the newest valid sample of
        each key."""
        zsub = self.session.declare_subscriber(self.key(rel), zenoh.handlers.RingChannel(capacity))
        self._decls.append(zsub)
        return Mailbox(self, zsub, newest)

    def decode(self, key: str, payload: bytes) -> Any | None:
        """Decode a payload of relative key ``key``; a malformed one is counted, logged and None."""
        counted = self.counted_key(key)
        self.stats.received[counted] += 1
        try:
            return protocol.decode(key, payload)
        except (protocol.DecodeError, KeyError) as e:
            self.stats.decode_errors[counted] += 1
            self._errlog.warning(counted, f"dropped malformed payload on {protocol.printable(key)}: {e}")
            return None

    def counted_key(self, key: str) -> str:
        """The key a sample is counted and its warnings rate-limited under: itself while fewer than
        ``MAX_COUNTED_KEYS`` keys are counted; past that (a flood of distinct forged keys) its family
        (``filter/state/*``) or ``(other keys)``, so neither the counts nor the log grow with the flood."""
        if key in self.stats.received or len(self.stats.received) < MAX_COUNTED_KEYS:
            return key
        family = next((k for k in protocol.PER_FILTER if key.startswith(k + "/")), None)
        return f"{family}/*" if family else "(other keys)"

    def subscribe_raw(self, rel: str, handler: Callable[[str, bytes], None], *, history: str = "") -> None:
        """Raw payloads (for ``lmsim echo``, which reports decode errors itself, and the MCAP recorder);
        ``history`` as in :meth:`subscribe`."""
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                handler(self.rel(str(sample.key_expr)), sample.payload.to_bytes())
            except Exception:
                self._handler_failed(self.rel(str(sample.key_expr)))
        key = self.key(rel)
        sub = _history_subscriber(self.session, key, on_sample, last_only=history == "last") if history else \
            self.session.declare_subscriber(key, on_sample)
        self._decls.append(sub)

    def subscribe_raw_latched(self, rel: str, handler: Callable[[str, bytes], None]) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            handler(self.rel(str(sample.key_expr)), sample.payload.to_bytes())
        self._decls.append(_latched_subscriber(self.session, self.key(rel), on_sample))

    # -- liveliness
    def watch_nodes(self, on_change: Callable[[str, bool], None]) -> None:
        """``on_change(node_key, alive)`` for every node joining (True) or leaving (False)."""
        def cb(sample: zenoh.Sample) -> None:
            key = self.rel(str(sample.key_expr))
            try:
                on_change(key, sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                self._handler_failed(key)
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


REACH_FIRST_S, REACH_EVERY_S = 3.0, 5.0  # "cannot reach ..." after this long, then this often


class ReachWatch:
    """After ``open``: one line every few seconds while the session reaches neither router nor peer.

    Zenoh retries a peer's connect endpoints (and a client's lost router) silently.
    """

    def __init__(self, session: zenoh.Session, endpoints: list[str], logger: logging.Logger) -> None:
        self.session, self.endpoints, self.log = session, endpoints, logger
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="lmsim-reach", daemon=True)

    @classmethod
    def start_for(cls, conf: zenoh.Config, session: zenoh.Session, logger: logging.Logger) -> ReachWatch | None:
        eps = _endpoints(conf, "connect")
        if not eps or json.loads(conf.get_json("mode")) == "router":
            return None
        w = cls(session, eps, logger)
        w._thread.start()
        return w

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)

    def connected(self) -> bool:
        try:
            info = self.session.info
            return any(True for _ in info.routers_zid()) or any(True for _ in info.peers_zid())
        except Exception:  # closing
            return True

    def _run(self) -> None:
        if self._stop.wait(REACH_FIRST_S):
            return
        warned = False
        while not self._stop.is_set():
            if not self.connected():
                self.log.warning("cannot reach %s; still trying (every %.0f s)",
                                 _reasons({ep: _why_unreachable(ep) for ep in self.endpoints}), REACH_EVERY_S)
                warned = True
            elif warned:
                self.log.info("reached %s", " ".join(self.endpoints))
                warned = False
            self._stop.wait(REACH_EVERY_S)


def _why_unreachable(ep: str) -> str | None:
    """Why a TCP connect to ``ep`` fails, or None when it succeeds."""
    address = tcp_address(ep)
    if address is None:
        return "no answer"
    try:
        with socket.create_connection(address, timeout=2.0):
            return None
    except OSError as e:
        return (e.strerror or str(e) or type(e).__name__).lower()


def _reasons(why: dict[str, str | None]) -> str:
    return "; ".join(f"{ep}: {w or 'accepts TCP but no Zenoh session'}" for ep, w in why.items())


def _chunk(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_\-.]", "_", s) or "host"


def _latched_publisher(session: zenoh.Session, key: str) -> Any:
    import zenoh.ext as zx

    # Lossless (BLOCK) like the per-step keys: the default would drop a large sample (a grid) under
    # congestion, and a subscriber that was already there would never see it.
    return zx.declare_advanced_publisher(
        session, key, cache=zx.CacheConfig(max_samples=1),
        sample_miss_detection=zx.MissDetectionConfig(heartbeat=0.5), publisher_detection=True,
        congestion_control=zenoh.CongestionControl.BLOCK)


def _latched_subscriber(session: zenoh.Session, key: str, cb: Callable, **origin: Any) -> Any:
    import zenoh.ext as zx

    # Recovery too: a latched sample missed while subscribed (a link closed, a restart) is asked for again.
    return zx.declare_advanced_subscriber(
        session, key, cb, history=zx.HistoryConfig(detect_late_publishers=True, max_samples=1),
        recovery=zx.RecoveryConfig(heartbeat=True), subscriber_detection=True, **origin)


def _history_publisher(session: zenoh.Session, key: str, cache: int) -> Any:
    import zenoh.ext as zx

    return zx.declare_advanced_publisher(
        session, key, cache=zx.CacheConfig(max_samples=max(1, cache)),
        sample_miss_detection=zx.MissDetectionConfig(heartbeat=HEARTBEAT_S), publisher_detection=True,
        congestion_control=zenoh.CongestionControl.BLOCK)


def _history_subscriber(session: zenoh.Session, key: str, cb: Callable, last_only: bool, **origin: Any) -> Any:
    import zenoh.ext as zx

    hist = zx.HistoryConfig(detect_late_publishers=True, max_samples=1) if last_only else \
        zx.HistoryConfig(detect_late_publishers=True)
    return zx.declare_advanced_subscriber(session, key, cb, history=hist, recovery=zx.RecoveryConfig(heartbeat=True),
                                          subscriber_detection=True, **origin)


def _common_ranges(nones: list[list[tuple[int, int]]], lo: int, hi: int, got: set[int]) -> tuple[tuple[int, int], ...]:
    """The steps of lo..hi that every list of ranges holds and that did not come anyway, as ranges (interval
    arithmetic: a range can span a whole run)."""
    common = [(lo, hi)]
    for ranges in nones:
        common = [(max(a, c), min(b, d)) for a, b in common for c, d in sorted(ranges) if max(a, c) <= min(b, d)]
    out: list[tuple[int, int]] = []
    for a, b in common:
        for s in sorted(x for x in got if a <= x <= b):  # a step that came anyway splits its range
            if a < s:
                out.append((a, s - 1))
            a = s + 1
        if a <= b:
            out.append((a, b))
    return tuple(out)


def _from_session(sample: zenoh.Sample, zid: str) -> bool:
    """Whether a sample was published by the session ``zid`` (advanced publishers stamp their source;
    history replies keep it)."""
    si = sample.source_info
    sid = si.source_id if si is not None else None
    return sid is not None and str(sid.zid) == zid


class Mailbox:
    """The reading end of :meth:`Bus.subscribe_ring`."""

    def __init__(self, bus: Bus, zsub: Any, newest: bool = False) -> None:
        self._bus = bus
        self._sub = zsub
        self.newest = newest

    def drain(self, limit: int = 1_000_000) -> list[tuple[str, Any]]:
        """Every valid message received since the last call (at most ``limit``), oldest first; with
        ``newest``, only the newest valid one of each key among the next ``limit`` samples (the others
        are not even decoded: decoding every filter state only to read its step cost a --fast tour a
        tenth of its time)."""
        if self.newest:
            return self._drain_newest(limit)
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

    def _drain_newest(self, limit: int) -> list[tuple[str, Any]]:
        samples = []
        while len(samples) < limit and (sample := self._sub.try_recv()) is not None:
            samples.append(sample)
        got: dict[str, Any] = {}
        for sample in reversed(samples):  # newest first; a malformed one is counted and the one before taken
            k = self._bus.rel(str(sample.key_expr))
            if k not in got and (msg := self._bus.decode(k, sample.payload.to_bytes())) is not None:
                got[k] = msg
        return sorted(got.items())


class Shutdown(Exception):
    """Raised in the main thread on SIGTERM, so ``with`` blocks close the session."""


def install_signal_handlers() -> None:
    """SIGTERM raises :class:`Shutdown` in the main thread, SIGINT KeyboardInterrupt, whatever disposition the
    process inherited: a background job of a non-interactive shell (``lmsim record x.mcap & ... kill -INT $!``)
    starts with SIGINT ignored, and would otherwise never stop on Ctrl-C or ``kill -INT``."""
    signal.signal(signal.SIGINT, signal.default_int_handler)

    def on_term(signum: int, frame: Any) -> None:
        raise Shutdown(signal.Signals(signum).name)
    signal.signal(signal.SIGTERM, on_term)
    if hasattr(signal, "SIGHUP"):
        signal.signal(signal.SIGHUP, on_term)
