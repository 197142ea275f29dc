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
from lmsim_zenoh.wire import protocol as P

MAX_KEY_CHARS = 256
MAX_TIME_JUMP_NS = 3600 * 10**9  # a publish time this far past the newest one so far is not a recording's
_NOT_IN_KEYS = set("*$?#")  # wildcards ('*', '$*') and what Zenoh forbids in a key


def key_refusal(key: str, any_key: bool = False) -> str:
    """Why a recorded key is not replayed ("" if it is): a key with a wildcard or an empty chunk never is,
    one outside the protocol's keys (``KEYS``, ``filter/state/<name>``, ``filter/smoothed/<name>``) only
    with ``any_key``. A recording is untrusted input: a channel named ``**`` must not reach every key."""
    if not key or len(key) > MAX_KEY_CHARS or not key.isprintable():
        return "empty or unprintable" if not key or len(key) <= MAX_KEY_CHARS else "too long"
    if set(key) & _NOT_IN_KEYS:
        return "a wildcard"
    if "" in key.split("/"):
        return "an empty chunk"
    if key in P.KEYS and key not in P.PER_FILTER:
        return ""
    for k in P.PER_FILTER:
        if key.startswith(k + "/") and P.valid_name(key[len(k) + 1:]):
            return ""
    return "" if any_key else "outside the protocol"


def any_key_payload(key: str) -> bool:
    """Whether ``key`` is outside the protocol (replayed with ``--any-key``; its bytes may be anything)."""
    return key_refusal(key) != ""


def payload_refusal(key: str, payload: bytes) -> str:
    """Why a protocol key's recorded payload is not replayed ("" if it is): one that its key's decoder
    refuses would be dropped (and counted as malformed) by every subscriber; a replay does not send it."""
    try:
        P.decode(key, payload)
    except P.DecodeError:
        return "malformed payload"
    return ""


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
    refused: Counter[str] = field(default_factory=Counter)  # payloads not replayed, by reason
    refused_keys: dict[str, str] = field(default_factory=dict)  # the first few keys refused, and why
    payloads: int = 0  # payloads to replay (after first_latched and the skipped ones)


MAX_LISTED_REFUSED = 5


def payload_step(payload: bytes) -> int | None:
    """The ``step`` of a per-step payload (None when it has none or is not a msgpack map)."""
    try:
        d = msgpack.unpackb(payload, raw=False)
    except Exception:  # recorded bytes of a foreign key may be anything
        return None
    s = d.get("step") if isinstance(d, dict) else None
    return s if isinstance(s, int) and not isinstance(s, bool) else None


def _walk(path: str | Path, match: Callable[[str], bool], start: int, reading: Reading | None = None,
          any_key: bool = False, refused: Callable[[Recorded, str], None] | None = None,
          ) -> Iterator[tuple[Recorded, int | None, bool]]:
    """(payload, its step, kept) for every selected payload in file order. A payload without a step of
    its own (a command, a goal) belongs to the newest step seen before it; it is kept from ``start`` on,
    like per-step payloads. Latched payloads are never cut. A key :func:`key_refusal` refuses goes to
    ``refused`` and is never matched; a publish time far past the others ends the reading there."""
    reading = reading if reading is not None else Reading()
    current = 0
    newest: int | None = None
    for r in read_messages(path, reading):
        why = key_refusal(r.key, any_key)
        if why:
            if refused is not None:
                refused(r, why)
            continue
        if not match(r.key):
            continue
        if not any_key_payload(r.key) and (bad := payload_refusal(r.key, r.payload)):
            if refused is not None:
                refused(r, bad)
            continue
        if newest is not None and r.publish_time - newest > MAX_TIME_JUMP_NS:
            reading.truncated = True
            reading.error = (f"a payload on {P.printable(r.key)} has publish time {r.publish_time} ns, "
                             f"{(r.publish_time - newest) / 1e9:.3g} s past the one before")
            return
        newest = r.publish_time if newest is None else max(newest, r.publish_time)
        step = None if r.latched else payload_step(r.payload)
        if step is not None:
            current = max(current, step)
        yield r, step, r.latched or (step if step is not None else current) >= start


def plan(path: str | Path, match: Callable[[str], bool], start: int = 0, any_key: bool = False) -> Plan:
    pl = Plan({}, [], None, 0)
    counts: Counter[str] = Counter()
    latched_before: dict[str, Recorded] = {}
    lo = hi = None

    def refused(r: Recorded, why: str) -> None:
        if match_refused(r.key, match):
            pl.refused[why] += 1
            if len(pl.refused_keys) < MAX_LISTED_REFUSED:
                pl.refused_keys.setdefault(r.key, why)

    for r, step, kept in _walk(path, match, start, pl.reading, any_key, refused):
        counts[r.key] += 1
        pl.keys[r.key] = KeyInfo(r.key, r.latched, r.history, counts[r.key])
        if not pl.payloads and r.latched:
            latched_before[r.key] = r
            continue
        if not kept:
            pl.skipped += 1
            continue
        pl.payloads += 1
        if step is not None:
            lo = step if lo is None else min(lo, step)
            hi = step if hi is None else max(hi, step)
    pl.first_latched = list(latched_before.values())
    pl.steps = (lo, hi) if lo is not None else None
    return pl


def match_refused(key: str, match: Callable[[str], bool]) -> bool:
    """Whether the selection takes a refused key (one that is no key expression: only the default, all)."""
    try:
        return match(key)
    except Exception:  # 'sim//meas', '': no key expression includes it
        return match("**")


def replay_stream(path: str | Path, match: Callable[[str], bool], start: int = 0, any_key: bool = False,
                  reading: Reading | None = None) -> Iterator[Recorded]:
    """The payloads to publish after the plan's ``first_latched``, in file order (the latched values
    recorded before the first kept payload were already published)."""
    begun = False
    for r, _, kept in _walk(path, match, start, reading, any_key):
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
