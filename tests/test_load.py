"""A busy machine: runs with CPU-bound hog processes (tests/load.py) end as an unloaded run does, bit for
bit, with every step; a recorder paused for 10 s mid-run (SIGSTOP, SIGCONT) ends with every step."""

from __future__ import annotations

import os
import re
import signal
import threading

import pytest
from conftest import wait_for
from load import hogs
from test_faults import Demo, StepWatch

from lmsim_zenoh.tools.mcap_io import read_messages
from lmsim_zenoh.wire import protocol as P

STEPS = 3000


@pytest.fixture(scope="module")
def unloaded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("unloaded")
    d = Demo(tmp, "unloaded", "--steps", str(STEPS), "--seed", "3")
    assert d.wait() == 0, d.text()[-3000:]
    return d.out


def test_hogs_are_bounded_and_stopped_by_pid():
    with hogs(2, lifetime=60) as pids:
        assert len(pids) == 2
        for pid in pids:
            os.kill(pid, 0)  # running
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    with pytest.raises(ValueError):
        with hogs(100):
            pass


def test_a_headless_demo_under_4_hogs_is_bit_identical_to_an_unloaded_one(tmp_path, unloaded):
    with hogs(4, lifetime=600):
        d = Demo(tmp_path, "loaded", "--steps", str(STEPS), "--seed", "3")
        try:
            assert d.wait(600) == 0, d.text()[-3000:]
        finally:
            d.kill()
    for name in ("truth", "ekf_slam", "naive"):
        a, b = (unloaded / f"{name}.tum").read_bytes(), (d.out / f"{name}.tum").read_bytes()
        assert len(a.splitlines()) == STEPS and a == b, name
    for name, f in d.summary()["filters"].items():
        assert f["missing_steps"] == 0 and f["steps"] == STEPS, (name, f)


def test_a_recorder_paused_for_10_s_mid_run_ends_with_every_step(tmp_path, procs, router, zsession):
    """``lmsim record`` gets SIGSTOP at step 100 of a real-time run and SIGCONT 10 s later (its links are
    closed meanwhile: the sim goes on); it fetches what it missed from the histories and ends with every
    step of sim/meas, sim/truth/pose and both filters' states."""
    steps = 600  # 30 s of real time (dt 0.05 s): the pause is mid-run
    keys = ("sim/meas", "sim/truth/pose", "filter/state/ekf_slam", "filter/state/naive")
    out = tmp_path / "run.mcap"
    procs.start("sim", "--connect", router, "--seed", "4")
    procs.start("filter", "--connect", router, "--type", "ekf_slam,naive")
    rec = procs.start("record", str(out), *keys, "--connect", router)
    wait_for(lambda: "recording" in procs.log(rec), 30, "the recorder to start")
    w = StepWatch(router, "sim/meas", 100, lambda: os.kill(rec.pid, signal.SIGSTOP))
    try:
        traj = procs.start("trajectory", "--connect", router, "--steps", str(steps), "--seed", "4")
        wait_for(w.fired.is_set, 60, "step 100")
        threading.Event().wait(10)  # the pause itself (what this test is about), not a wait for an event
        os.kill(rec.pid, signal.SIGCONT)
    finally:
        w.close()
    assert traj.wait(120) == 0, procs.log(traj)
    def recorded() -> dict[str, int]:  # the recorder's last status line: messages per key
        lines = [ln for ln in procs.log(rec).splitlines() if " messages: " in ln]
        return {k: int(n) for k, n in re.findall(r"([\w/]+) (\d+)", lines[-1].split(" messages: ")[1])} \
            if lines else {}

    try:
        wait_for(lambda: all(recorded().get(k, 0) >= steps for k in keys), 60, "the recorder to have every step")
    except TimeoutError:
        pytest.fail(f"the recorder lacks steps: {recorded()}\n--- record:\n{procs.log(rec)[-4000:]}")
    assert "caught up: every step of the per-step keys" in procs.log(rec)  # it was behind, and caught up
    assert procs.stop(rec, timeout=30) == 0, procs.log(rec)
    got: dict[str, set[int]] = {}
    for m in read_messages(out):
        if m.key in keys:
            got.setdefault(m.key, set()).add(P.decode(m.key, m.payload).step)
    assert sorted(got) == sorted(keys)
    for key, seen in got.items():
        assert set(range(1, steps + 1)) <= seen, (key, len(set(range(1, steps + 1)) - seen))
