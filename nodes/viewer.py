"""``lmsim viewer``: the Rerun live viewer of truth and estimates, from any machine on the Zenoh network.

Subscribes to sim/truth/**, sim/meas, sim/grid, filter/state/** (each filter its
own entity and colour), plan/path and plan/goal, and logs them to Rerun on the
timelines "step" and "sim_time".

Output (combinable; default: --spawn when a display is available, else --serve):
  --spawn            start the native Rerun viewer on this machine
  --serve            gRPC server + web viewer: prints the URLs to open in a browser or
                     with `rerun rerun+http://HOST:PORT/proxy` on another machine
  --connect URL      an already running viewer, e.g. rerun+http://HOST:9876/proxy
  --save FILE.rrd    record to a file; alone it is the only output (as in `lmsim demo --headless --rrd`)

--connect is shared with the Zenoh endpoints and told apart by its value:
rerun://, rerun+http(s)://, http(s):// are the viewer; tcp/..., udp/..., tls/...
are Zenoh endpoints. An unreachable viewer URL is an error at start-up.

The viewer never slows the simulation: per-step samples wait in Zenoh ring
buffers (the Zenoh thread never waits for Python), every pose is logged, and the
heavy frame (ellipses, landmarks, rays) is drawn only for the latest sample of
each batch, counting the others as skipped.
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import signal
import socket
import threading
import time
from pathlib import Path
from urllib.parse import unquote, urlsplit

from lmsim_zenoh import protocol as P
from lmsim_zenoh.bus import Bus, UsageError, add_bus_args, bus_config_from_args

log = logging.getLogger("lmsim.viewer")
# The CLI must not validate --connect as Zenoh endpoints before run() takes the Rerun URL out of it:
# this node adds the bus arguments itself (add_arguments) and builds its bus config in run().
USES_BUS = False
RERUN_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://", "http://", "https://")
REACH_TIMEOUT_S = 2.0
FINAL_QUIET_S = 0.3  # on stop: keep draining until nothing arrived for this long ...
FINAL_MAX_S = 1.5  # ... or this long at most (the supervisor kills after 3 s)


def add_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("Rerun output (see above; --connect URL is listed under Zenoh network)")
    g.add_argument("--spawn", action="store_true", help="start the native Rerun viewer (needs a display)")
    g.add_argument("--serve", action="store_true", help="serve gRPC + the web viewer and print their URLs")
    g.add_argument("--save", metavar="FILE", default=None, help="record to FILE (.rrd)")
    g.add_argument("--grpc-port", type=int, default=9876, help="gRPC port; default %(default)s")
    g.add_argument("--web-port", type=int, default=9090, help="--serve: web viewer port; default %(default)s")
    g.add_argument("--memory-limit", default="512MiB",
                   help="--serve: data kept for late viewers (oldest dropped first); default %(default)s")
    p.add_argument("--n-sigma", type=float, default=2.0,
                   help="covariance ellipses at n sigma; default %(default)s")
    p.add_argument("--fps", type=float, default=30.0,
                   help="batches drawn per second at most (every pose is logged anyway); default %(default)s")
    p.add_argument("--nice", type=int, default=10,
                   help="CPU niceness increment of this process, so drawing yields to the simulation; "
                        "default %(default)s (0: none)")
    add_bus_args(p)


def split_connect(entries: list[str]) -> tuple[str | None, list[str]]:
    """(the Rerun viewer URL or None, the Zenoh endpoints), told apart by scheme."""
    urls = [e for e in entries if e.lower().startswith(RERUN_SCHEMES)]
    if len(urls) > 1:
        raise UsageError(f"--connect: one Rerun viewer URL at most, got {', '.join(urls)}")
    return (urls[0] if urls else None), [e for e in entries if e not in urls]


def grpc_url(url: str) -> str:
    """A Rerun gRPC URL from what the user gave: rerun+http(s)://, rerun:// or a web viewer http(s) URL."""
    parts = urlsplit(url)
    scheme = parts.scheme.lower()
    if scheme in ("http", "https"):
        inner = re.search(r"(?:^|&)url=([^&]+)", parts.query)
        if inner:  # a web viewer link: http://HOST:9090/?url=rerun+http://HOST:9876/proxy ('+' kept)
            return grpc_url(unquote(inner.group(1)))
        scheme = "rerun+" + scheme
    if not parts.hostname:
        raise UsageError(f"--connect: no host in {url!r}")
    try:
        port = parts.port
    except ValueError:
        raise UsageError(f"--connect: bad port in {url!r}") from None
    host = f"[{parts.hostname}]" if ":" in parts.hostname else parts.hostname
    return f"{scheme}://{host}{f':{port}' if port else ''}/proxy"


def check_reachable(url: str, timeout: float = REACH_TIMEOUT_S) -> None:
    """TCP connect to the viewer's host:port, so a dead address fails now instead of blocking later."""
    parts = urlsplit(url)
    port = parts.port or (80 if parts.scheme == "rerun+http" else 443)
    try:
        with socket.create_connection((parts.hostname, port), timeout=timeout):
            pass
    except OSError as e:
        raise UsageError(f"cannot reach the Rerun viewer at {url} ({parts.hostname}:{port}): "
                         f"{e.strerror or e}") from None


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _host_ip() -> str:
    """This machine's address as other machines would use it in the printed URLs (best effort)."""
    name = socket.gethostname()
    try:
        ip = socket.gethostbyname(name)
    except OSError:
        return name
    return name if ip.startswith("127.") else ip  # a loopback address is no use to another machine


def run(args: argparse.Namespace) -> int:
    url, zenoh_eps = split_connect(list(args.connect))
    args.connect = zenoh_eps
    if url is not None:
        url = grpc_url(url)
    if args.n_sigma <= 0 or args.fps <= 0:
        raise UsageError("--n-sigma and --fps must be positive")
    spawn, serve = args.spawn, args.serve
    if not (spawn or serve or url or args.save):
        spawn, serve = has_display(), not has_display()
    if spawn and not has_display():
        raise UsageError("--spawn needs a display (DISPLAY or WAYLAND_DISPLAY); use --serve or --save")
    if url is not None:
        check_reachable(url)
    if args.save:
        Path(args.save).parent.mkdir(parents=True, exist_ok=True)
    if args.nice:
        os.nice(args.nice)

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    if hasattr(signal, "SIGHUP"):
        signal.signal(signal.SIGHUP, lambda *_: stop.set())

    # Subscribe first (samples queue up), then import Rerun (~1 s): the viewer misses as little as possible.
    early: list[tuple[str, object]] = []
    sink: list = [lambda k, m: early.append((k, m))]

    def push(key: str, msg: object) -> None:
        sink[0](key, msg)

    with Bus(bus_config_from_args(args), "viewer", log) as bus:
        for key in (P.TRUTH_INIT, P.TRUTH_LANDMARKS, P.GRID):
            bus.subscribe(key, push, latched=True)
        # The per-step keys go into Zenoh ring buffers read by this thread: the viewer never holds up
        # the lossless publishers of the simulation, however busy drawing keeps it.
        rings = [bus.subscribe_ring(key) for key in (P.TRUTH_POSE, P.MEAS, f"{P.FILTER_STATE}/*")]
        for key in (P.PLAN_PATH, P.PLAN_GOAL):
            bus.subscribe(key, push)
        node_events: list[tuple[str, bool]] = []
        node_sink: list = [lambda k, a: node_events.append((k, a))]
        bus.watch_nodes(lambda k, a: node_sink[0](k, a))
        bus.announce()

        from lmsim_zenoh.viewer import SimViewer, ViewerOptions

        viewer = _open_recording(args, spawn, serve, url, SimViewer, ViewerOptions)

        def on_node(key: str, alive: bool) -> None:
            node = key.split(P.NODES + "/", 1)[-1]
            viewer.event(f"node {'joined' if alive else 'left'}: {node}", "INFO" if alive else "WARN")

        sink[0] = viewer.push
        node_sink[0] = on_node
        for k, m in list(early):
            viewer.push(k, m)
        for k, a in list(node_events):
            on_node(k, a)
        try:
            _loop(viewer, bus, rings, stop, 1.0 / args.fps)
        except KeyboardInterrupt:
            pass
        _final_drain(viewer, bus, rings)
        log.info("%s; %s", viewer.summary(), bus.error_summary())
        try:
            viewer.rec.flush(timeout_sec=1.0)
        except Exception as e:  # a viewer that went away must not turn a clean stop into a failure
            log.warning("flush: %s", e)
        viewer.rec.disconnect()
    return 0


def _open_recording(args, spawn: bool, serve: bool, url: str | None, SimViewer, ViewerOptions):  # noqa: N803
    import rerun as rr

    rec = rr.RecordingStream("lmsim", recording_id=None)
    viewer = SimViewer(rec, ViewerOptions(n_sigma=args.n_sigma))
    sinks = []
    if spawn:
        rr.spawn(port=args.grpc_port, connect=False, memory_limit="50%")
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{args.grpc_port}/proxy"))
        log.info("spawned the Rerun viewer on port %d", args.grpc_port)
    if url:
        sinks.append(rr.GrpcSink(url))
        log.info("logging to the Rerun viewer at %s", url)
    if serve:
        server = rr.GrpcServerSink(port=args.grpc_port, server_memory_limit=args.memory_limit)
        sinks.append(server)
    if args.save:
        sinks.append(rr.FileSink(args.save))
        log.info("recording to %s", args.save)
    rec.set_sinks(*sinks, default_blueprint=viewer.blueprint())
    if serve:
        host = _host_ip()
        grpc = f"rerun+http://{host}:{args.grpc_port}/proxy"
        rr.serve_web_viewer(web_port=args.web_port, open_browser=False, connect_to=grpc)
        log.info("serving: open http://%s:%d/?url=%s in a browser, or run `rerun %s` "
                 "(on this machine: rerun+http://127.0.0.1:%d/proxy)", host, args.web_port, grpc, grpc,
                 args.grpc_port)
    viewer.start()
    return viewer


def _pull(viewer, rings) -> None:
    for ring in rings:
        for key, msg in ring.drain():
            viewer.push(key, msg)


def _loop(viewer, bus: Bus, rings, stop: threading.Event, period: float) -> None:
    t_report = time.monotonic()
    last_skipped = 0
    while not stop.is_set():
        t0 = time.monotonic()
        _pull(viewer, rings)
        viewer.report_decode_errors(bus.stats.decode_errors)
        viewer.drain()
        if t0 - t_report >= 10.0:
            if viewer.skipped > last_skipped:
                log.info("skipped %d frame(s) in the last %.0f s to keep up (%s)",
                         viewer.skipped - last_skipped, t0 - t_report, viewer.summary())
            last_skipped, t_report = viewer.skipped, t0
        stop.wait(max(0.0, period - (time.monotonic() - t0)))


def _final_drain(viewer, bus: Bus, rings) -> None:
    """Log what is still arriving (the last steps of a headless run), then return."""
    end = time.monotonic() + FINAL_MAX_S
    quiet_since = time.monotonic()
    while time.monotonic() < end:
        _pull(viewer, rings)
        viewer.report_decode_errors(bus.stats.decode_errors)
        st = viewer.drain()
        now = time.monotonic()
        if st.truth or st.states:
            quiet_since = now
        elif now - quiet_since >= FINAL_QUIET_S:
            break
        time.sleep(0.02)
