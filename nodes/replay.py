"""``lmsim replay IN.mcap``: publish a recording's payloads again (like ``ros2 bag play``).

The original msgpack bytes are published on their keys (under this command's ``--namespace``), each
key declared as its publisher declared it: latched keys with the one-sample cache, so a node started
after the replay began still gets the map and the initial state, per-step keys with a history that
holds every recorded step, so a filter started late (or slow) still receives every step in order.
``--rate R`` plays at R times the recorded sim time rate; ``--fast`` as fast as the subscribers take
(lossless publishers: a slow subscriber slows the replay, nothing is dropped). ``--start STEP`` skips
the per-step payloads before STEP but still publishes the latched keys. After the last payload the
publishers stay for ``--linger`` seconds, so late subscribers can still fetch the history.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import zenoh

from lmsim_zenoh.core.options import WORDS, opt
from lmsim_zenoh.runtime.bus import Bus, BusConfig, Publisher, UsageError
from lmsim_zenoh.runtime.node import Tool
from lmsim_zenoh.tools.mcap_io import RecordingError, key_counts
from lmsim_zenoh.tools.playback import Pacer, Plan, payload_step, plan, replay_stream
from lmsim_zenoh.wire import protocol as P

log = logging.getLogger("lmsim.replay")
MATCH_WAIT_S = 1.0  # for subscribers of keys without history (their first payloads would be lost)
REPORT_S = 10.0


@dataclass(frozen=True)
class ReplayOptions:
    input: str = opt("", "the MCAP recording (lmsim record, lmsim demo --mcap)", positional=True, metavar="IN.mcap")
    rate: float = opt(1.0, "play at R times the recorded sim time rate", metavar="R")
    fast: bool = opt(False, "as fast as the subscribers take (never drops)")
    keys: WORDS = opt((), "replay only these keys (key expressions, e.g. 'sim/**'; default: every recorded key)",
                      metavar="KEY")
    start: int = opt(0, "skip per-step payloads before this step (latched keys are still published)",
                     metavar="STEP")
    linger: float = opt(2.0, "seconds to keep serving the history after the last payload (inf: until Ctrl-C)")
    any_key: bool = opt(False, "also replay keys outside the protocol (never keys with wildcards or empty chunks)")

    def check(self) -> None:
        if not self.input:
            raise ValueError("give the recording: lmsim replay IN.mcap")
        if not (self.rate > 0 and math.isfinite(self.rate)):
            raise ValueError("--rate must be a positive number")
        if self.start < 0:
            raise ValueError("--start must be >= 0")
        if not self.linger >= 0:
            raise ValueError("--linger must be >= 0 seconds")


def _matcher(patterns: tuple[str, ...]):
    exprs = []
    for p in patterns:
        try:
            exprs.append(zenoh.KeyExpr(p))
        except Exception:
            raise UsageError(f"bad key expression {p!r}") from None
    if not exprs:
        return lambda key: True
    # includes, not intersects: the resolved key must lie in the selection (a recorded '**' intersects all)
    return lambda key: any(e.includes(zenoh.KeyExpr(key)) for e in exprs)


def run(o: ReplayOptions, bc: BusConfig) -> int:
    pl, match = _plan(o)
    stop = threading.Event()
    with Bus(bc, "replay", log) as bus:
        pubs: dict[str, Publisher] = {}
        for k in pl.keys.values():
            pubs[k.key] = bus.publisher(k.key, latched=k.latched, history="" if k.latched else k.history,
                                        cache=max(k.count, P.DEFAULT_HISTORY) if k.history == "full" else None)
        bus.announce()
        _await_subscribers([pubs[k.key] for k in pl.keys.values() if not k.latched and not k.history], stop)
        steps = f"steps {pl.steps[0]}-{pl.steps[1]}" if pl.steps else "no steps"
        log.info("replaying %s: %s, %s%s", o.input, key_counts({k: i.count for k, i in pl.keys.items()}), steps,
                 f" (skipping {pl.skipped} payloads before step {o.start})" if pl.skipped else "")
        for r in pl.first_latched:
            pubs[r.key].put_raw(r.payload)
        t0 = time.monotonic()
        n, top = _play(o, match, pubs, stop, len(pl.first_latched))
        dt = time.monotonic() - t0
        per_s = f", {(pl.steps[1] - pl.steps[0] + 1) / dt:.0f} steps/s" if pl.steps and dt > 0 else ""
        log.info("replayed %d payloads in %.2f s%s; serving the history for %s s", n, dt, per_s, o.linger)
        end = time.monotonic() + o.linger
        while time.monotonic() < end:  # timed waits: a signal is handled whichever thread it hits
            stop.wait(min(0.5, end - time.monotonic()))
    return _verdict(o, pl, n, top)


def _verdict(o: ReplayOptions, pl: Plan, n: int, top: int | None) -> int:
    """0 when the whole selection was replayed; else one line saying how much was and why not, and 1."""
    reasons = []
    if pl.reading.truncated:
        reasons.append(f"the file could not be read past that: {pl.reading.error}")
    if pl.refused:
        keys = ", ".join(f"{P.printable(k, 40)!r} ({why})" for k, why in pl.refused_keys.items())
        reasons.append(f"left out {pl.refused.total()} payloads on keys it does not replay: {keys}"
                       + ("" if o.any_key else "; --any-key replays keys outside the protocol"))
    if not reasons:
        return 0
    steps = f" (up to step {top})" if top is not None else ""
    log.error("%s: replayed only %d payloads%s; %s", o.input, n, steps, "; ".join(reasons))
    return 1


def _plan(o: ReplayOptions) -> tuple[Plan, Callable[[str], bool]]:
    """(the recording's plan: its keys, steps and first latched payloads; the --keys matcher); UsageError
    when it is not a recording."""
    if not Path(o.input).is_file():
        raise UsageError(f"no such file: {o.input}")
    match = _matcher(o.keys)
    try:
        pl = plan(o.input, match, o.start, o.any_key)
    except RecordingError as e:
        raise UsageError(str(e)) from None
    if pl.reading.truncated:
        log.warning("%s is damaged or cut short (%s): replaying what comes before", o.input, pl.reading.error)
    if not pl.keys and not pl.reading.truncated and not pl.refused:
        raise UsageError(f"{o.input}: no recorded payloads" + (f" on {' '.join(o.keys)}" if o.keys else ""))
    return pl, match


def _await_subscribers(plain: list[Publisher], stop: threading.Event) -> None:
    """Up to MATCH_WAIT_S for a subscriber of one of the keys without history (its first payloads would be lost)."""
    if plain:
        end = time.monotonic() + MATCH_WAIT_S
        while time.monotonic() < end and not any(p.matched() for p in plain):
            stop.wait(0.01)


MAX_WAIT_S = 3600.0  # the longest one pause between payloads may be (their times are checked, this is a bound)


def _play(o: ReplayOptions, match, pubs: dict[str, Publisher], stop: threading.Event,
          n: int) -> tuple[int, int | None]:
    """Publish the recorded payloads, paced by their sim time (``--rate``, ``--fast``); ``n`` were published
    before: returns how many are now, and the newest step published."""
    last_report = time.monotonic()
    pacer = Pacer(math.inf if o.fast else o.rate)
    top = None
    for r in replay_stream(o.input, match, o.start, o.any_key):
        now = time.monotonic()
        due = pacer.due(now, r.publish_time)
        if due > now and stop.wait(min(due - now, MAX_WAIT_S)):
            break
        pub = pubs[r.key]
        step = payload_step(r.payload) if pub.history is not None else None
        pub.put_raw(r.payload, step)
        n += 1
        top = step if step is not None and (top is None or step > top) else top
        if now - last_report >= REPORT_S:
            log.info("replayed %d payloads", n)
            last_report = now
    return n, top


TOOL = Tool("replay", "publish an MCAP recording's payloads again (latched keys latched)", ReplayOptions, run)
