"""Rate statistics of a key's arrivals for ``lmsim hz`` (as ``ros2 topic hz``): the mean rate and the
min, max and standard deviation of the interval between arrivals over the last ``window`` intervals.
Pure: fed with arrival times.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True)
class RateSummary:
    rate: float  # 1 / mean interval (Hz)
    min: float  # shortest interval (s)
    max: float  # longest interval (s)
    std: float  # standard deviation of the intervals (s, population)
    window: int  # intervals the figures are over

    def line(self) -> str:
        return (f"average rate: {self.rate:.3f}\n\tmin: {self.min:.3f}s max: {self.max:.3f}s "
                f"std dev: {self.std:.5f}s window: {self.window}")


class RateWindow:
    """Arrival times of one key; the summary is over the newest ``window`` intervals."""

    def __init__(self, window: int = 10_000) -> None:
        if window < 1:
            raise ValueError("window must be >= 1")
        self._t: deque[float] = deque(maxlen=window + 1)
        self.total = 0  # arrivals ever
        self._seen = 0  # arrivals at the last summary

    def add(self, t: float) -> None:
        self._t.append(t)
        self.total += 1

    def fresh(self) -> bool:
        """Whether something arrived since the last :meth:`summary`."""
        return self.total != self._seen

    def summary(self) -> RateSummary | None:
        """None until two arrivals give an interval."""
        self._seen = self.total
        if len(self._t) < 2:
            return None
        ts = list(self._t)
        iv = [b - a for a, b in zip(ts, ts[1:], strict=False)]
        n = len(iv)
        mean = (ts[-1] - ts[0]) / n
        std = math.sqrt(sum((x - mean) ** 2 for x in iv) / n)
        return RateSummary(1.0 / mean if mean > 0 else math.inf, min(iv), max(iv), std, n)
