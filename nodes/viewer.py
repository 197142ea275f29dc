"""``lmsim viewer``: the Rerun live viewer of truth and estimates, from any machine on the Zenoh network.

Subscribes to sim/truth/**, sim/meas, sim/grid, filter/state/** (each filter its
own entity and colour), plan/path and plan/goal, and logs them to Rerun on the
timelines "step" and "sim_time".

Output (combinable; default: --spawn when a display is available, else --serve):
  --spawn                start the native Rerun viewer on this machine
  --serve                gRPC server + web viewer (Rerun's own server, `rerun --serve-web`), on
                         loopback unless --serve-host HOST (e.g. 0.0.0.0 for other machines); prints
                         the URLs to open in a browser or with `rerun rerun+http://HOST:PORT/proxy`
  --rerun-connect URL    an already running viewer, e.g. rerun+http://HOST:9876/proxy
  --rrd FILE.rrd         record to a file; alone it is the only output (as `lmsim demo --headless --rrd`;
                         --save FILE.rrd, the old spelling, does the same)

--connect, like every node's, is the Zenoh endpoint. An unreachable viewer URL is an error at start-up.

The viewer never slows the simulation: per-step samples wait in Zenoh ring
buffers (the Zenoh thread never waits for Python), every pose is logged, and the
heavy frame (ellipses, landmarks, rays) is drawn for every --every-th step (10).
Each entity's rows go out together every --batch seconds (0.5 with a live
output, 2 with --save alone): a recording of few, large chunks.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from urllib.parse import unquote, urlsplit

from lmsim_zenoh.core.options import UsageError, opt
from lmsim_zenoh.runtime.catchup import GapFetch
from lmsim_zenoh.runtime.node import LogicBase, NodeDef, Out, Port
from lmsim_zenoh.wire import protocol as P

log = logging.getLogger("lmsim.viewer")
RERUN_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://", "http://", "https://")
REACH_TIMEOUT_S = 2.0
FINAL_QUIET_S = 0.3  # on stop: keep draining until nothing arrived for this long ...
FINAL_MAX_S = 1.5  # ... or this long at most (the supervisor kills after 3 s)
SERVER_START_S = 20.0  # `rerun --serve-web` starting up
EVERY = 10  # heavy frames on every 10th step: 2 a second live (the rerun_log default)
LIVE_BATCH_S = 0.5  # a live view lags by this at most (Rerun's own batcher holds data for 0.2 s anyway)
SAVE_BATCH_S = 2.0  # --save alone: nobody watches, fewer chunks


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
        raise UsageError(f"--rerun-connect: no host in {url!r}")
    try:
        port = parts.port
    except ValueError:
        raise UsageError(f"--rerun-connect: bad port in {url!r}") from None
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


def port_free(host: str, port: int) -> bool:
    """True when a TCP listener may bind ``host:port`` (nothing listens there)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
        return True


def free_port(host: str, avoid: int = 0) -> int:
    """A port free on ``host`` (the system's pick), other than ``avoid``."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    while True:
        with socket.socket(family) as s:
            s.bind((host, 0))
            port = s.getsockname()[1]
        if port != avoid:
            return port


def _rerun_binary() -> str:
    """The ``rerun`` program itself (the rerun-sdk wheel ships it in ``rerun_cli``; the ``rerun`` script on
    PATH is a Python wrapper that would leave it running when the wrapper is stopped)."""
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).with_name("rerun")
        if exe.is_file():
            return str(exe)
    except ImportError:
        pass
    return shutil.which("rerun") or "rerun"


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



@dataclass(frozen=True)
class ViewerNodeOptions:
    spawn: bool = opt(False, "start the native Rerun viewer (needs a display)")
    serve: bool = opt(False, "serve gRPC + the web viewer and print their URLs")
    rerun_connect: str | None = opt(None, "log to a running Rerun viewer, e.g. rerun+http://HOST:9876/proxy (or "
                                    "its web viewer link)", metavar="URL")
    save: str | None = opt(None, "record to FILE.rrd (as lmsim demo --rrd; --save is the old spelling)",
                           metavar="FILE", run="save", flag="--rrd", short="--save")
    grpc_port: int = opt(9876, "gRPC port")
    web_port: int = opt(9090, "--serve: web viewer port")
    serve_host: str = opt("127.0.0.1", "--serve: the address the gRPC server and the web viewer listen on "
                          "(0.0.0.0: every interface, for other machines; there is no authentication)",
                          metavar="HOST")
    memory_limit: str = opt("512MiB", "--serve: data kept for late viewers (oldest dropped first)")
    n_sigma: float = opt(2.0, "covariance ellipses at n sigma")
    every: int = opt(EVERY, "draw the ellipses, estimated landmarks and rays of the steps that are multiples of K",
                     metavar="K")
    batch: float | None = opt(None, "seconds between two sends of an entity's rows (default: 0.5 with a live "
                              "output, 2 with --save alone)", metavar="S")
    fps: float = opt(30.0, "batches drawn per second at most (every pose is logged anyway)")
    nice: int = opt(10, "CPU niceness increment of this process, so drawing yields to the simulation (0: none)")

    def check(self) -> None:
        if self.n_sigma <= 0 or self.fps <= 0:
            raise ValueError("--n-sigma and --fps must be positive")
        if self.every < 1 or (self.batch is not None and not self.batch >= 0):
            raise ValueError("--every must be >= 1 and --batch >= 0 seconds")
        if self.rerun_connect is not None and not self.rerun_connect.lower().startswith(RERUN_SCHEMES):
            raise ValueError(f"--rerun-connect: expected a Rerun URL ({', '.join(RERUN_SCHEMES)}...), "
                             f"got {self.rerun_connect!r}")


class ViewerLogic(LogicBase):
    """Feeds decoded messages to :class:`~lmsim_zenoh.tools.rerun_log.SimViewer` and draws at most ``fps`` batches/s."""

    linger_s = FINAL_MAX_S  # on stop, draw what still arrives (the last steps of a headless run)
    linger_quiet_s = FINAL_QUIET_S

    def __init__(self, o: ViewerNodeOptions) -> None:
        self.o = o
        self.url = grpc_url(o.rerun_connect) if o.rerun_connect else None
        self.spawn, self.serve = o.spawn, o.serve
        if not (o.spawn or o.serve or self.url or o.save):
            self.spawn, self.serve = has_display(), not has_display()
        if self.spawn and not has_display():
            raise UsageError("--spawn needs a display (DISPLAY or WAYLAND_DISPLAY); use --serve or --rrd FILE")
        if self.url is not None:
            check_reachable(self.url)
        self.viewer = None
        self.server: subprocess.Popen | None = None  # `rerun --serve-web` for --serve
        self.next_frame = 0.0
        self.t_report = 0.0
        self.last_skipped = 0
        # --rrd: the recording catches up, asking the histories for the true poses and filter states its
        # subscriptions missed (a live view only skips them).
        self.run: str | None = None
        self.gaps = GapFetch(lambda: self.run) if o.save else None

    def start(self, ctx, now: float) -> list[Out]:
        super().start(ctx, now)
        if self.o.save:
            Path(self.o.save).parent.mkdir(parents=True, exist_ok=True)
        if self.o.nice:
            os.nice(self.o.nice)
        self.viewer = self._open_recording()
        self.t_report = now
        return []

    def handle(self, key: str, msg, now: float) -> list[Out]:
        if key.startswith(P.NODES + "/"):
            node = P.printable(key.split(P.NODES + "/", 1)[-1])  # anyone can declare a token: any text
            self.viewer.event(f"node {'joined' if msg else 'left'}: {node}", "INFO" if msg else "WARN")
        else:
            if key == P.TRUTH_INIT:
                self.run = msg.run
            elif self.gaps is not None and (key == P.TRUTH_POSE or key.startswith(P.FILTER_STATE + "/")) \
                    and msg.run in (None, self.run):
                self.gaps.note(key, msg.step)
            self.viewer.push(key, msg)
        return []

    def on_fetched(self, key: str, fetched: P.Fetched, now: float) -> list[Out]:
        if self.gaps is not None:
            self.gaps.on_fetched(key, fetched, now)
        return []

    def tick(self, now: float) -> list[Out]:
        self.next_frame = now + 1.0 / self.o.fps
        v = self.viewer
        v.report_decode_errors(self.ctx.decode_errors())
        v.drain()
        if now - self.t_report >= 10.0:
            if v.skipped > self.last_skipped:
                self.ctx.log.info("skipped %d frame(s) in the last %.0f s to keep up (%s)",
                                  v.skipped - self.last_skipped, now - self.t_report, v.summary())
            self.last_skipped, self.t_report = v.skipped, now
        return self.gaps.requests(now) if self.gaps is not None else []

    def deadline(self) -> float:
        return self.next_frame

    def status(self) -> str:
        if self.viewer is None:
            return ""
        caught = self.gaps.status(time.monotonic()) if self.gaps is not None else ""
        return self.viewer.summary() + (f"; {caught}" if caught else "")

    def _start_server(self) -> str:
        """Rerun's own server (gRPC proxy + web viewer) bound to --serve-host; returns the URL to log to.

        The SDK's server sink and web viewer always listen on every interface; the ``rerun`` program
        binds where it is told. It runs under the guard, so it dies with this node."""
        o = self.o = self._free_ports(self.o)
        exe = _rerun_binary()
        argv = [exe, "--serve-web", "--bind", o.serve_host, "--port", str(o.grpc_port), "--web-viewer-port",
                str(o.web_port), "--server-memory-limit", o.memory_limit]
        self.server = subprocess.Popen([sys.executable, "-m", "lmsim_zenoh.runtime.guard", str(os.getpid()), *argv],
                                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                       stdin=subprocess.DEVNULL, start_new_session=True)
        local = "127.0.0.1" if o.serve_host in ("0.0.0.0", "::", "localhost") else o.serve_host
        end = time.monotonic() + SERVER_START_S
        while time.monotonic() < end:
            if self.server.poll() is not None:
                raise UsageError(f"the Rerun server could not start on {o.serve_host}:{o.grpc_port} "
                                 f"(ports {o.grpc_port}/{o.web_port} in use?)")
            try:
                with socket.create_connection((local, o.grpc_port), timeout=0.5):
                    if self.server.poll() is None:  # ours that answered, not one that died on a taken port
                        return f"rerun+http://{local}:{o.grpc_port}/proxy"
            except OSError:
                time.sleep(0.1)
        raise UsageError(f"the Rerun server did not listen on {o.serve_host}:{o.grpc_port} in {SERVER_START_S:.0f} s")

    def _free_ports(self, o: ViewerNodeOptions) -> ViewerNodeOptions:
        """``o`` with a free port for each of --grpc-port and --web-port that is taken (a second viewer: its
        server would die on the taken port, and it would log to the first viewer's as if its own), said."""
        grpc, web = o.grpc_port, o.web_port
        if not port_free(o.serve_host, grpc):
            grpc = free_port(o.serve_host)
        if not port_free(o.serve_host, web) or web == grpc:
            web = free_port(o.serve_host, avoid=grpc)
        if (grpc, web) != (o.grpc_port, o.web_port):
            self.ctx.log.warning("port %s on %s is taken (another viewer?): serving on gRPC port %d and web port %d "
                                 "instead", "/".join(str(p) for p, q in ((o.grpc_port, grpc), (o.web_port, web))
                                                     if p != q), o.serve_host, grpc, web)
        return replace(o, grpc_port=grpc, web_port=web)

    def close(self) -> None:
        try:
            self._close_recording()
        finally:
            if self.server is not None and self.server.poll() is None:
                self.server.terminate()
                try:
                    self.server.wait(1.0)
                except subprocess.TimeoutExpired:
                    self.server.kill()

    def _close_recording(self) -> None:
        if self.viewer is None:
            return
        self.viewer.close()
        try:
            self.viewer.rec.flush(timeout_sec=1.0)
        except Exception as e:  # a viewer that went away must not turn a clean stop into a failure
            self.ctx.log.warning("flush: %s", e)
        self.viewer.rec.disconnect()

    def _open_recording(self):
        import rerun as rr

        from lmsim_zenoh.tools.rerun_log import SimViewer, ViewerOptions

        o, log = self.o, self.ctx.log
        rec = rr.RecordingStream("lmsim", recording_id=None)
        live = self.spawn or self.url or self.serve
        batch = o.batch if o.batch is not None else LIVE_BATCH_S if live else SAVE_BATCH_S
        viewer = SimViewer(rec, ViewerOptions(n_sigma=o.n_sigma, every=o.every, batch_s=batch))
        sinks = []
        if self.spawn:
            rr.spawn(port=o.grpc_port, connect=False, memory_limit="50%")
            sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{o.grpc_port}/proxy"))
            log.info("spawned the Rerun viewer on port %d", o.grpc_port)
        if self.url:
            sinks.append(rr.GrpcSink(self.url))
            log.info("logging to the Rerun viewer at %s", self.url)
        if self.serve:
            sinks.append(rr.GrpcSink(self._start_server()))
        if o.save:
            sinks.append(rr.FileSink(o.save))
            log.info("recording to %s", o.save)
        rec.set_sinks(*sinks, default_blueprint=viewer.blueprint())
        if self.serve:
            o = self.o  # with the ports it really got
            exposed = o.serve_host not in ("127.0.0.1", "localhost", "::1")
            host = (_host_ip() if o.serve_host in ("0.0.0.0", "::") else o.serve_host) if exposed else "127.0.0.1"
            grpc = f"rerun+http://{host}:{o.grpc_port}/proxy"
            log.info("serving on %s (%s): open http://%s:%d/?url=%s in a browser, or run `rerun %s`", o.serve_host,
                     "reachable from other machines, no authentication" if exposed else
                     "this machine only; --serve-host 0.0.0.0 for other machines", host, o.web_port, grpc, grpc)
        viewer.start()
        return viewer


NODE = NodeDef(
    command="viewer", summary="Rerun live viewer of truth and estimates", options=ViewerNodeOptions,
    inputs=lambda o: (Port(P.TRUTH_INIT), Port(P.TRUTH_LANDMARKS), Port(P.GRID),
                      *(Port(k, observe=True) for k in (P.TRUTH_POSE, P.MEAS, f"{P.FILTER_STATE}/*", P.PLAN_PATH,
                                                        P.PLAN_GOAL, P.PLAN_GOAL_ACK)),
                      Port(f"{P.NODES}/**", observe=True)),
    outputs=lambda o: (),
    make=ViewerLogic)
