"""Flow control by filters' progress: a source of steps (the landmark tour's commands, a dataset's steps) keeps
at most ``lead`` steps ahead of the slowest of the filters it follows, with no sleeps, so nothing is lost however
slow they are; a filter whose state has not advanced for ``FOLLOW_S`` (cut off, killed) stops pacing, so it cannot
stall the run. When it advances again (catching up from the history), or joins late, it paces from where it is:
the source never lets it fall further behind than it was then, and goes on at half its pace until it is within
the lead again. No Zenoh here.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

FOLLOW_S = 0.5  # a followed filter whose state did not advance for this long no longer paces the source


@dataclass
class Follower:
    """A followed filter: its newest step, when it advanced, whether it paces and how far behind it may be."""

    step: int
    t: float
    pacing: bool
    allow: int


class FollowPacing:
    """The followed filters of one source (by name) and the rule above; ``lead``: steps allowed ahead."""

    def __init__(self, lead: int, log: logging.Logger) -> None:
        self.lead = lead
        self.log = log
        self.followers: dict[str, Follower] = {}

    def follow(self, name: str, step: int, sent: int, now: float) -> None:
        """Filter ``name`` is at ``step``; the source has sent ``sent`` steps."""
        f = self.followers.get(name)
        gap = sent - step
        if f is None or (not f.pacing and step > f.step):
            # New, or advancing again after a silence: it paces from where it is, however far behind (it may be
            # catching up from the history), and is never let fall further behind than that.
            f = self.followers[name] = Follower(step, now, True, max(self.lead, gap))
        elif step > f.step:
            # Behind by more than the lead: the source goes on at half the filter's pace, so the gap closes.
            f.allow = self.lead if gap <= self.lead else max(self.lead, f.allow - (step - f.step) // 2)
            f.step, f.t = step, now

    def paced(self, step: int, now: float) -> bool:
        """Whether ``step`` must wait for a filter (no filter that keeps advancing may fall more than its allowance
        behind); a filter silent for FOLLOW_S stops pacing until it advances again."""
        wait = False
        for f in self.followers.values():
            if f.pacing and now - f.t >= FOLLOW_S:
                f.pacing = False
                self.log.info("filter state silent for %.1f s (at step %d): not waiting for it", FOLLOW_S, f.step)
            wait = wait or (f.pacing and step - f.step > f.allow)
        return wait
