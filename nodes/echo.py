"""``lmsim echo KEY``: print each payload on KEY as one JSON line (like ``ros2 topic echo``).

KEY is relative to the namespace and may be a wildcard (``sim/truth/**``, ``filter/state/*``).
Latched keys print their value at once, and so do the keys whose newest sample is kept for late
joiners (``filter/state/*``, ``filter/smoothed/*``): ``lmsim echo filter/state/ekf_slam -n 1`` shows
a filter's newest state even when its run stands still; per-step keys print from now on (their
history is the filters' to replay). Malformed payloads are printed to stderr with the reason.
``--raw`` adds the payload's msgpack bytes as hex (``"msgpack"``) beside the JSON fields, and prints
malformed payloads too, with their bytes and the reason (``"error"``).
"""

from __future__ import annotations

import json
import logging
import os
import sys
import threading
import time
from dataclasses import dataclass

import msgpack
import zenoh

from lmsim_zenoh.core.options import opt
from lmsim_zenoh.runtime.bus import Bus, BusConfig
from lmsim_zenoh.runtime.keys import check_key
from lmsim_zenoh.runtime.node import Tool
from lmsim_zenoh.wire import protocol as P

log = logging.getLogger("lmsim.echo")
QUIET_SAY_S = 2.0  # seconds between "no messages yet" lines on stderr while nothing has come


@dataclass(frozen=True)
class EchoOptions:
    key: str = opt("", "key to print, e.g. sim/meas, sim/truth/**, filter/state/ekf_slam", positional=True)
    count: int = opt(0, "exit after this many payloads (0: never)", short="-n")
    raw: bool = opt(False, "add the msgpack bytes as hex (field \"msgpack\"); malformed payloads too, with the reason")
    no_validate: bool = opt(False, "print payloads without validating them")
    no_bytes: bool = opt(False, "elide binary fields (grid cells, images)")
    any_key: bool = opt(False, "KEY need not match a protocol key (another application's; so with --raw)")


def _latched_keys(pattern: str) -> list[str]:
    pat = zenoh.KeyExpr(pattern)
    return [k for k in P.LATCHED if pat.intersects(zenoh.KeyExpr(k))]


def _json_line(args: EchoOptions, key: str, payload: bytes) -> str | None:
    """The JSON line of a payload; None for a malformed one without --raw (said on stderr)."""
    head = {"key": key, "msgpack": payload.hex()} if args.raw else {"key": key}
    try:
        if args.no_validate:
            d = msgpack.unpackb(payload, raw=False)
        else:
            d = P.decode(key, payload).to_wire()
    except Exception as e:
        if not args.raw:
            print(f"{P.printable(key)}: malformed payload: {P.printable(e, None)}", file=sys.stderr, flush=True)
            return None
        d = {"error": f"malformed payload: {e}"}
    if args.no_bytes and isinstance(d, dict):
        d = {k: (f"<{len(v)} bytes>" if isinstance(v, bytes) else v) for k, v in d.items()}
    body = P.to_json_compatible(d if isinstance(d, dict) else {"value": d})
    return json.dumps({**head, **body}, default=str, separators=(",", ":"))


class _Printer:
    """Prints payloads as JSON lines (from any callback thread) until ``count`` are printed (0: never) or
    stdout's reader went away (``closed``: `lmsim echo KEY | head -n 2`); then ``done`` is set."""

    def __init__(self, args: EchoOptions) -> None:
        self.args = args
        self.done = threading.Event()
        self.count = 0
        self.closed = False
        self._lock = threading.Lock()

    def __call__(self, key: str, payload: bytes) -> None:
        line = _json_line(self.args, key, payload)
        if line is None:
            return
        with self._lock:
            if self.done.is_set():
                return
            try:
                print(line, flush=True)
            except BrokenPipeError:
                self.closed = True
                self.done.set()
                return
            self.count += 1
            if self.args.count and self.count >= self.args.count:
                self.done.set()


def run(args: EchoOptions, bc: BusConfig) -> int:
    check_key(args.key, args.any_key or args.raw)
    on_payload = _Printer(args)
    with Bus(bc, "echo", log) as bus:
        latched = _latched_keys(args.key)
        for k in latched:
            bus.subscribe_raw_latched(k, on_payload)
        bus.subscribe_raw(args.key, lambda k, p: None if k in latched else on_payload(k, p),
                          history="last" if P.history_of(args.key) == "last" else "")
        t0 = said = time.monotonic()
        while not on_payload.done.wait(0.5):  # timed: signals are handled whichever thread they hit
            if on_payload.count == 0 and time.monotonic() - said >= QUIET_SAY_S:  # as hz's "no messages yet"
                said = time.monotonic()
                log.info("%s: no messages yet (%.0f s; `lmsim nodes` lists who runs)", P.printable(args.key),
                         said - t0)
    if on_payload.closed:  # a closed pipe is a normal end: no traceback at the final flush, status 0
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0


TOOL = Tool("echo", "print decoded payloads of a key as JSON lines", EchoOptions, run, one_shot=True)
