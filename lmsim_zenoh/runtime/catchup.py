"""Catching up: a consumer that must not miss a step (the demo's recorder, ``lmsim record``) asks the
publishers' on-disk histories (``history/<key>``) for the steps of per-step keys it lacks.

:class:`CatchUp` runs on its own thread. Every ``period`` it asks ``lacking(now)`` which steps of which keys
are still missing and fetches them, ``MAX_FETCH`` at a time, handing each message to ``deliver(key, msg)`` as
if it had come live. A key whose history answered nothing is asked again with back-off (``BACKOFF_MIN_S``
doubling to ``BACKOFF_MAX_S``): slow is not dead, so it never stops asking while it runs. A step a history
went past ``PASSED_TRIES`` times (it answered later steps, not this one: the producer skipped it, or its
bounded history no longer keeps it) truly cannot be had: it is *unavailable*, no longer asked for, and what
the consumer reports missing. No Zenoh import: the bus is anything with ``fetch(Fetch, timeout)``.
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

from lmsim_zenoh.wire import protocol as P

PERIOD_S = 0.25
BACKOFF_MIN_S = 0.25
BACKOFF_MAX_S = 4.0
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
            got = sum(self._fetch(key, st, lo, hi) for lo, hi in ranges(steps, limit=OPEN)[:RANGES_PER_ROUND])
            with self._lock:
                st.backoff = 0.0 if got else min(max(2 * st.backoff, BACKOFF_MIN_S), BACKOFF_MAX_S)
                st.next_try = time.monotonic() + st.backoff

    def _fetch(self, key: str, st: _Key, lo: int, hi: int) -> int:
        """Ask for lo..hi (and hi + 1, see round); returns how many of lo..hi came."""
        try:
            msgs = self.bus.fetch(P.Fetch(key, lo, hi + 1, self.run_id()), timeout=FETCH_TIMEOUT_S)
        except Exception as e:  # no route yet, or the session is closing: asked again after the back-off
            self.failures += 1
            self.log.debug("history query %s %d..%d failed: %s", key, lo, hi, e)
            return 0
        got = {int(m.step) for m in msgs}
        for m in msgs:
            self.deliver(key, m)
        new = sum(1 for s in got if s <= hi)
        if got:
            with self._lock:
                st.fetched += new
                for s in range(lo, min(max(got), hi) + 1):
                    if s not in got:  # the history answered past it
                        st.passed[s] += 1
                        if st.passed[s] >= PASSED_TRIES:
                            st.unavailable.add(s)
                            del st.passed[s]
        return new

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

    def settled(self, now: float, counts: Callable[[str], bool] = lambda key: True) -> bool:
        """Whether nothing of the keys ``counts`` accepts is lacking any more but what is unavailable (asks
        ``lacking`` afresh)."""
        for key, steps in self.lacking(now).items():
            if not counts(key):
                continue
            with self._lock:
                st = self._keys.get(key)
                left = steps.size if st is None else int((~np.isin(steps, list(st.unavailable))).sum())
            if left:
                return False
        return True

    def status(self) -> str:
        """The status line's part: what is being caught up, or ''."""
        with self._lock:
            asking = [(k, s) for k, s in sorted(self._keys.items()) if s.outstanding]
            if not asking:
                return ""
            return "catching up " + ", ".join(
                f"{k} {s.outstanding} step(s)" + (f" (asking again every {s.backoff:.1f} s)" if s.backoff else "")
                for k, s in asking) + f"; {sum(s.fetched for s in self._keys.values())} fetched" + \
                (f", {self.failures} queries failed" if self.failures else "")
