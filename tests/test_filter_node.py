"""The filter node's step ordering and its defences: in order, early steps held briefly, gaps marked
lost, never mis-paired; forged or implausible measurements dropped by reason, the state untouched."""

from __future__ import annotations

import numpy as np
import pytest

from lmsim_zenoh.core.config import NOISE_PROFILES
from lmsim_zenoh.core.motion import Constraints
from lmsim_zenoh.core.sensing import SensorLimits
from lmsim_zenoh.nodes.filter import FilterOptions, build_filters
from lmsim_zenoh.runtime.filter_runner import JUMP_MIN, MAX_AHEAD, REORDER_WAIT_S, FilterRunner
from lmsim_zenoh.wire import protocol as P
from lmsim_zenoh.wire.plausibility import MAX_DETECTIONS

RUN = "abc123"
INIT = P.TruthInit(np.zeros(3), 0.05, NOISE_PROFILES["low"], Constraints(), SensorLimits(), False, 10.0, RUN)


def _runner(kind: str = "naive") -> FilterRunner:
    r = FilterRunner(INIT, build_filters(FilterOptions(type=kind), INIT))
    r.set_landmarks(P.TruthLandmarks(np.arange(5), np.array([[1.0, 0.0], [2, 0], [0, 2], [5, 5], [-1, -1]])))
    return r


def _meas(step: int, fwd: float = 0.1, ids=(), ranges=(), bearings=(), run: str | None = RUN) -> P.Meas:
    return P.Meas(step, step * 0.05, (fwd, 0.0), np.array(ids, dtype=np.int64), np.array(ranges, dtype=float),
                  np.array(bearings, dtype=float), run)


def _ready(r: FilterRunner, now: float, log_gap=lambda s: None, history: dict[int, P.Meas] | None = None):
    """``r.ready`` with its history queries answered at once from ``history`` (default: a history
    that has none of the steps asked for), as the bus adapter answers them."""
    out = []
    while True:
        out += r.ready(now, log_gap)
        reqs = r.take_requests()
        if not reqs:
            return out
        for f in reqs:  # as the history's queryable: the first MAX_FETCH kept steps of the range
            kept = sorted(k for k in (history or {}) if f.lo <= k <= f.hi)[:P.MAX_FETCH]
            got = [history[k] for k in kept] if f.key == P.MEAS else []
            for m in got:
                r.add_meas(m)
            r.on_fetched(f.key, P.Fetched(f.lo, f.hi, len(got)), now)


def test_steps_in_order_gap_marked_lost_duplicate_dropped():
    r = _runner()
    gaps: list[str] = []
    for k in (2, 1, 4, 5):  # 2 arrives before 1; 3 never arrives
        assert r.add_meas(_meas(k)) is None
    assert [m.step for m in _ready(r, 0.0, gaps.append)] == [1, 2]
    assert _ready(r, REORDER_WAIT_S / 2, gaps.append) == []  # 4 and 5 wait for 3, asked of the history again
    assert not r.lost
    assert [m.step for m in _ready(r, REORDER_WAIT_S * 2, gaps.append)] == [4, 5]
    assert r.gaps == 1 and len(gaps) == 1 and "expected step 3" in gaps[0] and "1 step(s) missing" in gaps[0]
    assert r.lost and r.lost_at == 4 and r.missed == 1
    (_, st), = r.states(5, 0.25)
    assert st.lost and st.run == RUN and P.decode("filter/state/naive", P.encode(st)).lost
    why, text = r.add_meas(_meas(4))  # a duplicate is dropped with a reason
    assert why == "duplicate" and "already processed" in text
    assert r.next_step == 6


def test_each_step_is_predicted_with_its_own_command():
    r = _runner()
    for k, fwd in ((1, 0.1), (2, 0.05), (3, 0.02)):
        r.add_meas(_meas(k, fwd))
    for m in r.ready(0.0, lambda s: None):
        r.process(m)
    (_, st), = r.states(3, 0.15)
    assert st.pose[0] == pytest.approx(0.17, abs=1e-12) and not st.lost


@pytest.mark.parametrize("meas,why", [
    (_meas(1, run="ffff"), "other-run"),
    (_meas(10**15), "far-ahead"),
    (_meas(2**63 - 1), "far-ahead"),
    (_meas(1, ids=[3], ranges=[1e9], bearings=[100.0 % 3]), "implausible"),
    (_meas(1, ids=[0], ranges=[1.0], bearings=[3.0]), "implausible"),  # behind the vehicle: outside the FOV
    (_meas(1, ids=[99], ranges=[1.0], bearings=[0.0]), "implausible"),  # not in the map
    (_meas(1, ids=[0, 0], ranges=[1.0, 1.0], bearings=[0.0, 0.0]), "implausible"),  # an id twice
    (_meas(1, ids=[-1], ranges=[1.0], bearings=[0.0]), "implausible"),  # hidden although shown
    (_meas(1, ids=list(range(MAX_DETECTIONS + 1)), ranges=[1.0] * (MAX_DETECTIONS + 1),
           bearings=[0.0] * (MAX_DETECTIONS + 1)), "implausible"),
    (_meas(1, fwd=5.0), "implausible"),  # executed command beyond d_max
    (P.Meas(1, 99.0, (0.1, 0.0), np.zeros(0, np.int64), np.zeros(0), np.zeros(0), RUN), "implausible"),  # t
])
def test_forged_measurements_are_dropped_and_the_genuine_one_still_taken(meas, why):
    r = _runner("ekf_slam")
    got = r.add_meas(meas)
    assert got is not None and got[0] == why, got
    assert r.add_meas(_meas(1, ids=[0], ranges=[1.0], bearings=[0.0])) is None  # the real step 1
    assert [m.step for m in r.ready(0.0, lambda s: None)] == [1]
    assert not r.lost and not r.ahead.get(10**15)


def test_missing_steps_come_from_the_history_in_order_and_the_filter_is_not_lost():
    r = _runner()
    history = {k: _meas(k, fwd=0.01 * (k % 7)) for k in range(1, 3001)}
    live = range(2990, 3001)  # a late start: the live stream is far ahead of step 1
    for k in live:
        r.add_meas(history[k])
    got = []
    for t in range(10):
        got += [m.step for m in _ready(r, float(t), history=history)]
    assert got == list(range(1, 3001)) and not r.lost and r.gaps == 0
    assert 2989 <= r.fetched <= 3000  # all but the live ones (which the history also has)


def test_a_sustained_jump_beyond_the_window_is_taken_and_marked_lost():
    r = _runner()
    first = 5 + MAX_AHEAD
    for k in range(first, first + JUMP_MIN - 1):  # e.g. a filter restarted past the end of the history
        assert r.add_meas(_meas(k))[0] == "far-ahead"
        assert _ready(r, 0.0) == []
    r.add_meas(_meas(first + JUMP_MIN - 1))
    got = [m for t in (0.0, 0.4, 0.8, 1.2) for m in _ready(r, t)]
    assert [m.step for m in got] == list(range(first, first + JUMP_MIN))
    assert r.lost and r.missed == first - 1
    assert r.add_meas(_meas(first + JUMP_MIN)) is None  # the rest of the run is within the window now


def test_no_jump_while_the_stream_goes_on():
    r = _runner()
    for k in (1, 2):
        r.add_meas(_meas(k))
    assert len(_ready(r, 10.0)) == 2
    for k in range(5000, 5000 + JUMP_MIN):  # a forged burst while genuine steps flow
        r.add_meas(_meas(k))
    assert _ready(r, 10.1) == [] and not r.lost
    r.add_meas(_meas(3))
    assert [m.step for m in _ready(r, 10.2)] == [3] and not r.ahead


def test_one_forged_far_ahead_step_never_moves_the_filter():
    r = _runner()
    r.add_meas(_meas(10**15))
    for t in (0.0, 0.4, 0.8, 5.0, 50.0):
        assert _ready(r, t) == []
    assert r.next_step == 1 and not r.lost


def test_a_mapping_filter_gets_the_true_pose_of_every_step_of_a_backlog():
    """Measurements that wait for their true poses are processed several at a time once the poses come:
    each step with its own pose (none of the batch's poses is discarded by the step before it)."""
    r = _runner("ekf_map")
    truth = {k: np.array([0.1 * k, 0.01 * k, 0.0]) for k in range(1, 6)}
    for k in truth:
        assert r.add_meas(_meas(k)) is None
    assert _ready(r, 0.0) == []  # no pose yet
    for k, pose in truth.items():
        assert r.add_truth_pose(P.TruthPose(k, 0.05 * k, pose, run=RUN)) is None
    batch = _ready(r, 0.0)
    assert [m.step for m in batch] == [1, 2, 3, 4, 5]
    for m in batch:
        r.process(m)
        (_, st), = r.states(m.step, m.t)
        np.testing.assert_allclose(st.pose, truth[m.step], atol=1e-12)


def test_samples_reported_missed_make_the_filter_ask_the_history_at_once():
    """Zenoh reports samples lost on the link (on_missed): the filter asks the history for what follows
    its next step, without waiting for a later sample to show the gap (none may come: the sim may be done)."""
    from conftest import LogicCtx

    from lmsim_zenoh.nodes.filter import NODE

    f = NODE.make(FilterOptions(type="naive"))
    f.start(LogicCtx(), 0.0)
    f.handle(P.TRUTH_INIT, INIT, 0.0)
    for k in (1, 2, 3):
        f.handle(P.MEAS, _meas(k), 0.0)
    assert f.processed == 3
    out = f.on_missed(P.MEAS, 40, 0.1)
    fetches = [m for k, m in out if k == P.FETCH and m.key == P.MEAS]
    assert len(fetches) == 1 and fetches[0].lo == 4 and fetches[0].hi >= 4


@pytest.mark.parametrize("live", [(), tuple(range(2281, 2501))])
def test_a_filter_started_past_the_start_of_a_short_history_resumes_at_its_first_kept_step(live):
    """The run is over and the history keeps 1801..2500; Zenoh's cache handed the new filter nothing, or only
    its newest steps. It asks from step 1, then for what the history keeps, and resumes at 1801 (lost)."""
    r = _runner()
    history = {k: _meas(k) for k in range(1801, 2501)}
    for k in live:
        r.add_meas(history[k])
    gaps: list[str] = []
    got = []
    for t in range(12):
        got += [m.step for m in _ready(r, t * REORDER_WAIT_S / 2, gaps.append, history=history)]
    assert got == list(range(1801, 2501))
    assert r.lost and r.lost_at == 1801 and r.missed == 1800 and len(gaps) == 1
    assert "expected step 1, next received is 1801" in gaps[0]
