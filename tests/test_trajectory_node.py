"""The tour's flow control in --fast mode: at most --window commands ahead of the sim's measurements and
at most --lead steps ahead of the slowest filter that keeps up; a filter that stops advancing (cut off,
killed) stops pacing after FOLLOW_S, and paces again once it has caught up, as a filter that joins late."""

from __future__ import annotations

import numpy as np
from conftest import LogicCtx

from lmsim_zenoh.nodes.trajectory import FOLLOW_S, TrajectoryLogic, TrajectoryOptions
from lmsim_zenoh.wire import protocol as P

RUN = "0123abcd"


def _tour(lead: int = 20, window: int = 8, steps: int = 500, filters: tuple[str, ...] = ("a",),
          follow: str = "a,b,late") -> tuple[TrajectoryLogic, list[P.Cmd]]:
    """A --fast tour following ``follow`` that has the init, the map and the step-0 state of ``filters``, and its
    first commands."""
    t = TrajectoryLogic(TrajectoryOptions(steps=steps, fast=True, window=window, lead=lead, follow=follow))
    t.start(LogicCtx(), 0.0)
    t.handle(P.TRUTH_INIT, P.TruthInit(np.zeros(3), 0.05, run=RUN), 0.0)
    for name in filters:  # the filters' step-0 states, before the tour can start
        assert t.handle(f"{P.FILTER_STATE}/{name}", _state(name, 0), 0.0) == []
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


def test_without_a_followed_filter_the_sim_alone_paces_the_tour():
    t, cmds = _tour(filters=(), follow="a")
    assert [c.step for c in cmds] == list(range(1, 9))  # --window ahead of the sim (no measurement yet)
    assert _run_until_paced(t, cmds, 0.0) == 500  # no filter seen: the sim alone paces the tour


def test_lead_behind_the_slowest_filter():
    t, cmds = _tour(lead=20, filters=("a", "b"), follow="a,b")
    assert [c.step for c in cmds] == list(range(1, 9))
    assert _run_until_paced(t, cmds, 0.0) == 20  # 20 steps ahead of both
    more = [m for _, m in t.handle(f"{P.FILTER_STATE}/a", _state("a", 15), 0.1)]
    assert more == []  # b is still at 0
    more = [m for _, m in t.handle(f"{P.FILTER_STATE}/b", _state("b", 10), 0.1)]
    assert [c.step for c in more] == list(range(21, 29))  # the slowest is at 10 now (and the window)
    assert _run_until_paced(t, more, 0.1) == 30


def test_a_silent_filter_stops_pacing_and_paces_again_from_where_it_is():
    t, cmds = _tour(lead=20, window=100, steps=5000, follow="a")
    assert _run_until_paced(t, cmds, 0.0) == 20
    # Silent for ASK_S: its history is asked how far it is; it answers, and has not advanced.
    assert t.tick(FOLLOW_S / 2) == [(P.FETCH, P.Fetch(f"{P.FILTER_STATE}/a", 1, 1, RUN))]
    assert t.on_fetched(f"{P.FILTER_STATE}/a", P.Fetched(1, 1, 0, last=0), FOLLOW_S / 2) == []
    now = FOLLOW_S + 0.01
    resumed = [m for k, m in t.tick(now) if k == P.CMD]  # silent for FOLLOW_S: no longer waited for
    assert {c.step for c in resumed} == set(range(21, 121))  # the window (and re-sent: no measurement for long)
    assert not t.followers["a"].pacing
    more = _sim(t, resumed, now)
    assert [c.step for c in more] == list(range(121, 221))
    # It comes back far behind (catching up from the history): it paces from there, not from the lead.
    assert t.handle(f"{P.FILTER_STATE}/a", _state("a", 10), now) == []
    assert t.followers["a"].pacing and t.followers["a"].allow == 210
    assert _sim(t, more, now) == []  # it may not fall further behind
    more = [m for _, m in t.handle(f"{P.FILTER_STATE}/a", _state("a", 16), now)]
    assert [c.step for c in more] == [221, 222, 223]  # it advanced 6: the tour 3, half as fast
    assert t.followers["a"].allow == 207  # the gap closes until it is within the lead


def test_a_filter_joining_late_paces_from_where_it_is():
    t, cmds = _tour(lead=20, steps=300, filters=(), follow="late")
    for _ in range(5):
        cmds = _sim(t, cmds, 0.0)
    head = t.sent
    t.handle(f"{P.FILTER_STATE}/late", _state("late", 0), 0.0)  # far behind the tour
    assert t.followers["late"].allow == head > 20
    assert _run_until_paced(t, cmds, 0.0) == head  # waits while it catches up, never stalls more
    t.handle(f"{P.FILTER_STATE}/late", _state("late", head - 5), 0.0)
    assert t.followers["late"].allow == 20  # caught up: the lead again (never less)


def test_only_the_followed_filters_of_this_run_pace_the_tour():
    t, cmds = _tour(lead=20, filters=(), follow="x")
    forged = _state("x", 0)
    assert t.handle(f"{P.FILTER_STATE}/x", P.FilterState(**{**forged.__dict__, "run": "ffff"}), 0.0) == []
    assert t.handle(f"{P.FILTER_STATE}/y", _state("y", 0), 0.0) == []  # not followed
    assert t.followers == {}
    t, cmds = _tour(lead=20, filters=("a", "b"), follow="")  # the default: the sim alone paces the tour
    assert t.followers == {} and _run_until_paced(t, cmds, 0.0) == 500


def test_forged_measurements_and_another_runs_init_do_not_move_the_tour():
    t, cmds = _tour(filters=(), follow="")
    assert [c.step for c in cmds] == list(range(1, 9))
    t.handle(P.TRUTH_INIT, P.TruthInit(np.zeros(3), 0.05, run="ffff0000"), 0.0)  # another run's
    assert t.init.run == RUN
    assert t.handle(P.MEAS, _meas(10**15), 0.0) == [] and t.last_meas == 0  # a step never commanded
    assert _run_until_paced(t, cmds, 0.0) == 500 and all(c.run == RUN for c in t.unanswered.values())


def _executed(c: P.Cmd) -> P.Meas:
    """The sim's measurement of a step with the command it executed."""
    z = np.zeros(0)
    return P.Meas(c.step, 0.05 * c.step, (c.fwd, c.ang), z.astype(np.int64), z, z, RUN)


def _fresh_tour(steps: int = 500) -> TrajectoryLogic:
    t = TrajectoryLogic(TrajectoryOptions(steps=steps, fast=True, window=8, follow=""))
    t.start(LogicCtx(), 0.0)
    return t


LANDMARKS = P.TruthLandmarks(np.arange(3), np.array([[3.0, 0], [0, 3], [-3, 0]]))


def _drive(t: TrajectoryLogic, cmds: list[P.Cmd], until: int) -> list[P.Cmd]:
    """The sim executes ``cmds`` and what follows, answering each, up to step ``until``; every command sent."""
    sent = list(cmds)
    while cmds and t.last_meas < until:
        nxt = []
        for c in cmds:
            if c.step <= until:
                nxt += [m for _, m in t.handle(P.MEAS, _executed(c), 1.0)]
        sent += nxt
        cmds = [c for c in nxt if c.step <= until]
    return sent


def test_a_tour_restarted_alone_goes_on_from_the_step_the_sim_is_at():
    """kill -9 of the tour while its sim runs on: the restarted tour sees the sim's measurements of later steps
    (the history, here before the map) and, as the sim executed its own commands there, goes on from the next
    step with the same commands as the uninterrupted tour, instead of stalling on commands the sim drops."""
    first = _fresh_tour()
    first.handle(P.TRUTH_INIT, P.TruthInit(np.zeros(3), 0.05, run=RUN), 0.0)
    sent = _drive(first, [m for _, m in first.handle(P.TRUTH_LANDMARKS, LANDMARKS, 0.0)], until=120)
    by_step = {c.step: c for c in sent}
    later = _drive(first, [c for c in sent if c.step > 120], until=140)
    ref = {c.step: (c.fwd, c.ang) for c in later}  # what the uninterrupted tour sends after step 120

    again = _fresh_tour()
    for s in range(1, 121):  # the history of sim/meas, delivered before the init and the map
        again.handle(P.MEAS, _executed(by_step[s]), 0.0)
    again.handle(P.TRUTH_INIT, P.TruthInit(np.zeros(3), 0.05, run=RUN), 0.0)
    out = [m for _, m in again.handle(P.TRUTH_LANDMARKS, LANDMARKS, 0.0)]
    assert again.sent == 128 and again.caught_up == 1
    assert [(c.step, (c.fwd, c.ang)) for c in out] == [(s, ref[s]) for s in range(121, 129)]


def test_a_forged_measurement_ahead_of_a_restarted_tour_costs_a_stall_never_the_run():
    """A measurement ahead with another command than the tour's: the sim may have executed it (forged
    commands), so the tour goes on from there; when the sim does not answer there with the tour's own
    commands (the measurement was forged, and the next one too), it goes back to where it was."""
    again = _fresh_tour()
    again.handle(P.TRUTH_INIT, P.TruthInit(np.zeros(3), 0.05, run=RUN), 0.0)
    forged = P.Cmd(0.05, 0.01, 300, RUN)  # a step ahead, with a command this tour never sends there
    again.handle(P.MEAS, _executed(forged), 0.0)
    out = [m for _, m in again.handle(P.TRUTH_LANDMARKS, LANDMARKS, 0.0)]
    assert [c.step for c in out] == list(range(301, 309)) and again.foreign == 1
    again.handle(P.MEAS, _executed(P.Cmd(0.05, 0.01, 301, RUN)), 0.1)  # forged too: not the tour's command
    resent = [m for _, m in again.tick(1.0)]  # unanswered: back to the last step the sim answered
    assert [c.step for c in resent] == list(range(1, 9)) and again.sent == 8
    assert again.ctx.warnings["jump-back"] == 1


def test_a_followed_state_past_the_commands_sent_does_not_end_the_pacing():
    """A forged state far ahead would make the filter look done and then hide its real, older states."""
    t, cmds = _tour(lead=20, filters=("a",), follow="a")
    assert t.handle(f"{P.FILTER_STATE}/a", _state("a", 10**9), 0.0) == []
    assert t.followers["a"].step == 0 and t.ctx.warnings["state-ahead"] == 1
    assert _run_until_paced(t, cmds, 0.0) == 20  # still held by the real filter, at step 0
    more = [m for _, m in t.handle(f"{P.FILTER_STATE}/a", _state("a", 5), 0.1)]
    assert [c.step for c in more] == list(range(21, 26))


def test_a_filter_whose_states_are_lost_paces_the_tour_by_what_its_history_says():
    """Its states stop coming (a link closed under load) while it goes on: the tour asks its history, whose
    end-of-answer marker says the newest step it keeps, and paces from there instead of dropping it after
    FOLLOW_S (and letting the sim run away from it)."""
    t, cmds = _tour(lead=20, window=100, steps=5000, follow="a")
    assert _run_until_paced(t, cmds, 0.0) == 20
    ((_, ask),) = t.tick(0.6)
    assert ask == P.Fetch(f"{P.FILTER_STATE}/a", 1, 1, RUN) and t.tick(0.7) == []  # one query at a time
    more = [m for k, m in t.on_fetched(ask.key, P.Fetched(1, 1, 1, last=15), 0.7) if k == P.CMD]
    assert t.followers["a"].step == 15 and [c.step for c in more] == list(range(21, 36))
    assert "filter progress read from a history 1 time(s)" in t.status()


def test_a_live_filter_too_busy_to_answer_keeps_pacing_and_an_unreachable_one_stops():
    t, cmds = _tour(lead=20, window=100, steps=5000, follow="a")
    assert _run_until_paced(t, cmds, 0.0) == 20
    now = 0.0
    while now < 5 * FOLLOW_S:  # no answer, its history reachable: slow is not dead
        now += 0.05
        for k, m in t.tick(now):
            assert k == P.FETCH
            t.on_fetched(m.key, P.Fetched(m.lo, m.hi, 0, (), answered=False, alive=True), now)
    assert t.followers["a"].pacing and t.sent == 20 and "producer alive" in t.status()
    end = now + 2 * FOLLOW_S
    while now < end and t.followers["a"].pacing:  # then unreachable (killed, cut off): it stops pacing
        now += 0.05
        for k, m in t.tick(now):
            if k == P.FETCH:
                t.on_fetched(m.key, P.Fetched(m.lo, m.hi, 0, (), answered=False, alive=False), now)
    assert not t.followers["a"].pacing and t.sent > 20 and now - t.followers["a"].t < FOLLOW_S + 0.1
