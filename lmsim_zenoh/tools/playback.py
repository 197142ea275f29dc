"""What ``lmsim replay`` publishes and when: the recorded payloads of the selected keys, latched keys
first, per-step payloads from ``--start`` on, paced at ``rate`` times the recorded sim time (or
unpaced). Pure: reads the file (:mod:`lmsim_zenoh.tools.mcap_io`), knows no Zenoh.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import msgpack

from lmsim_zenoh.tools.mcap_io import Reading, Recorded, read_messages


@dataclass(frozen=True)
class KeyInfo:
    """A key to publish: how its original publisher declared it, and how many payloads it has."""

    key: str
    latched: bool
    history: str
    count: int


@dataclass
class Plan:
    """The first pass over a recording: the keys, and the latched values to publish before the rest."""

    keys: dict[str, KeyInfo]
    first_latched: list[Recorded]  # per latched key, its newest value before the first replayed message
    steps: tuple[int, int] | None  # first and last step replayed
    skipped: int  # payloads before --start
    reading: Reading = field(default_factory=Reading)


def payload_step(payload: bytes) -> int | None:
    """The ``step`` of a per-step payload (None when it has none or is not a msgpack map)."""
    try:
        d = msgpack.unpackb(payload, raw=False)
    except Exception:  # recorded bytes of a foreign key may be anything
        return None
    s = d.get("step") if isinstance(d, dict) else None
    return s if isinstance(s, int) and not isinstance(s, bool) else None


def _walk(path: str | Path, match: Callable[[str], bool], start: int,
          reading: Reading | None = None) -> Iterator[tuple[Recorded, int | None, bool]]:
    """(payload, its step, kept) for every selected payload in file order. A payload without a step of
    its own (a command, a goal) belongs to the newest step seen before it; it is kept from ``start`` on,
    like per-step payloads. Latched payloads are never cut."""
    current = 0
    for r in read_messages(path, reading):
        if not match(r.key):
            continue
        step = None if r.latched else payload_step(r.payload)
        if step is not None:
            current = max(current, step)
        yield r, step, r.latched or (step if step is not None else current) >= start


def plan(path: str | Path, match: Callable[[str], bool], start: int = 0) -> Plan:
    reading = Reading()
    keys: dict[str, KeyInfo] = {}
    counts: Counter[str] = Counter()
    latched_before: dict[str, Recorded] = {}
    begun = False
    lo = hi = None
    skipped = 0
    for r, step, kept in _walk(path, match, start, reading):
        counts[r.key] += 1
        keys[r.key] = KeyInfo(r.key, r.latched, r.history, counts[r.key])
        if not begun and r.latched:
            latched_before[r.key] = r
            continue
        if not kept:
            skipped += 1
            continue
        begun = True
        if step is not None:
            lo = step if lo is None else min(lo, step)
            hi = step if hi is None else max(hi, step)
    return Plan(keys, list(latched_before.values()), (lo, hi) if lo is not None else None, skipped, reading)


def replay_stream(path: str | Path, match: Callable[[str], bool], start: int = 0) -> Iterator[Recorded]:
    """The payloads to publish after the plan's ``first_latched``, in file order (the latched values
    recorded before the first kept payload were already published)."""
    begun = False
    for r, _, kept in _walk(path, match, start):
        if not begun and r.latched:
            continue
        if kept:
            begun = True
            yield r


class Pacer:
    """Wall-clock times for payloads of sim time ``t``: ``rate`` times the recorded sim time rate from
    the first paced payload on (``rate = inf``: as fast as possible). Never earlier than the previous
    payload, so the file order is kept."""

    def __init__(self, rate: float) -> None:
        self.rate = rate
        self._origin: tuple[float, int] | None = None  # (wall, sim ns) of the first payload
        self._last = -math.inf

    def due(self, wall_now: float, publish_ns: int) -> float:
        """When to publish a payload of sim time ``publish_ns`` (wall seconds, same clock as ``wall_now``)."""
        if math.isinf(self.rate):
            return wall_now
        if self._origin is None:
            self._origin = (wall_now, publish_ns)
        w0, s0 = self._origin
        at = max(self._last, w0 + (publish_ns - s0) * 1e-9 / self.rate)
        self._last = at
        return at
