"""Catching up: a consumer that must not miss a step (the demo's recorder, ``lmsim record``) asks the
publishers' on-disk histories (``history/<key>``) for the steps of per-step keys it lacks.

:class:`CatchUp` runs on its own thread. Every ``period`` it asks ``lacking(now)`` which steps of which keys
are still missing and fetches them, ``MAX_FETCH`` at a time, handing each message to ``deliver(key, msg)`` as
if it had come live. A key whose history answered nothing is asked again with back-off (``BACKOFF_MIN_S``
doubling to ``BACKOFF_MAX_S``): slow is not dead, so it never stops asking while it runs. A step truly cannot
be had, and is *unavailable* (no longer asked for, and what the consumer reports missing), once its history
said it does not keep it (the end-of-answer marker, docs/protocol.md), or went past it ``PASSED_TRIES`` times
(it answered later steps, not this one: a history without the marker). A key none of whose queries was
answered at all while its producer stayed unreachable for :data:`~lmsim_zenoh.runtime.retry.GONE_S` is
*gone* (:class:`~lmsim_zenoh.runtime.retry.Backoff`): what it lacks no longer holds the consumer up, and
the status line says so; it is asked again all the same, and is no longer gone once it answers. No Zenoh
import: the bus is anything with ``fetch(Fetch, timeout)`` (and perhaps ``fetch_answer``, ``history_alive``).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lmsim_zenoh.runtime.retry import MAX_S, MIN_S, Backoff, fetch_answer
from lmsim_zenoh.wire import protocol as P

PERIOD_S = 0.25
BACKOFF_MIN_S = MIN_S
BACKOFF_MAX_S = MAX_S
PASSED_TRIES = 3  # answers that went past a step before it counts as unavailable
FETCH_TIMEOUT_S = 10.0
RANGES_PER_ROUND = 16  # queries per key per round (then the others' turn)
OPEN = 2**62  # no limit on a hole's length in one query


@dataclass
class _Key:
    backoff: float = 0.0
    next_try: float = 0.0
    passed: Counter = field(default_factory=Counter)  # step -> answers that went past it
    unavailable: set[int] = field(default_factory=set)
    fetched: int = 0
    outstanding: int = 0  # steps lacking at the last round (unavailable ones excepted)
    retry: Backoff = field(default_factory=Backoff)  # queries nothing answered: is the producer gone?


def ranges(steps: np.ndarray, limit: int = P.MAX_FETCH) -> list[tuple[int, int]]:
    """Sorted steps as inclusive ranges of consecutive steps, none longer than ``limit``."""
    if not steps.size:
        return []
    cut = np.flatnonzero(np.diff(steps) != 1) + 1
    out = []
    for run in np.split(steps, cut):
        for i in range(0, len(run), limit):
            out.append((int(run[i]), int(run[min(i + limit, len(run)) - 1])))
    return out


class CatchUp:
    """Fetch what ``lacking(now) -> {key: sorted steps}`` says is missing, from the histories, for ever (see the
    module docstring); ``run()`` is the run id the replies must carry (None: any)."""

    def __init__(self, bus: Any, lacking: Callable[[float], dict[str, np.ndarray]],
                 deliver: Callable[[str, Any], None], run: Callable[[], str | None] = lambda: None,
                 log: logging.Logger | None = None, period: float = PERIOD_S) -> None:
        self.bus, self.lacking, self.deliver, self.run_id = bus, lacking, deliver, run
        self.log = log or logging.getLogger("lmsim.catchup")
        self.period = period
        self._keys: dict[str, _Key] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="lmsim-catchup", daemon=True)
        self.failures = 0  # history queries that raised (no route, session closing)

    def start(self) -> CatchUp:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(FETCH_TIMEOUT_S + 1)

    def _loop(self) -> None:
        while not self._stop.wait(self.period):
            try:
                self.round(time.monotonic())
            except Exception:  # never let the thread die: log it and ask again next round
                self.log.exception("catching up failed; asking again")

    def round(self, now: float) -> None:
        """One round: every key whose back-off has passed is asked for what it lacks."""
        lacking = self.lacking(now)
        with self._lock:
            for key, st in self._keys.items():
                if key not in lacking:
                    st.outstanding, st.backoff = 0, 0.0
        for key, steps in lacking.items():
            with self._lock:
                st = self._keys.setdefault(key, _Key())
                if st.unavailable:
                    steps = steps[~np.isin(steps, np.fromiter(st.unavailable, np.int64, len(st.unavailable)))]
                st.outstanding = int(steps.size)
            if not steps.size or now < st.next_try or self._stop.is_set():
                continue
            # Each hole whole (a history answers the first MAX_FETCH steps it keeps of a range), and one step past
            # it: a history that has that step but not the hole went past the hole (the producer skipped those
            # steps, or no longer keeps them); one that has neither may just be behind.
            answers = [self._fetch(key, st, lo, hi) for lo, hi in ranges(steps, limit=OPEN)[:RANGES_PER_ROUND]]
            got = sum(n for n, _ in answers)
            with self._lock:
                st.backoff = 0.0 if got else min(max(2 * st.backoff, BACKOFF_MIN_S), BACKOFF_MAX_S)
                st.next_try = time.monotonic() + st.backoff
                if got or any(res.answered for _, res in answers):
                    st.retry.answered()
                else:
                    st.retry.no_answer(now, any(res.alive for _, res in answers))

    def _fetch(self, key: str, st: _Key, lo: int, hi: int) -> tuple[int, P.Fetched]:
        """Ask for lo..hi (and hi + 1, see round); returns how many of lo..hi came, and the answer."""
        msgs, res = fetch_answer(self.bus, P.Fetch(key, lo, hi + 1, self.run_id()), self.log, FETCH_TIMEOUT_S)
        if not res.answered and not msgs:  # no route yet, too slow, or the session closing: asked again
            self.failures += 1
        got = {int(m.step) for m in msgs}
        for m in msgs:
            self.deliver(key, m)
        new = sum(1 for s in got if s <= hi)
        if res.none:  # the history said so: these never come from it
            with self._lock:
                st.unavailable.update(s for a, b in res.none for s in range(max(a, lo), min(b, hi) + 1))
        if got:
            with self._lock:
                st.fetched += new
                for s in range(lo, min(max(got), hi) + 1):
                    if s not in got:  # the history answered past it
                        st.passed[s] += 1
                        if st.passed[s] >= PASSED_TRIES:
                            st.unavailable.add(s)
                            del st.passed[s]
        return new, res

    # -- what the consumer reports
    def unavailable(self) -> dict[str, int]:
        """Steps per key that no history has (given up), by key."""
        with self._lock:
            return {k: len(s.unavailable) for k, s in self._keys.items() if s.unavailable}

    def fetched(self) -> int:
        with self._lock:
            return sum(s.fetched for s in self._keys.values())

    def outstanding(self) -> dict[str, int]:
        """Steps per key still asked for (at the last round)."""
        with self._lock:
            return {k: s.outstanding for k, s in self._keys.items() if s.outstanding}

    def gone(self, now: float) -> list[str]:
        """The keys whose producer is gone (see the module docstring)."""
        with self._lock:
            return sorted(k for k, s in self._keys.items() if s.retry.gone(now))

    def settled(self, now: float, counts: Callable[[str], bool] = lambda key: True) -> bool:
        """Whether nothing of the keys ``counts`` accepts is lacking any more but what is unavailable or what
        a gone producer's history had (asks ``lacking`` afresh)."""
        for key, steps in self.lacking(now).items():
            if not counts(key):
                continue
            with self._lock:
                st = self._keys.get(key)
                if st is not None and st.retry.gone(now):
                    continue
                left = steps.size if st is None else int((~np.isin(steps, list(st.unavailable))).sum())
            if left:
                return False
        return True

    def status(self) -> str:
        """The status line's part: what is being caught up, or ''."""
        now = time.monotonic()
        with self._lock:
            asking = [(k, s) for k, s in sorted(self._keys.items()) if s.outstanding]
            if not asking:
                return ""
            return "catching up " + ", ".join(
                f"{k} {s.outstanding} step(s)" + (f" ({s.retry.describe(k, now)})" if s.retry.waiting() else
                                                  f" (asking again every {s.backoff:.1f} s)" if s.backoff else "")
                for k, s in asking) + f"; {sum(s.fetched for s in self._keys.values())} fetched" + \
                (f", {self.failures} queries failed" if self.failures else "")


@dataclass
class _Holes:
    top: int  # the newest step had
    holes: list[list[int]] = field(default_factory=list)  # [lo, hi] ranges below top not had, in order
    retry: Backoff = field(default_factory=Backoff)
    asking: bool = False
    fetched: int = 0
    unavailable: int = 0  # steps the history said it does not keep: given up

    def take(self, step: int) -> bool:
        """Note ``step`` as had; True when it filled (part of) a hole."""
        if step > self.top:
            if step > self.top + 1:
                self.holes.append([self.top + 1, step - 1])
            self.top = step
            return False
        for i, (lo, hi) in enumerate(self.holes):
            if lo <= step <= hi:
                self.holes[i:i + 1] = [r for r in ([lo, step - 1], [step + 1, hi]) if r[0] <= r[1]]
                return True
        return False

    def drop(self, lo: int, hi: int) -> int:
        """Remove lo..hi from the holes; returns how many steps were removed."""
        out, n = [], 0
        for a, b in self.holes:
            if b < lo or a > hi:
                out.append([a, b])
                continue
            n += min(b, hi) - max(a, lo) + 1
            out += [r for r in ([a, lo - 1], [hi + 1, b]) if r[0] <= r[1]]
        self.holes = out
        return n

    def missing(self) -> int:
        return sum(b - a + 1 for a, b in self.holes)


class GapFetch:
    """Catching up for a logic (it has no bus of its own: it asks with ``(FETCH, Fetch)`` outputs, answered as
    inputs then ``on_fetched``): the holes between the first and the newest step it had of each key are asked
    of the key's history, ``MAX_FETCH`` steps and one query per key at a time, again with back-off
    (:class:`~lmsim_zenoh.runtime.retry.Backoff`) when a query brings nothing; the steps a history says it does
    not keep are given up and counted. Used by the viewer's ``--rrd`` recording. Holes are ranges, so a forged
    step far ahead costs one range, not memory."""

    def __init__(self, run: Callable[[], str | None] = lambda: None) -> None:
        self.run = run
        self.keys: dict[str, _Holes] = {}

    def note(self, key: str, step: int) -> None:
        h = self.keys.get(key)
        if h is None:
            self.keys[key] = _Holes(step)
        elif h.take(step) and h.asking:
            h.fetched += 1

    def requests(self, now: float) -> list[tuple[str, P.Fetch]]:
        out = []
        for key, h in self.keys.items():
            if h.holes and not h.asking and h.retry.due(now):
                lo = h.holes[0][0]
                h.asking = True
                out.append((P.FETCH, P.Fetch(key, lo, min(h.holes[0][1], lo + P.MAX_FETCH - 1), self.run())))
        return out

    def on_fetched(self, key: str, res: P.Fetched, now: float) -> None:
        h = self.keys.get(key)
        if h is None:
            return
        h.asking = False
        for lo, hi in res.none:
            h.unavailable += h.drop(lo, hi)
        if res.count or res.none:
            h.retry.answered()
        else:  # nothing came (no answer, or none of this run): asked again after the back-off
            h.retry.no_answer(now, res.alive or res.answered)

    def status(self, now: float) -> str:
        parts = []
        for key, h in sorted(self.keys.items()):
            if h.holes or h.fetched or h.unavailable:
                parts.append(f"{key}: {h.fetched} caught up from the history, {h.missing()} asked for"
                             + (f", {h.unavailable} not kept" if h.unavailable else "")
                             + (f" ({h.retry.describe(key, now)})" if h.holes and h.retry.waiting() else ""))
        return "; ".join(parts)
