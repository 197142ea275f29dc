"""Catching up from the histories (runtime/catchup.py) with the recorder's view of what it lacks
(tools/scoring.Recorder.lacking): a fake bus whose history holds chosen steps."""

from __future__ import annotations

import time

import numpy as np

from lmsim_zenoh.runtime.catchup import PASSED_TRIES, CatchUp, ranges
from lmsim_zenoh.tools.scoring import QUIET_S, Recorder
from lmsim_zenoh.wire import protocol as P

RUN = "a1b2"


class HistoryBus:
    """``fetch`` answers from ``held[key]`` (step -> message) the first MAX_FETCH kept steps of a range;
    ``fail`` queries raise first (no route yet)."""

    def __init__(self, held: dict[str, dict[int, object]], fail: int = 0) -> None:
        self.held, self.fail, self.queries = held, fail, []

    def fetch(self, f: P.Fetch, timeout: float = 10.0) -> list:
        self.queries.append(f)
        if self.fail:
            self.fail -= 1
            raise RuntimeError("no route")
        got = [m for s, m in sorted(self.held.get(f.key, {}).items()) if f.lo <= s <= f.hi]
        return [m for m in got if f.run is None or m.run in (None, f.run)][:P.MAX_FETCH]


def _state(step: int, run: str = RUN) -> P.FilterState:
    return P.FilterState(step, step * 0.1, "ekf", np.array([step * 0.01, 0.0, 0.0]), np.eye(3) * 0.01,
                         np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2, 2)), run=run)


def _truth(step: int) -> P.TruthPose:
    return P.TruthPose(step, step * 0.1, np.array([step * 0.01, 0.0, 0.0]), None, RUN)


def test_ranges_split_at_holes_and_at_max_fetch():
    assert ranges(np.array([1, 2, 3, 7, 8, 20])) == [(1, 3), (7, 8), (20, 20)]
    assert ranges(np.arange(1, 2501)) == [(1, 1000), (1001, 2000), (2001, 2500)]
    assert ranges(np.zeros(0, np.int64)) == []


def recorder_with_truth(steps: int) -> Recorder:
    """A recorder of filter ``ekf`` that has the run's init and every true pose up to ``steps``."""
    rec = Recorder(None, steps, filters=("ekf",))
    rec.on_message(P.TRUTH_INIT, P.TruthInit(np.zeros(3), 0.1, run=RUN))
    for s in range(1, steps + 1):
        rec.on_message(P.TRUTH_POSE, _truth(s))
    return rec


def test_a_recorder_that_lost_states_gets_them_all_from_the_history():
    steps = 2500
    rec = recorder_with_truth(steps)
    for s in [*range(1, 100), *range(700, 1200)]:  # live: a hole, and nothing after step 1199
        rec.on_message("filter/state/ekf", _state(s))
    held = {"filter/state/ekf": {s: _state(s) for s in range(1, steps + 1)}}
    held["filter/state/ekf"][5000] = _state(5000, run="other")  # another run's: never taken
    bus = HistoryBus(held, fail=2)
    c = CatchUp(bus, rec.lacking, rec.on_fetched, run=lambda: RUN)
    now = time.monotonic() + QUIET_S  # the streams are quiet: what is beyond the newest state is asked for too
    for _ in range(10):
        c.round(now)
        c._keys["filter/state/ekf"].next_try = 0  # no waiting for the back-off in a unit test
    assert c.settled(now) and not c.unavailable()
    assert rec.complete(steps, 1)
    assert rec.summary(steps, 0)["filters"]["ekf"]["missing_steps"] == 0
    assert all(f.run == RUN for f in bus.queries)


def test_what_the_history_went_past_is_given_up_as_unavailable_and_the_rest_is_asked_again_with_back_off():
    steps = 300
    rec = recorder_with_truth(steps)
    rec.on_message("filter/state/ekf", _state(1))
    # The filter skipped 50..59 (lost) and has computed up to 200 so far: 201.. are not there yet.
    held = {"filter/state/ekf": {s: _state(s) for s in range(1, 201) if not 50 <= s < 60}}
    bus = HistoryBus(held)
    c = CatchUp(bus, rec.lacking, rec.on_fetched)
    now = time.monotonic() + QUIET_S
    for _ in range(PASSED_TRIES + 2):
        c.round(now)
        c._keys["filter/state/ekf"].next_try = 0
    assert c.unavailable() == {"filter/state/ekf": 10}
    assert c.outstanding() == {"filter/state/ekf": steps - 200}  # still asked for: the filter may be slow
    assert c._keys["filter/state/ekf"].backoff > 0 and "catching up filter/state/ekf 100 step(s)" in c.status()
    for s in range(201, steps + 1):  # the slow filter gets there
        held["filter/state/ekf"][s] = _state(s)
    c._keys["filter/state/ekf"].next_try = 0
    c.round(now)
    assert c.settled(now) and rec.summary(steps, 0)["filters"]["ekf"]["missing_steps"] == 10
