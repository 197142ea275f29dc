"""The tour's flow control in --fast mode: at most --window commands ahead of the sim's measurements and
at most --lead steps ahead of the slowest filter that keeps up; a filter that stops advancing (cut off,
killed) stops pacing after FOLLOW_S, and paces again once it has caught up, as a filter that joins late."""

from __future__ import annotations

import logging

import numpy as np

from lmsim_zenoh import protocol as P
from lmsim_zenoh.nodes.trajectory import FOLLOW_S, TrajectoryLogic, TrajectoryOptions

RUN = "0123abcd"


class Ctx:
    log = logging.getLogger("test.trajectory")

    def matched(self, key: str) -> bool:
        return True

    def warn(self, topic: str, msg: str) -> None:
        pass


def _tour(lead: int = 20, window: int = 8, steps: int = 500) -> tuple[TrajectoryLogic, list[P.Cmd]]:
    t = TrajectoryLogic(TrajectoryOptions(steps=steps, fast=True, window=window, lead=lead))
    t.start(Ctx(), 0.0)
    t.handle(P.TRUTH_INIT, P.TruthInit(np.zeros(3), 0.05, run=RUN), 0.0)
    out = t.handle(P.TRUTH_LANDMARKS, P.TruthLandmarks(np.arange(3), np.array([[3.0, 0], [0, 3], [-3, 0]])), 0.0)
    return t, [m for _, m in out]


def _meas(step: int) -> P.Meas:
    z = np.zeros(0)
    return P.Meas(step, 0.05 * step, (0.0, 0.0), z.astype(np.int64), z, z, RUN)


def _state(name: str, step: int) -> P.FilterState:
    return P.FilterState(step, 0.05 * step, name, np.zeros(3), np.eye(3), np.zeros(0, np.int64), np.zeros((0, 2)),
                         np.zeros((0, 2, 2)), run=RUN)


def _sim(t: TrajectoryLogic, cmds: list[P.Cmd], now: float) -> list[P.Cmd]:
    """The sim executes every command given (in order) and answers each with its measurement."""
    out: list[P.Cmd] = []
    for c in cmds:
        out += [m for _, m in t.handle(P.MEAS, _meas(c.step), now)]
    return out


def _run_until_paced(t: TrajectoryLogic, cmds: list[P.Cmd], now: float) -> int:
    while cmds:
        cmds = _sim(t, cmds, now)
    return t.sent


def test_window_without_filters_then_lead_behind_the_slowest_filter():
    t, cmds = _tour()
    assert [c.step for c in cmds] == list(range(1, 9))  # --window ahead of the sim (no measurement yet)
    assert _run_until_paced(t, cmds, 0.0) == 500  # no filter seen: the sim alone paces the tour

    t, cmds = _tour(lead=20)
    t.handle(f"{P.FILTER_STATE}/a", _state("a", 0), 0.0)
    t.handle(f"{P.FILTER_STATE}/b", _state("b", 0), 0.0)
    assert _run_until_paced(t, cmds, 0.0) == 20  # 20 steps ahead of both
    more = [m for _, m in t.handle(f"{P.FILTER_STATE}/a", _state("a", 15), 0.1)]
    assert more == []  # b is still at 0
    more = [m for _, m in t.handle(f"{P.FILTER_STATE}/b", _state("b", 10), 0.1)]
    assert [c.step for c in more] == list(range(21, 29))  # the slowest is at 10 now (and the window)
    assert _run_until_paced(t, more, 0.1) == 30


def test_a_silent_filter_stops_pacing_and_paces_again_once_caught_up():
    t, cmds = _tour(lead=20)
    t.handle(f"{P.FILTER_STATE}/a", _state("a", 0), 0.0)
    assert _run_until_paced(t, cmds, 0.0) == 20
    assert t.tick(FOLLOW_S / 2) == []  # not silent for long enough yet
    resumed = [m for _, m in t.tick(FOLLOW_S + 0.01)]  # silent for FOLLOW_S: no longer waited for
    assert {c.step for c in resumed} == set(range(21, 29))  # (and re-sent: no measurement came for long)
    assert _run_until_paced(t, resumed, FOLLOW_S + 0.01) == 500
    # It comes back far behind (catching up from the history): it does not pace until within the lead.
    t2, cmds = _tour(lead=20, steps=400)
    t2.handle(f"{P.FILTER_STATE}/a", _state("a", 0), 0.0)
    _run_until_paced(t2, cmds, 0.0)
    _run_until_paced(t2, [m for _, m in t2.tick(FOLLOW_S + 0.01)], FOLLOW_S + 0.01)
    assert t2.sent == 400
    assert not t2.followers["a"].pacing
    t2.handle(f"{P.FILTER_STATE}/a", _state("a", 50), 2.0)
    assert not t2.followers["a"].pacing  # 350 steps behind
    t2.handle(f"{P.FILTER_STATE}/a", _state("a", 390), 2.1)
    assert t2.followers["a"].pacing


def test_a_filter_joining_late_does_not_stall_the_tour():
    t, cmds = _tour(lead=20, steps=300)
    for _ in range(5):
        cmds = _sim(t, cmds, 0.0)
    head = t.sent
    t.handle(f"{P.FILTER_STATE}/late", _state("late", 0), 0.0)  # far behind the tour
    assert not t.followers["late"].pacing
    assert _run_until_paced(t, cmds, 0.0) == 300 and head < 300


def test_states_of_another_run_are_ignored():
    t, cmds = _tour(lead=20)
    forged = _state("x", 0)
    t.handle(f"{P.FILTER_STATE}/x", P.FilterState(**{**forged.__dict__, "run": "ffff"}), 0.0)
    assert t.followers == {}
    assert _run_until_paced(t, cmds, 0.0) == 500
