"""The long history of per-step keys: on disk (StepHistory), served by the sim's queryable, fetched
by a filter that starts late; the fetched run equals the live one bit for bit."""

from __future__ import annotations

import os
import signal

import msgpack
import numpy as np
import pytest
import zenoh
from conftest import wait_for
from test_nodes import Capture

from lmsim_zenoh.runtime.history import StepHistory
from lmsim_zenoh.wire import protocol as P


def test_step_history_keeps_the_last_size_steps_in_order():
    h = StepHistory(size=100)
    for k in range(1, 351):
        h.append(k, f"p{k}".encode() * (k % 5 + 1))
    assert h.last == 350 and h.first == 251
    got = h.read(1, 400)
    assert [s for s, _ in got] == list(range(251, 351))
    assert got[0][1] == b"p251" * 2
    assert h.read(300, 310) == [(k, f"p{k}".encode() * (k % 5 + 1)) for k in range(300, 311)]
    h.append(200, b"again")  # a restarted sim publishing its journal again: ignored
    assert h.read(200, 200) == [] and h.read(350, 350)[0][1] == b"p350" * 1
    assert len(h._segs) <= 2  # disk use stays bounded
    h.append(400, b"after a hole")  # a hole (a filter that skipped steps): a new segment, the rest is kept
    assert h.read(349, 1000) == [(349, b"p349" * 5), (350, b"p350"), (400, b"after a hole")]
    assert len(h._segs) <= 2
    assert len(h.read(400, 400, max_bytes=1)) == 1  # at least one payload, whatever the limit
    h.close()
    assert h.read(1, 10) == []


@pytest.mark.parametrize("payload", [None, b"", b"\xff\x00garbage", msgpack.packb([1, 2]),
                                     msgpack.packb({"v": 2, "from": 1, "to": 2}),
                                     msgpack.packb({"v": 1, "from": 0, "to": 5}),
                                     msgpack.packb({"v": 1, "from": 5, "to": 4}),
                                     msgpack.packb({"v": 1, "from": 1.5, "to": 4}),
                                     msgpack.packb({"v": 1, "from": True, "to": 4})])
def test_malformed_history_queries_are_rejected(payload):
    with pytest.raises(P.DecodeError):
        P.decode_history_query(payload)


def test_history_answers_the_first_max_fetch_steps_it_keeps_of_a_range():
    assert P.decode_history_query(P.Fetch(P.MEAS, 7, 10**12).query_payload()) == (7, 10**12)
    h = StepHistory(3000)
    for k in range(1, 5001):
        h.append(k, msgpack.packb(k))
    assert [s for s, _ in h.read(1, 10**12, max_count=P.MAX_FETCH)] == list(range(2001, 2001 + P.MAX_FETCH))
    assert [s for s, _ in h.read(4990, 10**12, max_count=P.MAX_FETCH)] == list(range(4990, 5001))
    assert h.read(1, 2000, max_count=P.MAX_FETCH) == []
    h.close()


STEPS = P.MEMORY_CACHE + 1500  # beyond what Zenoh's in-memory cache holds: the start of the run is on disk


def test_a_late_filter_replays_the_run_from_the_disk_history_and_equals_the_live_one(procs, router, zsession):
    cap = Capture(zsession, "filter/state/**")
    sim = procs.start("sim", "--connect", router, "--seed", "7")
    live = procs.start("filter", "--connect", router, "--type", "ekf_slam", "--name", "live")
    wait_for(lambda: len(cap.by_key("filter/state/live")) >= 1, 30, "the live filter to start")
    traj = procs.start("trajectory", "--connect", router, "--steps", str(STEPS), "--fast", "--seed", "7")
    assert traj.wait(300) == 0, procs.log(traj)
    wait_for(lambda: STEPS in cap.steps("filter/state/live"), 60, "the live filter to finish")
    # A garbage query on the history is refused; the sim goes on serving.
    replies = list(zsession.get(f"{P.HISTORY}/{P.MEAS}", payload=b"\x00garbage", timeout=5))
    assert replies and all(r.ok is None for r in replies)
    late = procs.start("filter", "--connect", router, "--type", "ekf_slam", "--name", "late")
    wait_for(lambda: STEPS in cap.steps("filter/state/late"), 120, "the late filter to catch up")
    assert cap.steps("filter/state/late") == list(range(0, STEPS + 1))
    a = {s.step: s for s in (P.decode("filter/state/live", p) for p in cap.by_key("filter/state/live"))}
    b = [P.decode("filter/state/late", p) for p in cap.by_key("filter/state/late")]
    for s in b:
        r = a[s.step]
        assert not s.lost and s.pose.tobytes() == r.pose.tobytes(), s.step
        assert s.pose_cov.tobytes() == r.pose_cov.tobytes() and np.array_equal(s.ids, r.ids), s.step
        assert s.landmarks.tobytes() == r.landmarks.tobytes(), s.step
        assert s.landmark_cov.tobytes() == r.landmark_cov.tobytes(), s.step
    for p in (late, live, sim):
        assert procs.stop(p) == 0
    assert "from the history" in procs.log(late)
    assert "malformed query" in procs.log(sim)
    cap.close()


def test_a_filter_started_past_the_end_of_a_short_history_takes_what_it_keeps(procs, router, zsession):
    """The history keeps only the last --history steps of a finished run: a filter started then resumes from
    the first step kept (marked lost: the earlier steps are gone) instead of waiting for step 1 forever."""
    keep, steps = 700, 2500
    cap = Capture(zsession, "filter/state/**")
    sim = procs.start("sim", "--connect", router, "--seed", "3", "--history", str(keep))
    traj = procs.start("trajectory", "--connect", router, "--steps", str(steps), "--fast", "--seed", "3")
    assert traj.wait(300) == 0, procs.log(traj)
    late = procs.start("filter", "--connect", router, "--type", "ekf_slam", "--name", "late")
    wait_for(lambda: steps in cap.steps("filter/state/late"), 60, "the late filter to reach the last step")
    got = cap.steps("filter/state/late")
    # It resumes at the first step the history keeps, whatever Zenoh's cache handed it (under load only its
    # newest samples, or none).
    first = steps - keep + 1
    assert got == [0, *range(first, steps + 1)], (got[:3], got[-3:])
    states = [P.decode("filter/state/late", p) for p in cap.by_key("filter/state/late")]
    assert [s.lost for s in states] == [False] + [True] * (steps - first + 1)  # every state after the gap says so
    for p in (late, sim):
        assert procs.stop(p) == 0
    assert f"expected step 1, next received is {first}" in procs.log(late)
    cap.close()


def _history(zsession, key: str, lo: int, hi: int) -> dict[int, bytes]:
    """What ``history/<key>`` answers for lo..hi, by step (MAX_FETCH a query, as a consumer asks)."""
    got: dict[int, bytes] = {}
    while lo <= hi:
        replies = [r.ok.payload.to_bytes() for r in zsession.get(
            f"{P.HISTORY}/{key}", payload=P.Fetch(key, lo, hi).query_payload(), timeout=10,
            consolidation=zenoh.ConsolidationMode.NONE) if r.ok is not None]
        steps = [P.decode(key, p).step for p in replies]
        got.update(zip(steps, replies, strict=True))
        if not steps:
            break
        lo = max(steps) + 1
    return got


def test_a_filter_serves_its_states_from_its_history_also_after_a_kill_9(procs, router, zsession):
    """filter/state/<name> has the on-disk history of the sim's keys: a consumer that missed states fetches
    them; a filter restarted after kill -9 rebuilds them from the sim's history and serves those of its
    previous life too, bit for bit."""
    steps = 1200
    cap = Capture(zsession, "filter/state/**")
    procs.start("sim", "--connect", router, "--seed", "5")
    filt = procs.start("filter", "--connect", router, "--type", "ekf_slam")
    wait_for(lambda: len(cap.by_key("filter/state/ekf_slam")) >= 1, 30, "the filter to start")
    traj = procs.start("trajectory", "--connect", router, "--steps", str(steps), "--fast", "--seed", "5")
    assert traj.wait(300) == 0, procs.log(traj)
    wait_for(lambda: steps in cap.steps("filter/state/ekf_slam"), 60, "the filter to finish")
    live = {P.decode("filter/state/ekf_slam", p).step: p for p in cap.by_key("filter/state/ekf_slam")}
    served = _history(zsession, "filter/state/ekf_slam", 1, steps)
    assert sorted(served) == list(range(1, steps + 1))
    assert all(served[s] == live[s] for s in served)  # the very payloads published
    os.kill(filt.pid, signal.SIGKILL)
    filt.wait(10)
    procs.start("filter", "--connect", router, "--type", "ekf_slam")
    wait_for(lambda: len(_history(zsession, "filter/state/ekf_slam", steps, steps)) == 1, 60,
             "the restarted filter to replay the run")
    again = _history(zsession, "filter/state/ekf_slam", 1, steps)
    assert sorted(again) == list(range(1, steps + 1)) and all(again[s] == live[s] for s in again)
    cap.close()
