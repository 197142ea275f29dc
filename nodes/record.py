"""``lmsim record OUT.mcap [KEY ...]``: record keys to an MCAP file (like ``ros2 bag record``).

KEYs are key expressions relative to the namespace (default: every key). Each key is a JSON channel
with the key's JSON Schema, which Foxglove and the ``mcap`` CLI decode, and a ``msgpack/KEY`` channel
with the original bytes, which ``lmsim replay`` publishes again. Latched keys come from their
publisher's cache and per-step keys from their history, so a recorder started late still records
the map, the initial state and every step the history holds (``--live``: only what comes from now
on). Chunks are flushed every ``--flush`` seconds: after a kill -9 the file reads up to the last
flushed chunk; Ctrl-C or SIGTERM finish it cleanly (summary and index).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from lmsim_zenoh.core.options import WORDS, opt
from lmsim_zenoh.runtime.bus import Bus, BusConfig, UsageError
from lmsim_zenoh.runtime.catchup import CatchUp
from lmsim_zenoh.runtime.node import Tool
from lmsim_zenoh.runtime.retry import fetch_answer
from lmsim_zenoh.tools.mcap_io import CHUNK_SIZE, COMPRESSION, FLUSH_S, McapWriter, key_counts
from lmsim_zenoh.wire import protocol as P

log = logging.getLogger("lmsim.record")
REPORT_S = 10.0


@dataclass(frozen=True)
class RecordOptions:
    out: str = opt("", "the MCAP file to write", positional=True, metavar="OUT.mcap")
    keys: WORDS = opt((), "keys to record, e.g. sim/meas 'filter/state/*' (default: every key)", positional=True,
                      metavar="KEY")
    live: bool = opt(False, "record only what is published from now on (no history; latched keys still)")
    json_only: bool = opt(False, "no msgpack/KEY channels: a smaller file; replay re-encodes the JSON")
    flush: float = opt(FLUSH_S, "seconds between chunk flushes (what a kill -9 can lose)")
    chunk_size: int = opt(CHUNK_SIZE, "uncompressed bytes per chunk")
    compression: str = opt("zstd", "chunk compression", choices=tuple(COMPRESSION))
    foxglove: bool = opt(False, "also write foxglove/... channels in Foxglove's schemas (SceneUpdate, PosesInFrame, "
                         "FrameTransform) for its 3D panel; needs the [foxglove] extra")

    def check(self) -> None:
        if not self.out:
            raise ValueError("give the output file: lmsim record OUT.mcap [KEY ...]")
        if not self.flush > 0:
            raise ValueError("--flush must be > 0 seconds")
        if self.chunk_size < 1024:
            raise ValueError("--chunk-size must be >= 1024 bytes")


@dataclass(frozen=True)
class Subscription:
    """One subscription of a recording: a key (pattern) with its QoS, and which keys it takes."""

    key: str
    latched: bool
    history: str
    accept: Callable[[str], bool]


def _intersects(patterns: tuple[str, ...], key: str) -> bool:
    k = zenoh.KeyExpr(key)
    return any(zenoh.KeyExpr(p).intersects(k) for p in patterns)


def subscriptions(patterns: tuple[str, ...], live: bool = False) -> list[Subscription]:
    """What recording ``patterns`` subscribes to: each protocol key they cover with its publisher's QoS
    (latched keys with the cache, per-step keys with their history unless ``live``), ``filter/state/*``
    filtered by the patterns, and the patterns themselves for keys outside the protocol."""
    subs: list[Subscription] = []
    fixed: set[str] = set()
    for key, spec in P.KEYS.items():
        if key == P.FILTER_STATE:
            continue
        if _intersects(patterns, key):
            fixed.add(key)
            subs.append(Subscription(key, spec.latched, "" if live or spec.latched else spec.history,
                                     lambda k: True))
    states = f"{P.FILTER_STATE}/*"
    has_states = _intersects(patterns, states)
    if has_states:
        subs.append(Subscription(states, False, "" if live else P.KEYS[P.FILTER_STATE].history,
                                 lambda k: _intersects(patterns, k)))

    def other(k: str) -> bool:
        in_states = has_states and k.startswith(P.FILTER_STATE + "/") and "/" not in k[len(P.FILTER_STATE) + 1:]
        return k not in fixed and not in_states

    subs += [Subscription(p, False, "", other) for p in patterns]
    return subs


def subscribe_recording(bus: Bus, writer: McapWriter, patterns: tuple[str, ...], live: bool = False) -> None:
    """Record ``patterns`` from ``bus`` into ``writer``: the callbacks only queue the payloads; the
    writer's thread decodes them (a malformed one is counted, logged and dropped) and writes them."""
    def on_reject(k: str, why: str) -> None:
        bus.stats.decode_errors[bus.counted_key(k)] += 1
        try:  # rate-limited per protocol key, so forged keys by the thousand are not as many topics
            topic = P.key_spec(k).key
        except KeyError:
            topic = "other"
        bus.warn(topic, f"dropped malformed payload on {P.printable(k)}: {P.printable(why)}")

    writer.on_reject = on_reject
    for s in subscriptions(patterns, live):
        def on_payload(k: str, payload: bytes, s: Subscription = s) -> None:
            if s.accept(k):
                writer.submit(k, payload)

        if s.latched:
            bus.subscribe_raw_latched(s.key, on_payload)
        else:
            bus.subscribe_raw(s.key, on_payload, history=s.history)


QUIET_S = 1.0  # a key that recorded no new step this long is asked for the steps up to the newest sim/meas
PROBE_S = 2.0  # a quiet key's history is asked how far it is at most this often
PROBE_TIMEOUT_S = 2.0


class RecordingGaps:
    """What a recording lacks of the per-step keys with an on-disk history (``protocol.stored``): the holes
    below each key's newest step, and once a key has been quiet for QUIET_S, the steps up to the newest
    ``sim/meas`` (the run's progress) and up to the newest step its own history says it keeps (asked every
    PROBE_S: a recorder whose live feed stopped altogether, after its links were closed, still learns that the
    run went on). Fed to :class:`~lmsim_zenoh.runtime.catchup.CatchUp`; what it fetches is recorded like a live
    payload (a step already recorded is not written twice)."""

    def __init__(self, writer: McapWriter, accept: Callable[[str], bool], bus: Any = None,
                 run: Callable[[], str | None] = lambda: None) -> None:
        self.writer, self.accept, self.bus, self.run = writer, accept, bus, run
        self.heard: dict[str, int] = {}  # key -> the newest step its history said it keeps
        self._probed: dict[str, float] = {}

    def lacking(self, now: float, probe: bool = True) -> dict[str, np.ndarray]:
        """By key, the steps the recording lacks at ``now``; ``probe``: ask the quiet keys' histories how far they
        are (the catch-up thread does; a check of what is still lacking need not wait on the bus)."""
        w = self.writer
        with w._lock:
            tops = {k: t for k, t in w.top_step.items() if P.stored(k) and not k.startswith(P.FILTER_SMOOTHED)
                    and self.accept(k)}
            quiet = {k for k in tops if now - w.t_top.get(k, now) >= QUIET_S}
        for k in sorted(quiet) if probe else ():
            self._probe(k, tops[k])
        with w._lock:
            run_top = w.top_step.get(P.MEAS, 0)
            out = {}
            for k, top in tops.items():
                top = w.top_step.get(k, top)
                hi = max(top, run_top, self.heard.get(k, 0)) if k in quiet else top
                have = w.steps.get(k, set())
                miss = np.array([s for s in range(1, hi + 1) if s not in have], np.int64) if len(have) < hi else \
                    np.zeros(0, np.int64)
                if miss.size:
                    out[k] = miss
        return out

    def _probe(self, key: str, top: int) -> None:
        """Ask ``key``'s history for the step after ``top`` (delivered if it has it) and how far it is; what it
        says is taken at most MAX_AHEAD beyond ``top`` (a forged answer cannot make the recording lack
        unbounded steps)."""
        t = time.monotonic()
        if self.bus is None or t - self._probed.get(key, -PROBE_S) < PROBE_S:
            return
        self._probed[key] = t
        msgs, res = fetch_answer(self.bus, P.Fetch(key, top + 1, top + 1, self.run()), log, PROBE_TIMEOUT_S)
        for m in msgs:
            self.deliver(key, m)
        if res.last is not None and res.last > self.heard.get(key, 0):
            self.heard[key] = min(res.last, top + P.MAX_AHEAD)

    def deliver(self, key: str, msg: Any) -> None:
        with self.writer._lock:
            if msg.step in self.writer.steps.get(key, ()):
                return
        self.writer.submit(key, P.encode(msg))


def check_patterns(patterns: tuple[str, ...]) -> tuple[str, ...]:
    for p in patterns:
        try:
            zenoh.KeyExpr(p)
        except Exception:
            raise UsageError(f"bad key expression {p!r}") from None
    return patterns or ("**",)


def open_writer(path: str, bc: BusConfig, **kw: Any) -> McapWriter:
    out = Path(path)
    if out.is_dir():
        raise UsageError(f"{path} is a directory; give a file name, e.g. {out / 'run.mcap'}")
    if not out.parent.is_dir():
        raise UsageError(f"no such directory: {out.parent}")
    try:
        return McapWriter(out, namespace=bc.namespace, **kw)
    except OSError as e:
        raise UsageError(f"cannot write {path}: {e.strerror or e}") from None
    except ImportError as e:  # foxglove=True without Foxglove's schema package
        raise UsageError(f"--foxglove needs the [foxglove] extra (pip install 'lmsim-zenoh[foxglove]'): {e}") from None


def run(o: RecordOptions, bc: BusConfig) -> int:
    patterns = check_patterns(o.keys)
    writer = open_writer(o.out, bc, chunk_size=o.chunk_size, compression=o.compression,
                         keep_msgpack=not o.json_only, flush_s=o.flush, metadata={"keys": " ".join(patterns)},
                         foxglove=o.foxglove)
    stop = threading.Event()
    try:
        with Bus(bc, "record", log) as bus:
            catch = None
            try:
                subscribe_recording(bus, writer, patterns, live=o.live)
                bus.announce()
                if not o.live:  # what the live subscriptions miss (paused, cut off) is fetched from the histories
                    gaps = RecordingGaps(writer, lambda k: _intersects(patterns, k), bus)
                    catch = CatchUp(bus, gaps.lacking, gaps.deliver, log=log).start()
                log.info("recording %s to %s", " ".join(patterns), o.out)
                last = time.monotonic()
                caught = True
                # Until Ctrl-C or SIGTERM (KeyboardInterrupt or Shutdown, raised here); the wait is timed so
                # that a signal is handled whichever thread it hits.
                while not stop.wait(0.5):
                    behind = catch.status() if catch is not None else ""
                    if time.monotonic() - last >= REPORT_S:
                        log.info("%s%s", _status(writer), f"; {behind}" if behind else "")
                        last = time.monotonic()
                    if caught == bool(behind):  # the status line says when it falls behind and when it caught up
                        caught = not behind
                        if caught:
                            log.info("caught up: every step of the per-step keys up to sim/meas step %d recorded",
                                     writer.top_step.get(P.MEAS, 0))
            finally:
                if catch is not None:
                    catch.stop()
                writer.close()  # before the session closes: callbacks still arriving are ignored
    finally:
        writer.close()
        log.info("wrote %s: %s", o.out, _status(writer))
    return 0


def _status(w: McapWriter) -> str:
    left = f"; {w.left_out_status()}" if w.left_out else ""
    if not w.counts:
        return "nothing recorded yet" + left
    fox = f"; Foxglove: {key_counts(w.fox_counts)}" if w.fox_counts else ""
    return f"{sum(w.counts.values())} messages: {key_counts(w.counts)}{fox}{left}"


TOOL = Tool("record", "record keys to an MCAP file (JSON per the schemas + the msgpack bytes)", RecordOptions, run)
