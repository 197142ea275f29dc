"""One namespace, one run: a second sim in a namespace is refused with one line (exit status 2), the first
goes on and says so; latched keys carry the run id; history replies of another run are ignored."""

from __future__ import annotations

import time

import numpy as np
from conftest import wait_for
from test_catchup import HistoryBus, _state

from lmsim_zenoh.wire import protocol as P


def test_a_second_sim_in_a_namespace_exits_with_one_line_and_the_first_goes_on(procs, router):
    first = procs.start("sim", "--connect", router, "--seed", "3")
    wait_for(lambda: "world:" in procs.log(first), 30, "the first sim")
    t0 = time.monotonic()
    second = procs.start("sim", "--connect", router, "--seed", "4")
    assert second.wait(30) == 2, procs.log(second)
    errors = [ln for ln in procs.log(second).splitlines() if "ERROR" in ln]
    assert len(errors) == 1 and "another simulator (run " in errors[0], procs.log(second)
    assert time.monotonic() - t0 < 30
    stamps = {k: ln.split()[0] for ln in procs.log(second).splitlines() for k in ("world:", "ERROR") if k in ln}
    secs = [sum(float(x) * m for x, m in zip(t.split(":"), (3600, 60, 1), strict=True)) for t in
            (stamps["world:"], stamps["ERROR"])]
    assert secs[1] - secs[0] <= 1.0, stamps  # refused within a second of its start (its world built)
    wait_for(lambda: "a second simulator (run " in procs.log(first), 10, "the first sim to say so")
    assert first.poll() is None  # it goes on
    assert procs.stop(first) == 0


def test_latched_maps_carry_the_run_and_old_payloads_without_it_still_decode():
    lm = P.TruthLandmarks(np.array([1, 2]), np.zeros((2, 2)), run="ab12")
    assert P.decode(P.TRUTH_LANDMARKS, P.encode(lm)).run == "ab12"
    assert P.decode(P.TRUTH_LANDMARKS, P.encode(P.TruthLandmarks(np.array([1]), np.zeros((1, 2))))).run is None


def test_history_replies_of_another_run_are_ignored():
    from lmsim_zenoh.runtime.bus import Bus, BusConfig  # the real fetch's filter, on a fake session

    class Reply:
        def __init__(self, payload: bytes) -> None:
            self.ok = type("S", (), {"payload": type("P", (), {"to_bytes": lambda _s: payload})()})()

    class Session:
        def get(self, *a, **k):
            return [Reply(P.encode(_state(5, run="other"))), Reply(P.encode(_state(5))), Reply(P.encode(_state(6)))]

    bus = Bus(BusConfig(), "t")
    bus._session = Session()
    got = bus.fetch(P.Fetch("filter/state/ekf", 1, 10, "a1b2"))
    assert [(m.step, m.run) for m in got] == [(5, "a1b2"), (6, "a1b2")]
    assert HistoryBus  # (the fake history bus of test_catchup filters by run the same way)
