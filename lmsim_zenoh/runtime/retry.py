"""Asking a history again: slow is not dead.

A history query can end three ways (:class:`~lmsim_zenoh.wire.protocol.Fetched`): steps came; the history
said which steps it does *not keep* (its end-of-answer marker: those never come from it); or *no answer* at
all (not even the marker: a link down or flapping, a router restarting, a producer too busy to answer in
time). Only the first two are answers. :class:`Backoff` is the rule for the third: ask again after
``MIN_S``, doubling up to ``MAX_S``, for as long as the producer is alive (its ``history/<key>`` queryable
reachable); a producer unreachable at every unanswered query for ``GONE_S`` is *gone*, and only then may
the consumer count what it lacks as missing. Pure code with the clock passed in (tests use a fake one);
no Zenoh import: the bus is anything with ``fetch`` (and perhaps ``fetch_answer``, ``history_alive``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

from lmsim_zenoh.wire import protocol as P

MIN_S = 0.33  # the first delay after an unanswered query
MAX_S = 5.0  # the longest delay between two queries of a live producer
# A producer unreachable this long, at every unanswered query, is gone (a killed sim not restarted): longer
# than a link flap, a router restart or a restarted node's start-up, which all come back.
GONE_S = 15.0


@dataclass
class Backoff:
    """When to ask again a history that did not answer, and whether its producer is gone."""

    min_s: float = MIN_S
    max_s: float = MAX_S
    gone_s: float = GONE_S
    delay: float = 0.0  # 0: the last query was answered
    next_at: float = 0.0  # no query before this
    unanswered: int = 0  # queries in a row with no answer
    absent_since: float | None = None  # the first of those unanswered queries that found no producer

    def answered(self) -> None:
        self.delay, self.next_at, self.unanswered, self.absent_since = 0.0, 0.0, 0, None

    def no_answer(self, now: float, alive: bool) -> bool:
        """An unanswered query at ``now``, its producer reachable or not: True to ask again (at ``next_at``),
        False when the producer is gone (then what is lacking may be reported missing)."""
        self.unanswered += 1
        if alive:
            self.absent_since = None
        elif self.absent_since is None:
            self.absent_since = now
        self.delay = min(max(2 * self.delay, self.min_s), self.max_s)
        self.next_at = now + self.delay
        return not self.gone(now)

    def gone(self, now: float) -> bool:
        return self.absent_since is not None and now - self.absent_since >= self.gone_s

    def due(self, now: float) -> bool:
        return now >= self.next_at

    def waiting(self) -> bool:
        """Whether the last query went unanswered (what a status line says)."""
        return self.unanswered > 0

    def describe(self, key: str, now: float) -> str:
        """The status line's part while waiting, else ''."""
        if not self.unanswered:
            return ""
        if self.gone(now):
            return f"the history of {key} is gone (unreachable {now - self.absent_since:.0f} s)"
        who = "unreachable" if self.absent_since is not None else "alive"
        return (f"no answer from the history of {key} ({self.unanswered} in a row, producer {who}): "
                f"asking again every {self.delay:.1f} s")


def fetch_answer(bus: Any, f: P.Fetch, log: logging.Logger,
                 timeout: float | None = None) -> tuple[list[Any], P.Fetched]:
    """``bus.fetch_answer`` (or a plain ``bus.fetch``: a test's bus, taken as a history that ended its
    answer); a query that raised (no route, the session closing) is no answer, from a producer still alive
    unless the bus can tell otherwise."""
    kw = {} if timeout is None else {"timeout": timeout}
    try:
        if hasattr(bus, "fetch_answer"):
            return bus.fetch_answer(f, **kw)
        msgs = bus.fetch(f, **kw)
        return msgs, P.Fetched(f.lo, f.hi, len(msgs))
    except Exception as e:  # no route yet, or the session is closing
        log.debug("history query for %s %d..%d failed: %s", f.key, f.lo, f.hi, e)
        try:
            up = bool(getattr(bus, "history_alive", lambda key: True)(f.key))
        except Exception:  # the session is closing: as good as gone
            up = False
        return [], P.Fetched(f.lo, f.hi, 0, (), False, up)
