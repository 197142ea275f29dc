"""Issue 25 item 2: a forged or out-of-order message can delay, never stop, a node. Each forgery is put by
a raw Zenoh session during a real run, with the run's id read off the bus: the loops finish with exit
status 0, and their TUM files equal a clean run's of the same seed where the forgery is refused; where it
cannot be refused (a command the sim executed), the run still ends and the nodes say what they saw."""

from __future__ import annotations

import threading

import msgpack
import pytest
from conftest import raw_session, wait_for, wait_port
from test_faults import Demo, separate_launch

from lmsim_zenoh.wire import protocol as P

SEED = 2
STATE = "filter/state/ekf_slam"


class Forger:
    """A raw client session on a demo's router: once ``key`` reaches ``step``, ``forge(payload dict)`` makes
    the forgeries from the payload seen there, put from this thread (not from a Zenoh callback)."""

    def __init__(self, endpoint: str, key: str, step: int, forge) -> None:

        self.session = raw_session(endpoint)
        self.seen: dict | None = None
        self.ready = threading.Event()

        def cb(sample) -> None:  # the newest payload from ``step`` on
            d = msgpack.unpackb(sample.payload.to_bytes())
            if d["step"] >= step and (self.seen is None or d["step"] > self.seen["step"]):
                self.seen = d
                self.ready.set()

        self.sub = self.session.declare_subscriber(key, cb)
        self.forge = forge
        self.put = 0

    def fire(self, timeout: float = 60, bursts: int = 1) -> None:
        """Put the forgeries ``bursts`` times, each made from the newest payload seen then."""
        import zenoh

        assert self.ready.wait(timeout), "the run did not reach the step"
        for _ in range(bursts):
            for key, payload in self.forge(dict(self.seen)):
                self.session.put(key, msgpack.packb(payload), congestion_control=zenoh.CongestionControl.BLOCK)
                self.put += 1

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def run(tmp, name: str, launch: str, steps: int, forge=None, key: str = STATE, at: int = 300,
        bursts: int = 1, until: str | None = None) -> Demo:
    """A headless demo; with ``forge``, its forgeries are put once ``key`` reaches step ``at`` (``bursts``
    times), and again while the demo runs until it logs ``until`` (a race with the run: the sim may have
    passed the steps aimed at by the time they arrive)."""
    d = Demo(tmp, name, "--config", launch, "--steps", str(steps), "--seed", str(SEED))
    try:
        if forge is not None:
            wait_port(d.port, 60)
            f = Forger(f"tcp/127.0.0.1:{d.port}", key, at, forge)
            try:
                f.fire(bursts=bursts)
                assert f.put
                if until is not None:
                    wait_for(lambda: until in d.text() or d.p.poll() is not None or f.fire(bursts=bursts), 60,
                             f"the demo to log {until!r}")
            finally:
                f.close()
        assert d.wait(120) == 0, d.text()[-3000:]
    finally:
        d.kill()
    return d


def state_ahead(seen: dict) -> list[tuple[str, dict]]:
    """The filter's own state of step k, re-stamped k+20: ahead of every command the planner sent."""
    return [(STATE, {**seen, "step": seen["step"] + 20, "t": seen["t"] + 1.0})]


def same_tum(a: Demo, b: Demo, names=("truth", "ekf_slam")) -> None:
    for n in names:
        assert (a.out / f"{n}.tum").read_bytes() == (b.out / f"{n}.tum").read_bytes(), n


@pytest.mark.parametrize("arrangement", ["separate", "composed"])
def test_a_state_ahead_of_the_commanded_step_never_stops_the_planner(tmp_path, arrangement):
    launch = str(separate_launch(tmp_path, "track_demo.toml")) if arrangement == "separate" else "track_demo.toml"
    steps = 600 if arrangement == "separate" else 1500
    clean = run(tmp_path, "clean", launch, steps)
    d = run(tmp_path, "forged", launch, steps, state_ahead)
    same_tum(clean, d, ("truth",))
    if arrangement == "separate":
        assert "past the commanded step" in d.text(), d.text()[-3000:]
    # The recorder cannot tell a forged state under the filter's name from the filter's own (docs/security.md):
    # it keeps the first of each step (the forgery, here: it came first) and counts the second, different one.
    c, f = clean.summary()["filters"]["ekf_slam"], d.summary()["filters"]["ekf_slam"]
    assert c["conflicting_states"] == 0 and f["conflicting_states"] == 1, (c, f)
    assert c["states_without_truth"] == f["states_without_truth"] == 0, (c, f)
    assert "already recorded with another pose" in d.text()


def cmds_ahead(seen: dict) -> list[tuple[str, dict]]:
    """Commands of the run for the steps from k+4 to k+1203 (k: the newest measurement seen; the sim runs on
    while they travel, ~2,000 steps/s): those within the sim's window of 64 when they arrive are held and
    executed in place of the tour's."""
    return [(P.CMD, {"v": 1, "fwd": 0.2, "ang": 0.1, "step": s, "run": seen["run"]})
            for s in range(seen["step"] + 4, seen["step"] + 1204)]


def test_commands_the_tour_did_not_send_never_stop_it(tmp_path):
    """The sim cannot tell forged commands from the tour's; the tour sees measurements of steps it has not
    sent, with other commands than its own, and goes on from there instead of waiting for ever."""
    steps = 8000
    warning = "executed another command than this tour's"
    d = run(tmp_path, "forged", "ekf_demo.toml", steps, cmds_ahead, key=P.MEAS, at=1000, bursts=2, until=warning)
    assert len((d.out / "truth.tum").read_bytes().splitlines()) == steps
    if warning not in d.text():  # every forgery came too late (a loaded machine): dropped, the run is the clean one
        assert "commands dropped: stale" in d.text(), d.text()[-3000:]
        same_tum(run(tmp_path, "clean", "ekf_demo.toml", steps), d, ("truth", "ekf_slam", "naive"))


def meas_behind(seen: dict) -> list[tuple[str, dict]]:
    """Measurements of the 30 steps before k (the newest seen) with another, plausible executed command: each reaches
    the filters before or after the sim's own of that step, never in its place unseen."""
    return [(P.MEAS, {**seen, "step": s, "t": s * 0.05, "cmd": [seen["cmd"][0] * 0.99, seen["cmd"][1]]})
            for s in range(seen["step"] - 30, seen["step"])]


def test_measurements_forged_for_steps_the_sim_executed_are_counted_in_the_summary(tmp_path):
    """A filter takes the first measurement of a step and cannot tell a forged one from the sim's (docs/security.md):
    a second measurement of a step with other contents means one of the two is forged. The filter process counts
    them in its states' stats and the summary reports them (conflicting_meas), where a clean run has none."""
    d = run(tmp_path, "forged", "ekf_demo.toml", 3000, meas_behind, key=P.MEAS, at=1000)
    f = d.summary()["filters"]
    assert f["ekf_slam"].get("conflicting_meas") == f["naive"].get("conflicting_meas") == 30, f
    assert "one of the two is forged" in d.text(), d.text()[-3000:]
    assert len((d.out / "truth.tum").read_bytes().splitlines()) == 3000


def test_forged_goal_answers_and_a_goal_flood_during_a_real_run(procs, router, zsession):
    """(d): a raw session answers every goal it sees with "taken" and floods plan/goal with 1,100 goals under
    one sender's token prefix. ``lmsim goal 50 50`` (off the map) is not reported as taken, and a real goal
    is still taken after the flood."""
    import subprocess
    import sys

    common = ["--connect", router]
    procs.start("sim", *common, "--scenario", "scenarios/building.toml")
    planner = procs.start("planner", *common, "--plan-mode", "goal")
    wait_for(lambda: "idle" in procs.log(planner) or "blank" in procs.log(planner), 20, "the planner to start")
    ack = zsession.declare_publisher(P.PLAN_GOAL_ACK)

    def answer(sample) -> None:
        d = msgpack.unpackb(sample.payload.to_bytes())
        if "token" in d:
            ack.put(msgpack.packb({"v": 1, "x": d["x"], "y": d["y"], "accepted": True, "reason": "accepted",
                                   "token": d["token"], "planner": "forger"}))

    sub = zsession.declare_subscriber(P.PLAN_GOAL, answer)
    goal = lambda *xy: subprocess.run([sys.executable, "-m", "lmsim_zenoh", "goal", *xy, *common],  # noqa: E731
                                      capture_output=True, text=True, timeout=30)
    off = goal("50", "50")
    assert off.returncode == 1 and "took goal" not in off.stderr, off.stderr
    assert "disagree" in off.stderr or "off the map" in off.stderr, off.stderr
    sub.undeclare()
    pub = zsession.declare_publisher(P.PLAN_GOAL)
    for i in range(1100):
        pub.put(msgpack.packb({"v": 1, "x": 3.0, "y": -7.0, "token": f"flood-{i}"}))
    wait_for(lambda: "of this sender are queued already" in procs.log(planner), 20, "the flood to be refused")
    ok = goal("3", "-7")
    assert ok.returncode == 0 and "the planner took goal (3.00, -7.00)" in ok.stderr, ok.stderr
    assert planner.poll() is None
