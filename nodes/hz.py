"""``lmsim hz KEY``: the rate of a key's payloads, like ``ros2 topic hz``.

Every ``--period`` seconds, per key the pattern matches: the average rate and the min, max and
standard deviation of the interval between arrivals over the last ``--window`` intervals. Counts
what arrives from now on (no history), malformed payloads included.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from dataclasses import dataclass

from lmsim_zenoh.core.options import opt
from lmsim_zenoh.runtime.bus import Bus, BusConfig
from lmsim_zenoh.runtime.keys import check_key
from lmsim_zenoh.runtime.node import Tool
from lmsim_zenoh.tools.rates import RateWindow
from lmsim_zenoh.wire import protocol as P

log = logging.getLogger("lmsim.hz")


@dataclass(frozen=True)
class HzOptions:
    key: str = opt("", "key (or key expression) to measure, e.g. sim/meas", positional=True)
    window: int = opt(10_000, "intervals the statistics are over")
    period: float = opt(1.0, "seconds between reports")
    count: int = opt(0, "exit after this many reports (0: never)", short="-n")
    any_key: bool = opt(False, "KEY need not match a protocol key (another application's)")

    def check(self) -> None:
        if not self.key:
            raise ValueError("give the key: lmsim hz KEY")
        if self.window < 1:
            raise ValueError("--window must be >= 1")
        if not self.period > 0:
            raise ValueError("--period must be > 0 seconds")
        if self.count < 0:
            raise ValueError("--count must be >= 0")


def run(o: HzOptions, bc: BusConfig) -> int:
    check_key(o.key, o.any_key)
    windows: dict[str, RateWindow] = {}
    lock = threading.Lock()

    def on_payload(key: str, payload: bytes) -> None:
        now = time.monotonic()
        with lock:
            w = windows.get(key)
            if w is None:
                w = windows[key] = RateWindow(o.window)
            w.add(now)

    stop = threading.Event()
    reports = 0
    with Bus(bc, "hz", log) as bus:
        bus.subscribe_raw(o.key, on_payload)
        bus.announce()
        nxt = time.monotonic() + o.period
        try:
            while not o.count or reports < o.count:
                while (left := nxt - time.monotonic()) > 0:  # timed waits: signals reach the main thread
                    stop.wait(min(left, 0.5))
                nxt += o.period
                with lock:
                    lines = []
                    for key in sorted(windows):
                        w = windows[key]
                        s = w.summary() if w.fresh() else None
                        lines.append(f"{P.printable(key)}: " + (s.line() if s else "no new messages"))
                print("\n".join(lines) if lines else f"{o.key}: no messages yet", flush=True)
                reports += 1
        except BrokenPipeError:  # `lmsim hz KEY | head`: a normal end
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0


TOOL = Tool("hz", "print the rate of a key's payloads (like ros2 topic hz)", HzOptions, run)
