"""Catching up from the histories (runtime/catchup.py) with the recorder's view of what it lacks
(tools/scoring.Recorder.lacking): a fake bus whose history holds chosen steps."""

from __future__ import annotations

import os
import re
import signal
import threading
import time

import numpy as np
from conftest import wait_for

from lmsim_zenoh.nodes.record import RecordingGaps
from lmsim_zenoh.runtime.catchup import PASSED_TRIES, CatchUp, ranges
from lmsim_zenoh.tools.mcap_io import McapWriter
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


def test_gap_fetch_asks_for_the_holes_between_what_a_logic_had_and_gives_up_what_is_not_kept():
    from lmsim_zenoh.runtime.catchup import GapFetch
    from lmsim_zenoh.runtime.retry import MIN_S

    g, key = GapFetch(lambda: RUN), "filter/state/ekf"
    for s in [5, 6, *range(10, 2000), 10**12]:  # holes 7..9 and 2000..10**12-1 (a forged step: one range)
        g.note(key, s)
    ((_, f),) = g.requests(0.0)
    assert f == P.Fetch(key, 7, 9, RUN) and g.requests(0.0) == []  # one query per key at a time
    g.note(key, 8)  # the history's answer, as inputs
    g.on_fetched(key, P.Fetched(7, 9, 1, ((7, 7), (9, 9))), 0.0)  # 7 and 9 are not kept: given up
    ((_, f),) = g.requests(0.0)
    assert (f.lo, f.hi) == (2000, 2000 + P.MAX_FETCH - 1)
    g.on_fetched(key, P.Fetched(f.lo, f.hi, 0, (), answered=False, alive=True), 0.0)  # no answer: back-off
    assert g.requests(0.0) == [] and len(g.requests(MIN_S)) == 1
    assert "1 caught up from the history" in g.status(0.0) and "2 not kept" in g.status(0.0)


def test_a_viewer_recording_paused_for_10_s_mid_run_ends_with_every_step(tmp_path, procs, router):
    """``lmsim viewer --rrd`` gets SIGSTOP at step 100 of a real-time run and SIGCONT 10 s later: its recording
    catches up from the histories and has every step's true pose and both filters' estimates."""
    import pytest

    pytest.importorskip("rerun")
    from test_faults import StepWatch
    from test_viewer import read_rrd, temporal_steps

    steps = 600  # 30 s of real time (dt 0.05 s): the pause is mid-run
    rrd = tmp_path / "run.rrd"
    procs.start("sim", "--connect", router, "--seed", "4")
    procs.start("filter", "--connect", router, "--type", "ekf_slam,naive")
    viewer = procs.start("viewer", "--rrd", str(rrd), "--connect", router)
    wait_for(lambda: "recording to" in procs.log(viewer), 30, "the viewer to start")
    w = StepWatch(router, "sim/meas", 100, lambda: os.kill(viewer.pid, signal.SIGSTOP))
    try:
        traj = procs.start("trajectory", "--connect", router, "--steps", str(steps), "--seed", "4")
        wait_for(w.fired.is_set, 60, "step 100")
        threading.Event().wait(10)  # the pause itself (what this test is about), not a wait for an event
        os.kill(viewer.pid, signal.SIGCONT)
    finally:
        w.close()
    assert traj.wait(120) == 0, procs.log(traj)

    def caught_up() -> bool:  # the viewer's last status line: every step logged, nothing asked for any more
        lines = [ln for ln in procs.log(viewer).splitlines() if "true poses, filter states" in ln]
        if not lines:
            return False
        m = re.search(r"logged (\d+) true poses, filter states ekf_slam=(\d+), naive=(\d+)", lines[-1])
        asked = [int(n) for n in re.findall(r"(\d+) asked for", lines[-1])]
        return bool(m) and min(int(x) for x in m.groups()) >= steps and not any(asked)

    wait_for(caught_up, 120, "the viewer to have logged every step")
    assert "caught up from the history" in procs.log(viewer)  # it was behind, and caught up
    assert procs.stop(viewer, timeout=30) == 0, procs.log(viewer)
    by = read_rrd(rrd)
    want = set(range(1, steps + 1))
    for entity in ("/world/truth/pose", "/world/filters/ekf_slam/pose", "/world/filters/naive/pose"):
        got = set(temporal_steps(by[entity]).tolist())
        assert want <= got, (entity, len(want - got), sorted(want - got)[:10])


class MarkerBus(HistoryBus):
    """A history that ends each answer with its marker: ``last``, its newest step (``last_override``: a
    forged one)."""

    def __init__(self, held: dict[str, dict[int, object]], last_override: int | None = None) -> None:
        super().__init__(held)
        self.last_override = last_override

    def fetch_answer(self, f: P.Fetch, timeout: float = 10.0) -> tuple[list, P.Fetched]:
        msgs = self.fetch(f, timeout)
        last = self.last_override or max(self.held.get(f.key, {0: None}))
        return msgs, P.Fetched(f.lo, f.hi, len(msgs), (), True, True, last)


def _meas(step: int) -> P.Meas:
    return P.Meas(step, step * 0.1, np.array([1.0, 0.0]), np.zeros(0, np.int64), np.zeros(0), np.zeros(0), run=RUN)


def test_a_recording_whose_live_feed_stopped_learns_from_the_histories_that_the_run_went_on(tmp_path):
    """``lmsim record`` after its links were closed and its subscriptions never delivered again: the quiet
    keys' histories are asked how far they are, and every step is fetched; a forged 'newest step' is taken
    at most MAX_AHEAD beyond what was recorded."""
    steps, live = 600, 100
    held = {P.MEAS: {s: _meas(s) for s in range(1, steps + 1)},
            "filter/state/ekf": {s: _state(s) for s in range(1, steps + 1)}}
    for forged, want in ((None, steps), (10**12, live + P.MAX_AHEAD)):
        w = McapWriter(tmp_path / f"{forged}.mcap", flush_s=None)
        for s in range(1, live + 1):
            w.write(P.MEAS, P.encode(held[P.MEAS][s]))
            w.write("filter/state/ekf", P.encode(held["filter/state/ekf"][s]))
        assert RecordingGaps(w, lambda k: True).lacking(time.monotonic() + 5) == {}  # no bus: nothing to learn
        gaps = RecordingGaps(w, lambda k: True, MarkerBus(held, forged))
        lacking = gaps.lacking(time.monotonic() + 5)
        assert {k: (int(v[0]), int(v[-1])) for k, v in lacking.items()} == \
            {k: (live + 1, want) for k in held}
        if forged is None:
            c = CatchUp(gaps.bus, gaps.lacking, gaps.deliver)

            def complete(c: CatchUp = c, w: McapWriter = w) -> bool:
                c.round(time.monotonic() + 5)
                return all(len(w.steps.get(k, ())) == steps for k in held)

            wait_for(complete, 30, "every step fetched")
        w.close()
