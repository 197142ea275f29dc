"""A history's answer tells "not kept" from "no answer" (its end-of-answer marker), and a consumer that got no
answer keeps asking with back-off while the producer is alive (runtime/retry.py): in pure code with a fake
clock, through a real bus, and in the filter's and the recorder's catch-up."""

from __future__ import annotations

import time

import numpy as np
import zenoh
from conftest import wait_for

from lmsim_zenoh.runtime.bus import Bus, BusConfig
from lmsim_zenoh.runtime.catchup import CatchUp
from lmsim_zenoh.runtime.filter_runner import FETCH_TRIES, FilterRunner
from lmsim_zenoh.runtime.history import StepHistory
from lmsim_zenoh.runtime.retry import GONE_S, MAX_S, MIN_S, Backoff
from lmsim_zenoh.tools.scoring import QUIET_S, Recorder
from lmsim_zenoh.wire import protocol as P

RUN = "c0ffee"


def test_backoff_doubles_to_its_cap_and_never_gives_up_on_a_live_producer():
    b, now = Backoff(), 100.0
    delays = []
    for _ in range(12):
        assert b.no_answer(now, alive=True)  # alive: always ask again
        delays.append(b.delay)
        assert not b.due(now) and b.due(b.next_at)
        now = b.next_at
    assert delays[0] == MIN_S and delays[1] == 2 * MIN_S and delays[-1] == MAX_S and max(delays) == MAX_S
    now += 10 * GONE_S  # a live producer that does not answer for a long while is still not gone
    assert b.no_answer(now, alive=True) and not b.gone(now)
    assert "producer alive" in b.describe("sim/meas", now) and f"every {MAX_S:.1f} s" in b.describe("sim/meas", now)
    b.answered()
    assert not b.waiting() and b.due(0.0) and b.describe("sim/meas", now) == ""


def test_a_producer_is_gone_only_when_unreachable_at_every_unanswered_query_for_gone_s():
    b, now = Backoff(), 0.0
    assert b.no_answer(now, alive=False)  # a flap: unreachable, but not for long
    assert b.no_answer(now + GONE_S / 2, alive=True)  # reachable again: the absence starts over
    assert b.no_answer(now + GONE_S, alive=False)
    assert b.no_answer(now + 1.5 * GONE_S, alive=False) and not b.gone(now + 1.5 * GONE_S)
    assert not b.no_answer(now + 2 * GONE_S, alive=False) and b.gone(now + 2 * GONE_S)
    assert "is gone" in b.describe("sim/meas", now + 2 * GONE_S)


def test_the_history_answer_names_what_it_does_not_keep_and_not_what_may_still_come():
    h = StepHistory(100)
    for s in [*range(1, 11), *range(21, 31)]:  # a hole 11..20 (a filter that skipped them)
        h.append(s, b"x")
    got, none = h.answer(5, 40)
    assert [s for s, _ in got] == [*range(5, 11), *range(21, 31)] and none == [(11, 20)]  # 31..40: not yet
    got, none = h.answer(1, 40, max_count=3)
    assert [s for s, _ in got] == [1, 2, 3] and none == []  # cut short: nothing after step 3 is answered for
    small = StepHistory(5)
    for s in range(1, 21):
        small.append(s, b"x")
    assert small.answer(1, 17)[1] == [(1, 15)]
    assert StepHistory(5).answer(1, 9) == ([], [])  # nothing published yet: nothing is "not kept"
    assert P.decode_history_end(P.history_end_payload([(1, 15)], 20)) == ([(1, 15)], 20)
    assert P.decode_history_end(b"from and to must be integers") is None  # a plain error is not a marker


def _state(step: int) -> P.FilterState:
    return P.FilterState(step, step * 0.1, "ekf", np.array([step * 0.01, 0.0, 0.0]), np.eye(3) * 0.01,
                         np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2, 2)), run=RUN)


def test_a_bus_history_says_not_kept_with_a_marker_old_consumers_skip(router):
    key = "filter/state/ekf"
    cfg = BusConfig(connect=(router,), mode="client")
    with Bus(cfg, "producer") as prod, Bus(cfg, "consumer") as cons:
        pub = prod.publisher(key, history="last", store=5)
        for s in range(1, 11):
            pub.put(_state(s))
        wait_for(lambda: cons.history_alive(key), 10, "the producer's history to be reachable")
        msgs, res = cons.fetch_answer(P.Fetch(key, 1, 20, RUN))
        assert [m.step for m in msgs] == list(range(6, 11)) and res.answered and res.alive
        assert res.none == ((1, 5),) and res.count == 5 and res.last == 10  # 11..20 may come: not in "none"
        # An old consumer (ok replies only) sees exactly the payloads, the marker being an error reply.
        replies = cons.session.get(cons.key(f"{P.HISTORY}/{key}"), payload=P.Fetch(key, 1, 20).query_payload(),
                                   consolidation=zenoh.ConsolidationMode.NONE, timeout=10)
        oks = [r.ok for r in replies if r.ok is not None]
        assert [P.decode(key, o.payload.to_bytes()).step for o in oks] == list(range(6, 11))
        assert [m.step for m in cons.fetch(P.Fetch(key, 1, 20, RUN))] == [m.step for m in msgs]
        # No producer of a key at all: no answer, and none reachable.
        msgs, res = cons.fetch_answer(P.Fetch("filter/state/nobody", 1, 5), timeout=1.0)
        assert msgs == [] and not res.answered and not res.alive


def _meas(step: int) -> P.Meas:
    return P.Meas(step, step * 0.1, (0.1, 0.0), np.zeros(0, np.int64), np.zeros(0), np.zeros(0), run=RUN)


def _runner() -> FilterRunner:
    return FilterRunner(P.TruthInit(np.zeros(3), 0.1, run=RUN), [])


def test_a_filter_keeps_asking_a_live_sim_that_does_not_answer_and_skips_only_what_it_says_it_lacks():
    """The flapping-link stall: queries that get no answer used to count as the 3 tries and the gap was skipped
    (or nothing asked again once the sim was done). Now they are asked again with back-off for as long as the
    sim is alive, and the step is given up only on answers."""
    r, now, gaps = _runner(), 1000.0, []
    r.add_meas(_meas(5))  # 1..4 missing
    assert r.ready(now, gaps.append) == [] and [(f.lo, f.hi) for f in r.take_requests()] == [(1, 4)]
    for _ in range(3 * FETCH_TRIES):  # far more unanswered queries than tries: still asking, no gap skipped
        r.on_fetched(P.MEAS, P.Fetched(1, 4, 0, (), answered=False, alive=True), now)
        assert r.ready(now, gaps.append) == [] and r.take_requests() == []  # not before the back-off
        now = r.retry.next_at
        assert r.ready(now, gaps.append) == [] and [(f.lo, f.hi) for f in r.take_requests()] == [(1, 4)]
    assert not gaps and r.next_step == 1 and r.retry.delay == MAX_S
    for s in range(1, 5):  # the link is back: the answer comes
        r.add_meas(_meas(s))
    r.on_fetched(P.MEAS, P.Fetched(1, 4, 4), now)
    assert [m.step for m in r.ready(now, gaps.append)] == [1, 2, 3, 4, 5] and not gaps and not r.lost
    assert not r.retry.waiting()


def test_a_filter_reports_a_gap_once_the_sim_said_not_kept_or_is_gone():
    r, now, gaps = _runner(), 0.0, []
    r.add_meas(_meas(5))
    for _ in range(FETCH_TRIES):  # answered: not kept
        r.ready(now, gaps.append)
        for f in r.take_requests():
            r.on_fetched(f.key, P.Fetched(f.lo, f.hi, 0, ((f.lo, f.hi),)), now)
        now += 1.0
    assert [m.step for m in r.ready(now, gaps.append)] == [5] and len(gaps) == 1 and r.lost

    r, now, gaps = _runner(), 0.0, []
    r.add_meas(_meas(5))
    while now < 3 * GONE_S and not gaps:  # no answer, and the sim unreachable all along: gone after GONE_S
        r.ready(now, gaps.append)
        for f in r.take_requests():
            r.on_fetched(f.key, P.Fetched(f.lo, f.hi, 0, (), answered=False, alive=False), now)
        now += 0.5
    assert gaps and GONE_S <= now < GONE_S + 2 * MAX_S and r.lost


class SilentBus:
    """A history that does not answer (``alive``: its producer is reachable) until ``held`` is set."""

    def __init__(self) -> None:
        self.alive, self.held, self.queries = True, None, 0

    def fetch_answer(self, f: P.Fetch, timeout: float = 10.0):
        self.queries += 1
        if self.held is None:
            return [], P.Fetched(f.lo, f.hi, 0, (), False, self.alive)
        got = [m for s, m in sorted(self.held.items()) if f.lo <= s <= f.hi]
        return got, P.Fetched(f.lo, f.hi, len(got), ())


def test_catch_up_asks_a_silent_live_producer_for_ever_and_gives_up_only_once_it_is_gone():
    steps = 50
    rec = Recorder(None, steps, filters=("ekf",))
    rec.on_message(P.TRUTH_INIT, P.TruthInit(np.zeros(3), 0.1, run=RUN))
    for s in range(1, steps + 1):
        rec.on_message(P.TRUTH_POSE, P.TruthPose(s, s * 0.1, np.zeros(3), None, RUN))
    rec.on_message("filter/state/ekf", _state(1))
    bus = SilentBus()
    c = CatchUp(bus, rec.lacking, rec.on_fetched, run=lambda: RUN)
    t0 = time.monotonic() + QUIET_S
    now = t0
    while now < t0 + 3 * GONE_S:  # alive and silent: never settled, and the status says why
        c.round(now)
        c._keys["filter/state/ekf"].next_try = 0
        now += 1.0
    assert not c.settled(now) and not c.gone(now) and "producer alive" in c.status()
    bus.alive = False
    end = now + GONE_S
    while now <= end:
        c.round(now)
        c._keys["filter/state/ekf"].next_try = 0
        now += 1.0
    assert c.gone(now) == ["filter/state/ekf"] and c.settled(now)
    bus.held = {s: _state(s) for s in range(1, steps + 1)}  # it comes back: no longer gone, and all is had
    c.round(now)
    assert not c.gone(now) and rec.summary(steps, 0)["filters"]["ekf"]["missing_steps"] == 0


def test_a_filter_whose_sim_history_does_not_answer_keeps_asking_and_ends_with_every_step(procs, router, zsession):
    """The flapping-link stall, in a process: the sim's history gives no answer to the filter's first queries
    (an error reply that is no end-of-answer marker, as a query cut off on a dying link ends), then answers.
    A filter used to count 3 such answers as "not in the history", skip steps 1..5 and mark every state lost;
    it now asks again with back-off while the sim's queryable is there, and gets every step."""
    from test_nodes import Capture

    refusals, steps, gap = 4, 20, 5  # more refusals than the 3 tries of before
    init = P.TruthInit(np.zeros(3), 0.1, run=RUN)
    payloads = {s: P.encode(_meas(s)) for s in range(1, steps + 1)}
    asked: list[int] = []

    def on_query(query) -> None:  # the sim's history/sim/meas: no answer at first, then the steps it has
        lo, hi = P.decode_history_query(query.payload.to_bytes())
        asked.append(lo)
        if len(asked) <= refusals:
            query.reply_err(b"link closing")
            return
        for s in range(lo, min(hi, steps) + 1):
            query.reply(f"{P.HISTORY}/{P.MEAS}", payloads[s])
        query.reply_err(P.history_end_payload([], steps))

    cap = Capture(zsession, "filter/state/**")
    queryable = zsession.declare_queryable(f"{P.HISTORY}/{P.MEAS}", on_query)
    filt = procs.start("filter", "--connect", router, "--type", "ekf_slam", "--name", "late")
    wait_for(lambda: "waiting for sim/truth/init" in procs.log(filt), 30, "the filter to start")
    with Bus(BusConfig(connect=(router,), mode="client"), "sim") as sim:
        sim.publisher(P.TRUTH_INIT, latched=True).put(init)
        wait_for(lambda: 0 in cap.steps("filter/state/late"), 30, "the filter's initial state")
        live = sim.publisher(P.MEAS)
        wait_for(live.matched, 30, "the filter's subscription")
        for s in range(gap + 1, steps + 1):  # live from step 6: 1..5 were missed
            live.put(_meas(s))
        wait_for(lambda: steps in cap.steps("filter/state/late"), 60, "the filter to reach the last step")
    states = [P.decode("filter/state/late", p) for p in cap.by_key("filter/state/late")]
    assert sorted(s.step for s in states) == list(range(0, steps + 1)) and not any(s.lost for s in states)
    assert asked[:refusals + 1] == [1] * (refusals + 1)  # asked again for step 1 until it came
    assert procs.stop(filt) == 0
    log = procs.log(filt)
    assert "step gap" not in log and "5 step(s) from the history" in log, log[-2000:]
    queryable.undeclare()
    cap.close()


def test_the_demo_says_which_history_is_gone_when_its_outputs_are_incomplete(caplog):
    from lmsim_zenoh.nodes.demo import INCOMPLETE, _completeness

    bus = SilentBus()
    bus.alive = False
    lacking = {"filter/state/ekf": np.arange(1, 11)}
    c = CatchUp(bus, lambda now: lacking, lambda key, msg: None)
    now = time.monotonic() - 2 * GONE_S  # unreachable at every query since then: gone by now
    while now < time.monotonic():
        c.round(now)
        c._keys["filter/state/ekf"].next_try = 0
        now += 1.0
    assert c.gone(time.monotonic()) == ["filter/state/ekf"] and c.settled(time.monotonic())
    summary = {"filters": {"ekf": {"missing_steps": 10}}}
    with caplog.at_level("ERROR"):
        assert _completeness(summary, c, best_effort=False) == INCOMPLETE
    assert "the history of filter/state/ekf is gone (unreachable)" in caplog.text
