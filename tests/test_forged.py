"""Well-formed but forged payloads on every key the sim and the filters subscribe to: every node keeps
running, the final estimates equal a clean run's bit for bit, and a step's cost stays bounded."""

from __future__ import annotations

import dataclasses
import logging
import re
import time

import msgpack
import numpy as np
from conftest import wait_for
from test_nodes import Capture, without_run

from lmsim_zenoh.core.config import NOISE_PROFILES
from lmsim_zenoh.core.motion import Constraints
from lmsim_zenoh.core.sensing import SensorLimits
from lmsim_zenoh.nodes.filter import FilterOptions, build_filters
from lmsim_zenoh.runtime.filter_runner import FilterRunner
from lmsim_zenoh.wire import protocol as P

FILTERS = ("ekf_slam", "ekf_map", "ekf_loc")
STEPS = 150


def _meas(step: int, run: str, ids, ranges, bearings, cmd=(0.1, 0.0), t=None) -> bytes:
    return msgpack.packb({"v": 1, "step": step, "t": step * 0.05 if t is None else t, "cmd": list(cmd), "ids": ids,
                          "ranges": ranges, "bearings": bearings, "run": run})


def forged(run: str, next_step: int) -> list[tuple[str, bytes]]:
    """The forgeries of issue 10, for the run ``run`` whose next step is ``next_step``."""
    k = next_step
    init = P.decode(P.TRUTH_INIT, P.encode(P.TruthInit(np.zeros(3), 0.05)))  # a valid, foreign-run init
    return [
        (P.MEAS, _meas(10**15, run, [], [], [])),
        (P.MEAS, _meas(2**64 - 1, run, [], [], [])),
        (P.MEAS, _meas(k, "0123456789abcdef", [3], [1.0], [0.0])),  # another run
        (P.MEAS, _meas(k, run, [3], [1e9], [3.0])),  # beyond the sensor
        (P.MEAS, _meas(k, run, [3] * 10_000, [1.0] * 10_000, [0.1] * 10_000)),
        (P.MEAS, _meas(k, run, list(range(1000, 11_000)), [1.0] * 10_000, [0.1] * 10_000)),
        (P.MEAS, _meas(k, run, [3], [1.0], [0.0], cmd=(5.0, 0.0))),  # beyond the constraints
        (P.TRUTH_POSE, msgpack.packb({"v": 1, "step": 10**15, "t": 5e13, "pose": [0, 0, 0], "run": run})),
        (P.TRUTH_POSE, msgpack.packb({"v": 1, "step": k, "t": k * 0.05, "pose": [1e300, 0, 0], "run": run})),
        (P.TRUTH_INIT, msgpack.packb({"v": 1, "pose": [0, 0, 0], "dt": 1e-300})),
        (P.TRUTH_INIT, msgpack.packb({"v": 1, "pose": [1e300, 0, 0], "dt": 0.05})),
        (P.TRUTH_INIT, msgpack.packb({"v": 1, "pose": [0, 0, 0], "dt": 0.05,
                                      "sensor": {"range_max": -5.0, "fov_min": -1.0, "fov_max": 1.0}})),
        (P.TRUTH_INIT, msgpack.packb({"v": 1, "pose": [0, 0, 0], "dt": 0.05, "noise": {
            "sigma_fwd": -1.0, "sigma_ang": 0.1, "sigma_range": 0.1, "sigma_bearing": 0.1}})),
        (P.TRUTH_INIT, P.encode(P.TruthInit(init.pose, 0.05, run="fedcba9876543210"))),  # another run, valid
        (P.CMD, msgpack.packb({"v": 1, "fwd": 0.1, "ang": 0.0, "step": 10**15})),
        (P.CMD, msgpack.packb({"v": 1, "fwd": 0.1, "ang": 0.0, "step": k, "run": "0123456789abcdef"})),
        (P.PLAN_GOAL, msgpack.packb({"v": 1, "x": 1e308, "y": 0.0})),
    ]


def _run(procs, router, zsession, forge: bool) -> tuple[dict[str, bytes], str]:
    cap = Capture(zsession)
    sim = procs.start("sim", "--connect", router, "--seed", "6", name="sim")
    filt = procs.start("filter", "--connect", router, "--type", ",".join(FILTERS), name="filter")
    wait_for(lambda: all(cap.by_key(f"filter/state/{n}") for n in FILTERS), 30, "the filters to start")
    traj = procs.start("trajectory", "--connect", router, "--steps", str(STEPS), "--fast", "--seed", "6",
                       "--window", "2", name="traj")
    if forge:
        run = P.decode(P.TRUTH_INIT, cap.by_key(P.TRUTH_INIT)[-1]).run
        import zenoh

        # Lossless, as the pipeline's own keys: a busy machine must not drop the forgeries themselves.
        pubs = {k: zsession.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
                for k in (P.MEAS, P.TRUTH_POSE, P.TRUTH_INIT, P.CMD, P.PLAN_GOAL)}
        for rnd in range(3):  # while the run goes on, aimed at the step that comes next
            wait_for(lambda r=rnd: len(cap.steps(P.MEAS)) >= 30 * r, 30, "progress")
            for key, payload in forged(run, len(cap.steps(P.MEAS)) + 5):  # a step not processed yet
                pubs[key].put(payload)
    assert traj.wait(60) == 0, procs.log(traj)
    wait_for(lambda: all(STEPS in cap.steps(f"filter/state/{n}") for n in FILTERS), 30, "the filters to finish")
    assert sim.poll() is None and filt.poll() is None, procs.log(filt) + procs.log(sim)
    finals = {}
    for n in FILTERS:
        key = f"filter/state/{n}"
        last = next(p for p in reversed(cap.by_key(key)) if P.decode(key, p).step == STEPS)
        finals[n] = estimate_of(last, key)
    logs = procs.log(filt) + procs.log(sim)
    for p in (traj, sim, filt):
        procs.stop(p)
    cap.close()
    return finals, logs + procs.log(filt) + procs.log(sim)


def estimate_of(payload: bytes, key: str) -> bytes:
    """A final state without its run id and without conflicting_meas: the forgeries of an executed step are
    counted there (a count of what was dropped, not part of the estimate)."""
    st = P.decode(key, without_run(payload, key))
    stats = {k: v for k, v in (st.stats or {}).items() if k != "conflicting_meas"} or None
    return P.encode(dataclasses.replace(st, stats=stats))


def test_forged_payloads_change_nothing(procs, router, zsession):
    clean, _ = _run(procs, router, zsession, forge=False)
    dirty, logs = _run(procs, router, zsession, forge=True)
    assert dirty == clean  # bit-identical final estimates of all three filters
    # Each kind is logged (rate-limited per kind) and every forgery counted in the nodes' last lines.
    for needle in ("held sim/meas for step 1000000000000000 aside", "dropped sim/meas of run 0123456789abcdef",
                   "beyond the sensor", "dropped malformed payload on sim/truth/init",
                   "ignoring sim/truth/init of run fedcba9876543210", "dropped sim/cmd for run 0123456789abcdef",
                   "dropped sim/cmd for step 1000000000000000", "commands dropped: far-ahead 3, other-run 3"):
        assert needle in logs, f"{needle!r} not in the logs:\n{logs[-6000:]}"
    last_line = logs.split(f"processed {STEPS} steps")[-1].splitlines()[0]
    counts = {k: int(n) for k, n in re.findall(r"(duplicate|conflicting|far-ahead|implausible|other-run) (\d+)",
                                                 last_line)}
    # 3 rounds: 2 far-ahead, 1 of another run, 4 implausible for a coming step (a duplicate instead when the
    # pipeline got there first: dropped either way).
    assert counts["far-ahead"] == 6 and counts["other-run"] == 3, logs[-6000:]
    assert counts["implausible"] >= 4 and counts["implausible"] + counts.get("duplicate", 0) + \
        counts.get("conflicting", 0) >= 12, logs[-6000:]


def test_a_forged_step_costs_no_more_than_a_genuine_one():
    init = P.TruthInit(np.zeros(3), 0.05, NOISE_PROFILES["low"], Constraints(), SensorLimits(), False, 10.0, "ab")
    r = FilterRunner(init, build_filters(FilterOptions(type="ekf_slam"), init))
    r.set_landmarks(P.TruthLandmarks(np.arange(20), np.random.default_rng(0).uniform(-9, 9, (20, 2))))
    big = [P.decode(P.MEAS, p) for k, p in forged("ab", 1) if k == P.MEAS]
    t0 = time.perf_counter()
    for m in big * 20:
        assert r.add_meas(m) is not None  # every one dropped, by reason
    per = (time.perf_counter() - t0) / (20 * len(big))
    assert per < 0.01, f"{per * 1e3:.2f} ms to turn down one forged measurement"
    assert len(r.filters[0][1].estimate().ids) == 0 and r.next_step == 1


def test_bad_scenario_and_landmark_files_are_one_line_and_exit_2(tmp_path):
    import os
    import subprocess
    import sys

    bad = tmp_path / "bad.toml"
    bad.write_text("[sensor]\nrange_max = -3.0\n")
    garbage = tmp_path / "garbage.csv"
    garbage.write_bytes(np.random.default_rng(1).bytes(3000))
    nan = tmp_path / "nan.csv"
    nan.write_text("id,x,y\n0,1.0,2.0\n1,nan,0\n")
    cases = ((["sim", "--scenario", str(bad)], "range_max"), (["sim", "--landmarks", str(garbage)], "landmark"),
             (["sim", "--landmarks", str(nan)], "not finite"),
             (["demo", "--headless", "--scenario", str(bad)], "range_max"))
    for argv, needle in cases:
        r = subprocess.run([sys.executable, "-m", "lmsim_zenoh", *argv], capture_output=True, text=True, timeout=60,
                           cwd=tmp_path, env={**os.environ})
        lines = [ln for ln in r.stderr.splitlines() if ln.strip() and "INFO" not in ln]
        assert r.returncode == 2 and len(lines) == 1 and needle in lines[0], (argv, r.stderr)
        assert "Traceback" not in r.stderr


def test_a_newest_only_ring_decodes_the_newest_valid_sample_of_each_key(router):
    """The ring a --fast tour reads the followed filters' progress from (Port.newest): a drain hands over
    only the newest valid state of each key; a malformed newest one is counted and the one before it taken."""
    from test_viewer import state

    from lmsim_zenoh.runtime.bus import Bus, BusConfig

    with Bus(BusConfig(connect=(router,), mode="client"), "reader") as reader, \
            Bus(BusConfig(connect=(router,), mode="client"), "writer") as writer:
        ring = reader.subscribe_ring("filter/state/*", 1024, newest=True)
        a, b, end = (writer.publisher(f"filter/state/{n}") for n in ("a", "b", "end"))
        raw = writer.session.declare_publisher(writer.key("filter/state/a"))
        assert a.wait_matched(10.0)
        for s in range(1, 6):
            a.put(state("a", s))
            if s <= 3:
                b.put(state("b", s))
        raw.put(msgpack.packb({"v": 1, "step": 99}))  # the newest on "a": malformed
        end.put(state("end", 1))  # the same session and link: after everything above
        seen: list[list[tuple[str, int]]] = []
        wait_for(lambda: (seen.append([(k, m.step) for k, m in ring.drain()]) or
                          any(k == "filter/state/end" for k, _ in seen[-1])), 20, "the last sample")
    assert all(len({k for k, _ in d}) == len(d) for d in seen)  # at most one message per key and drain
    last = {k: s for d in seen for k, s in d}
    assert last == {"filter/state/a": 5, "filter/state/b": 3, "filter/state/end": 1}
    assert reader.stats.decode_errors["filter/state/a"] == 1


def test_a_flood_of_distinct_forged_keys_keeps_the_counts_and_the_log_bounded(caplog):
    """Each distinct key is counted one by one up to MAX_COUNTED_KEYS; a flood past that shares its family's
    count (and its rate-limited warning), so neither the stats nor the log grow with the attacker's keys."""
    from types import SimpleNamespace

    from lmsim_zenoh.runtime.bus import MAX_COUNTED_KEYS, Bus, BusStats
    from lmsim_zenoh.runtime.node import RateLimitedLog

    log = logging.getLogger("test.flood")
    bus = SimpleNamespace(stats=BusStats(), _errlog=RateLimitedLog(log), log=log)
    decode = Bus.decode.__get__(bus)
    bus.counted_key = Bus.counted_key.__get__(bus)
    with caplog.at_level(logging.WARNING, logger="test.flood"):
        for i in range(3000):
            assert decode(f"filter/state/forged{i}", b"\xc1") is None
            assert decode(f"junk/key{i}", b"\xc1") is None
    assert len(bus.stats.received) <= MAX_COUNTED_KEYS + 2 and len(bus.stats.decode_errors) <= MAX_COUNTED_KEYS + 2
    assert sum(bus.stats.decode_errors.values()) == 6000
    assert bus.stats.decode_errors["filter/state/*"] > 2900 and bus.stats.decode_errors["(other keys)"] > 2900
    assert len(caplog.records) <= MAX_COUNTED_KEYS + 2
