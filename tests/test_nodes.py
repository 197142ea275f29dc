"""Nodes as separate processes over a real Zenoh router: contract, late joiners, bad input."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import threading
import time

import jsonschema
import msgpack
import numpy as np
import pytest
from conftest import ROOT, schema_for, wait_for

from lmsim_zenoh.wire import protocol as P


class Capture:
    """Records every payload under ``**`` (and the latched keys' history) on a raw session."""

    def __init__(self, session, keys: str = "**") -> None:
        import zenoh.ext as zx

        self.lock = threading.Lock()
        self.samples: list[tuple[str, bytes]] = []
        self._subs = [session.declare_subscriber(keys, self._cb)]
        for k in (P.TRUTH_INIT, P.TRUTH_LANDMARKS, P.GRID):
            self._subs.append(zx.declare_advanced_subscriber(
                session, k, self._cb, history=zx.HistoryConfig(detect_late_publishers=True, max_samples=1)))

    def _cb(self, sample) -> None:
        with self.lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))

    def by_key(self, key: str) -> list[bytes]:
        with self.lock:
            return [p for k, p in self.samples if k == key]

    def steps(self, key: str) -> list[int]:
        out = []
        for p in self.by_key(key):
            try:
                out.append(P.decode(key.split("/", 1)[1] if key.startswith(("a/", "b/")) else key, p).step)
            except P.DecodeError:  # the garbage a test published itself
                pass
        return out

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def _garbage() -> list[bytes]:
    rng = np.random.default_rng(0)
    return [rng.bytes(64), b"", msgpack.packb([1, 2]), msgpack.packb({"v": 1, "fwd": "fast", "ang": None}),
            msgpack.packb({"v": 1, "step": 3, "t": 0.1, "cmd": [float("nan"), 0.0], "ids": [1], "ranges": [1.0],
                           "bearings": [0.0]}),
            msgpack.packb({"v": 1, "ids": list(range(200_000)), "xy": [[0.0, 0.0]] * 10}),
            msgpack.packb({"v": 1, "pose": [0, 0, "x"], "dt": -1}),
            msgpack.packb({"v": 1, "step": 2, "t": 0.1, "pose": [float("inf"), 0, 0]}),
            msgpack.packb({"v": 7}), rng.bytes(5000)]


def test_every_emitted_payload_validates_and_late_filter_gets_latched_keys(procs, router, zsession):
    cap = Capture(zsession)
    sim = procs.start("sim", "--connect", router, "--seed", "3", "--node-name", "sim")
    # The filter joins once the simulator has published init and the map: it must still get them.
    wait_for(lambda: cap.by_key(P.TRUTH_INIT) and cap.by_key(P.TRUTH_LANDMARKS), 15, "the sim's latched keys")
    filt = procs.start("filter", "--connect", router, "--type", "ekf_slam,naive,ekf_loc")
    wait_for(lambda: len(cap.by_key("filter/state/ekf_loc")) >= 1, 15, "filters to initialise from latched keys")
    traj = procs.start("trajectory", "--connect", router, "--steps", "150", "--fast", "--seed", "3")
    assert traj.wait(30) == 0, procs.log(traj)
    wait_for(lambda: all(150 in cap.steps(f"filter/state/{n}") for n in ("ekf_slam", "naive", "ekf_loc")), 15,
             "filters to reach step 150")
    for name in ("ekf_slam", "naive", "ekf_loc"):
        assert cap.steps(f"filter/state/{name}") == list(range(0, 151)), name
    assert cap.steps(P.MEAS) == list(range(1, 151))
    seen = set()
    with cap.lock:
        samples = list(cap.samples)
    for key, payload in samples:
        seen.add(key if not key.startswith("filter/state/") else "filter/state/*")
        jsonschema.validate(P.to_json_compatible(msgpack.unpackb(payload, raw=False)), schema_for(key))
    assert {P.CMD, P.MEAS, P.TRUTH_POSE, P.TRUTH_INIT, P.TRUTH_LANDMARKS, "filter/state/*"} <= seen
    # The ekf_loc state after 150 steps on the true map is accurate.
    truth = P.decode(P.TRUTH_POSE, cap.by_key(P.TRUTH_POSE)[-1]).pose
    est = P.decode("filter/state/ekf_loc", cap.by_key("filter/state/ekf_loc")[-1]).pose
    assert np.hypot(*(truth[:2] - est[:2])) < 0.2
    for p in (sim, filt):
        assert p.poll() is None
        assert procs.stop(p) == 0
    cap.close()


def _run_pipeline(procs, router, zsession, garbage: bool) -> tuple[bytes, str]:
    cap = Capture(zsession, "filter/state/**")
    sim = procs.start("sim", "--connect", router, "--seed", "4", "--node-name", "sim")
    filt = procs.start("filter", "--connect", router, "--type", "ekf_slam,ekf_map")
    wait_for(lambda: len(cap.by_key("filter/state/ekf_map")) >= 1, 15, "filter start")
    if garbage:
        pubs = {k: zsession.declare_publisher(k) for k in
                (P.CMD, P.MEAS, P.TRUTH_POSE, P.TRUTH_INIT, P.TRUTH_LANDMARKS, P.GRID, "filter/state/ekf_slam")}
        for payload in _garbage():
            for pub in pubs.values():
                pub.put(payload)
        # The garbage is dropped before the run starts (not read as commands or measurements of its steps).
        wait_for(lambda: all(f"dropped malformed payload on {k}" in procs.log(filt) + procs.log(sim) for k in
                             (P.CMD, P.MEAS, P.TRUTH_INIT, P.TRUTH_LANDMARKS, P.TRUTH_POSE)), 15, "garbage dropped")
    traj = procs.start("trajectory", "--connect", router, "--steps", "120", "--fast", "--seed", "4")
    assert traj.wait(30) == 0, procs.log(traj)
    wait_for(lambda: 120 in cap.steps("filter/state/ekf_slam") and 120 in cap.steps("filter/state/ekf_map"), 15,
             "filter to finish")
    assert sim.poll() is None and filt.poll() is None
    final = [p for p in cap.by_key("filter/state/ekf_slam") if p not in _garbage()
             and P.decode("filter/state/ekf_slam", p).step == 120]
    procs.stop(traj)
    for p in (sim, filt):
        assert procs.stop(p) == 0
    cap.close()
    return without_run(final[-1]), procs.log(filt) + procs.log(sim)


def without_run(payload: bytes, key: str = "filter/state/ekf_slam") -> bytes:
    """The payload with its run id taken out (a random id per sim start): what must be bit-identical."""
    return P.encode(dataclasses.replace(P.decode(key, payload), run=None))


def test_malformed_payloads_leave_nodes_running_with_state_intact(procs, router, zsession):
    clean, _ = _run_pipeline(procs, router, zsession, garbage=False)
    dirty, logs = _run_pipeline(procs, router, zsession, garbage=True)
    assert dirty == clean  # bit-identical final estimate: nothing of the garbage reached the state
    for key in (P.CMD, P.MEAS, P.TRUTH_INIT, P.TRUTH_LANDMARKS, P.TRUTH_POSE):
        assert f"dropped malformed payload on {key}" in logs, key


def test_nodes_and_echo(procs, router):
    sim = procs.start("sim", "--connect", router, "--node-name", "mysim")
    env = {**os.environ}
    run = lambda *a: subprocess.run([sys.executable, "-m", "lmsim_zenoh", *a], capture_output=True, text=True,  # noqa: E731
                                    timeout=30, env=env, cwd=ROOT)
    wait_for(lambda: "mysim" in run("nodes", "--connect", router).stdout, 20, "lmsim nodes to list the sim")
    out = run("echo", "sim/truth/landmarks", "-n", "1", "--connect", router)
    assert out.returncode == 0, out.stderr
    import json

    line = json.loads(out.stdout.splitlines()[0])
    assert line["key"] == "sim/truth/landmarks" and len(line["ids"]) == 20
    procs.stop(sim)
    wait_for(lambda: "mysim" not in run("nodes", "--connect", router).stdout, 20, "the sim to leave")


def test_namespaces_isolate_simulations(procs, router, zsession):
    cap = Capture(zsession, "**/filter/state/**")
    for ns in ("a", "b"):
        procs.start("sim", "--connect", router, "--namespace", ns, "--seed", "1" if ns == "a" else "2")
        procs.start("filter", "--connect", router, "--namespace", ns)
    wait_for(lambda: cap.by_key("a/filter/state/ekf_slam") and cap.by_key("b/filter/state/ekf_slam"), 15, "filters")
    ta = procs.start("trajectory", "--connect", router, "--namespace", "a", "--steps", "50", "--fast")
    assert ta.wait(30) == 0
    wait_for(lambda: 50 in cap.steps("a/filter/state/ekf_slam"), 10, "filter a")
    time.sleep(0.3)
    assert cap.steps("b/filter/state/ekf_slam") == [0]  # b never saw a's commands
    cap.close()


@pytest.mark.parametrize("argv,needle", [
    (["sim", "--seed", "abc"], "invalid int"),
    (["sim", "--scenario", "nope.toml"], "file not found"),
    (["filter", "--type", "bogus"], "unknown filter type"),
    (["demo", "--config", "missing.toml"], "file not found"),
    (["sim", "--connect", "localhost:7447"], "bad endpoint"),
    (["trajectory", "--steps", "-1"], "--steps"),
    (["echo", "sim/**/*$x"], "bad key"),
    (["frobnicate"], "invalid choice"),
])
def test_user_mistakes_give_one_line_and_exit_2(argv, needle):
    r = subprocess.run([sys.executable, "-m", "lmsim_zenoh", *argv], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_closed_loop_payloads_validate_grid_path_goal_hidden_ids(procs, router, zsession):
    """Planner, grid, goals, hidden ids and the mapping filter: every payload matches its schema."""
    cap = Capture(zsession)
    common = ["--connect", router]
    procs.start("sim", *common, "--scenario", "scenarios/building.toml", "--hide-ids", "--seed", "2")
    procs.start("filter", *common, "--type", "ekf_slam,ekf_map")
    # 200 real-time commands (20 s): room for `lmsim goal` to reach the planner mid-run on a loaded machine.
    planner = procs.start("planner", *common, "--plan-mode", "goal", "--filter", "ekf_slam", "--steps", "200")
    # The planner's first command: its subscriptions are in place (this test's capture of every key matches
    # plan/goal too, so `lmsim goal` would not wait for the planner).
    wait_for(lambda: cap.by_key(P.GRID) and cap.by_key("filter/state/ekf_map") and cap.by_key(P.CMD), 20,
             "sim, filters and planner")
    r = subprocess.run([sys.executable, "-m", "lmsim_zenoh", "goal", "3", "-7", *common], capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == 0, r.stderr + procs.log(planner)
    assert planner.wait(60) == 0, procs.log(planner)
    wait_for(lambda: 200 in cap.steps("filter/state/ekf_slam"), 15, "filters to reach step 200")
    with cap.lock:
        samples = list(cap.samples)
    seen = set()
    for key, payload in samples:
        seen.add(key)
        jsonschema.validate(P.to_json_compatible(msgpack.unpackb(payload, raw=False)), schema_for(key))
    assert {P.GRID, P.PLAN_GOAL, P.PLAN_PATH, P.CMD, "filter/state/ekf_map", "filter/state/ekf_slam"} <= seen
    last = P.decode("filter/state/ekf_slam", cap.by_key("filter/state/ekf_slam")[-1])
    assert last.id_source == "filter" and len(last.ids) > 0
    meas = P.decode(P.MEAS, cap.by_key(P.MEAS)[-1])
    assert np.all(meas.ids == -1)
    cap.close()


def test_zenoh_config_file_and_sigint(procs, router, tmp_path):
    conf = tmp_path / "zenoh.json5"
    conf.write_text(f'{{ mode: "client", connect: {{ endpoints: ["{router}"] }} }}\n')
    sim = procs.start("sim", "--zenoh-config", str(conf), "--node-name", "cfgsim")
    run = lambda *a: subprocess.run([sys.executable, "-m", "lmsim_zenoh", *a], capture_output=True, text=True,  # noqa: E731
                                    timeout=30)
    wait_for(lambda: "cfgsim" in run("nodes", "--connect", router).stdout, 20, "the sim via its config file")
    import signal

    os.killpg(sim.pid, signal.SIGINT)  # Ctrl-C: the session closes and the node exits 0
    assert sim.wait(10) == 0
    wait_for(lambda: "cfgsim" not in run("nodes", "--connect", router).stdout, 20, "the sim to leave")


def test_a_reader_that_leaves_early_gets_no_traceback(tmp_path):
    """``lmsim configs | head -1``: the pipe closes under the command; it stops without a traceback. (``true``
    reads nothing and is gone long before the command writes its first line.)"""
    r = subprocess.run(f"{sys.executable} -m lmsim_zenoh configs | true", shell=True, capture_output=True,
                       text=True, timeout=60, cwd=tmp_path)
    assert r.stderr == "", r.stderr
