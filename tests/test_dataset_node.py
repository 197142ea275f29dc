"""``lmsim dataset``: a recorded robot on the bus as the sim would publish it (filters take it unchanged, the
history serves a late filter), ``lmsim demo --dataset`` through the bus and the in-process engine bit for bit,
kill -9 mid-run, the noise calibration, and Dataset 6 when it is present."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
from pathlib import Path

import msgpack
import numpy as np
import pytest
from conftest import DATASET6, raw_session, wait_for
from mrclam_files import write_dataset
from test_faults import kill_at

from lmsim_zenoh.core.calibration import calibrate
from lmsim_zenoh.core.mrclam import MrclamRun, load_mrclam
from lmsim_zenoh.launch.headless import plan_run, run_inproc
from lmsim_zenoh.launch.launchfile import RunRequest
from lmsim_zenoh.nodes.dataset import DatasetOptions, limits_of
from lmsim_zenoh.sweeps.engines import execute
from lmsim_zenoh.sweeps.sweep import RunSpec, load_sweep
from lmsim_zenoh.wire import protocol as P
from lmsim_zenoh.wire.plausibility import meas_problem


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("mrclam") / "ds", duration=50.0)  # about 2,450 steps


@pytest.fixture(scope="module")
def long_dataset(tmp_path_factory) -> Path:
    """About 9,800 steps: a node killed at step 1,200 is killed mid-run even when the kill lands late (a loaded
    machine runs the test's callback a second or more after the step; the 2,450 steps are 0.6 s of a run)."""
    return write_dataset(tmp_path_factory.mktemp("mrclam") / "long", duration=200.0)


def _lmsim(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "lmsim_zenoh", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=120)


def test_node_on_the_bus_feeds_a_filter_and_its_history_a_late_one(procs, router, dataset):
    """A filter receives every step; a second filter started after the last step gets them all from the history."""
    n = load_mrclam(dataset, 1).steps
    session = raw_session(router)
    seen: dict[str, int] = {}
    lock = threading.Lock()

    def on_state(sample) -> None:
        d = msgpack.unpackb(sample.payload.to_bytes())
        if d["step"] == n:
            with lock:
                seen[d["filter"]] = seen.get(d["filter"], 0) + 1

    sub = session.declare_subscriber("filter/state/*", on_state)
    try:
        procs.start("filter", "--type", "ekf_loc,naive", "--connect", router, name="filter1")
        ds = procs.start("dataset", "mrclam", str(dataset), "--robot", "1", "--fast", "--follow", "naive",
                         "--connect", router, name="dataset")
        wait_for(lambda: seen.get("ekf_loc", 0) >= 1, 90, "the first filter's last step")
        log = next(lg for p, lg in procs.procs if p is ds)
        wait_for(lambda: "published all" in log.read_text(), 30, "the dataset's end")
        procs.start("filter", "--type", "naive", "--connect", router, name="filter2")  # after the last step
        wait_for(lambda: seen.get("naive", 0) >= 2, 90, "the late filter's last step, from the history")
    finally:
        sub.undeclare()
        session.close()
    text = log.read_text()
    assert f"{n} steps of 0.02 s" in text and "noise calibrate" in text


def test_demo_through_the_bus_and_inproc_write_the_same_files(dataset):
    spec = RunSpec("ds-r1", "ekf_demo.toml", None, None, 0, None, dataset=f"mrclam:{dataset}", robot=1)
    bus = execute(spec, "bus")
    assert bus.ok, f"{bus.error}\n{bus.log_tail}"
    local = execute(spec, "inproc")
    assert local.ok, local.error
    n = load_mrclam(dataset, 1).steps
    tums = sorted(k for k in bus.files if k.endswith(".tum"))
    assert tums == ["ekf_slam.tum", "naive.tum", "truth.tum"] == sorted(k for k in local.files if k.endswith(".tum"))
    for name in tums:
        assert len(bus.files[name].splitlines()) == n, name
        assert bus.files[name] == local.files[name], name
    s = json.loads(local.files["summary.json"])
    assert s["source"]["robot"] == 1 and s["source"]["noise"] == "calibrate" and s["source"]["misread_barcodes"] == 1
    assert set(s["noise"]) == {"sigma_fwd", "sigma_ang", "sigma_range", "sigma_bearing"}
    assert 0.03 < s["noise"]["sigma_range"] < 0.08  # the files' range noise is 0.05 m
    assert s["filters"]["ekf_slam"]["ate_rmse"] < s["filters"]["naive"]["ate_rmse"]
    # the truth file is the Vicon path at the step ends
    truth = np.loadtxt(bus.files["truth.tum"].decode().splitlines())
    assert truth[:, 1:3] == pytest.approx(load_mrclam(dataset, 1).truth[:, :2], abs=1e-6)


@pytest.mark.parametrize("node,key", [("filters", "filter/state/ekf_slam"), ("dataset", "sim/truth/pose")])
def test_kill_9_mid_run_ends_bit_identical(tmp_path, long_dataset, node, key):
    """The dataset node keeps the sim's history (a filter restarted mid-run catches up) and journal (a dataset node
    restarted mid-run publishes its steps again and goes on): the same files as an uninterrupted run."""
    dataset = long_dataset
    args = ("--dataset", f"mrclam:{dataset}", "--robot", "2")
    clean = execute(RunSpec("clean", "ekf_demo.toml", None, None, 0, None, dataset=f"mrclam:{dataset}", robot=2),
                    "inproc")
    assert clean.ok, clean.error
    d = kill_at(tmp_path, f"kill-{node}", node, key, 1200, "started dataset", *args)
    assert f"{node} failed (exit -9); restart 1/" in d.text(), d.text()[-3000:]
    for name in ("truth.tum", "ekf_slam.tum", "naive.tum"):
        assert (d.out / name).read_bytes() == clean.files[name], name
    s = d.summary()
    assert s["nodes"][node]["restarts"] == 1
    assert not s["filters"]["ekf_slam"]["lost"] and s["filters"]["ekf_slam"]["missing_steps"] == 0
    if node == "dataset":
        assert "resuming run" in d.text()


def test_a_launch_file_names_the_dataset(tmp_path, dataset):
    launch = tmp_path / "recorded.toml"
    launch.write_text(f'[[node]]\nname = "robot"\ncommand = "dataset"\nargs = ["mrclam", "{dataset}", "--robot", "2", '
                      '"--noise", "high", "--sigma-range", "0.2"]\n'
                      '[[node]]\nname = "filters"\ncommand = "filter"\nargs = ["--type", "ekf_loc"]\n')
    plan = plan_run(RunRequest(str(launch), headless=True, steps=300), tmp_path / "out")
    s = run_inproc(plan, png=False)
    assert s["steps"] == 300 and s["source"]["robot"] == 2 and s["source"]["noise"] == "high"
    assert s["source"]["sigmas_given"] == "sigma_range"
    assert s["noise"]["sigma_range"] == 0.2 and s["noise"]["sigma_fwd"] == 0.03  # explicit sigma over the profile


def test_sweep_axes_and_user_mistakes(tmp_path, dataset):
    sweep = load_sweep("sweeps/mrclam.toml", f"mrclam:{dataset}")
    assert [(r.dataset, r.robot, r.steps, r.noise) for r in sweep.runs] == \
        [(f"mrclam:{dataset}", k, None, "calibrate") for k in range(1, 6)]
    assert len({r.run_id for r in sweep.runs}) == 5
    for args, needle in [(("dataset", "mrclam", str(tmp_path / "none")), "not a directory"),
                         (("dataset", "mrclam", str(dataset), "--robot", "7"), "not a robot subject"),
                         (("demo", "--headless", "--robot", "2"), "--robot needs a dataset"),
                         (("demo", "--headless", "--noise", "calibrate"), "--noise calibrate needs a dataset"),
                         (("demo", "--headless", "--dataset", str(dataset)), "expected KIND:DIR"),
                         (("batch", "sweeps/mrclam.toml"), "robot needs a dataset")]:
        r = _lmsim(*args, cwd=tmp_path)
        assert r.returncode == 2, (args, r.stderr)
        assert needle in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)


def _synthetic_run(rng: np.random.Generator, n: int, sd: tuple[float, ...], outliers: float) -> MrclamRun:
    """A run whose truth integrates the commands with per-step noise of known sigmas, and whose sightings have
    known range/bearing noise plus a fraction of gross outliers."""
    dt = 0.02
    cmd = np.column_stack([rng.uniform(0.05, 0.1, n), rng.uniform(-0.4, 0.4, n)])
    cmd[rng.random(n) < 0.05] = 0.0  # stops: no noise there, as the model says
    truth = np.zeros((n, 3))
    pose = np.array([0.0, 0.0, 0.3])
    lm_xy = np.array([[3.0, 1.0], [-2.0, 4.0], [0.5, -3.0]])
    sightings = []
    for k in range(n):
        if cmd[k].any():
            d = cmd[k, 0] * dt + rng.normal(0, sd[0])
            a = cmd[k, 1] * dt + rng.normal(0, sd[1])
            pose = np.array([pose[0] + d * math.cos(pose[2]), pose[1] + d * math.sin(pose[2]), pose[2] + a])
        truth[k] = pose
        j = k % 3
        dx, dy = lm_xy[j] - pose[:2]
        r = math.hypot(dx, dy) + rng.normal(0, sd[2])
        b = math.atan2(dy, dx) - pose[2] + rng.normal(0, sd[3])
        if rng.random() < outliers:
            r += rng.uniform(1, 3)
        sightings.append(np.array([[6.0 + j, r, b]]))
    return MrclamRun(1, dt, 0.0, np.array([0.0, 0.0, 0.3]), np.array([6, 7, 8]), lm_xy, cmd, truth, sightings, {})


def test_calibration_recovers_known_sigmas():
    sd = (0.002, 0.004, 0.1, 0.01)
    est = calibrate(_synthetic_run(np.random.default_rng(1), 20_000, sd, outliers=0.05))
    got = (est.sigma_fwd, est.sigma_ang, est.sigma_range, est.sigma_bearing)
    for g, want in zip(got, sd, strict=True):
        assert g == pytest.approx(want, rel=0.15), (got, sd)
    assert est.windows > 300 and est.sightings == 20_000


def test_limits_accept_a_robot_that_reverses_and_the_edge_of_the_view():
    run = _synthetic_run(np.random.default_rng(2), 500, (0.001, 0.001, 0.05, 0.01), outliers=0.0)
    cmd = run.cmd.copy()
    cmd[10] = (-0.2, 0.0)  # reversing
    sightings = list(run.sightings)
    sightings[20] = np.array([[6.0, 2.0, 1.2]])  # the widest bearing of the log
    run = MrclamRun(1, run.dt, 0.0, run.init_pose, run.landmark_ids, run.landmark_xy, cmd, run.truth, sightings, {})
    constraints, sensor, bound = limits_of(run)
    assert constraints.d_min < -0.2 * run.dt and sensor.fov_max > 1.2
    init = P.TruthInit(run.init_pose, run.dt, noise=None, constraints=constraints, sensor=sensor, bound=bound)
    init = P.TruthInit.from_wire(msgpack.unpackb(msgpack.packb(init.to_wire())))  # through the wire
    assert init.constraints.d_min == constraints.d_min
    for k in (11, 21):
        s = sightings[k - 1]
        m = P.Meas(k, k * run.dt, (float(cmd[k - 1, 0] * run.dt), float(cmd[k - 1, 1] * run.dt)),
                   s[:, 0].astype(np.int64), s[:, 1], s[:, 2])
        assert meas_problem(m, init) is None
    # the simulated vehicle's payloads are as they were: no d_min on the wire when it is 0
    assert "d_min" not in P.TruthInit(run.init_pose, 0.05, constraints=type(constraints)()).to_wire()["constraints"]


def test_options_check():
    with pytest.raises(ValueError, match="directory"):
        DatasetOptions().check()
    with pytest.raises(ValueError, match="sigma-range"):
        DatasetOptions(directory="x", sigma_range=-1.0).check()


@pytest.mark.skipif(not DATASET6.is_dir(), reason=f"MRCLAM Dataset 6 not present at {DATASET6}")
def test_dataset6_robot1_first_2000_steps(tmp_path):
    spec = RunSpec("mrclam6-r1", "ekf_demo.toml", None, None, 0, 2000, dataset=f"mrclam:{DATASET6}", robot=1)
    res = execute(spec, "inproc")
    assert res.ok, res.error
    s = json.loads(res.files["summary.json"])
    assert s["steps"] == 2000 and s["source"]["t0"] == pytest.approx(1248444187.156)
    # the whole log's sigmas, the readings' correlation over 5 s windows counted (docs/datasets.md)
    assert 0.15 < s["noise"]["sigma_range"] < 0.4 and 0.02 < s["noise"]["sigma_bearing"] < 0.06
    assert s["filters"]["ekf_slam"]["missing_steps"] == 0
    assert len(res.files["truth.tum"].splitlines()) == 2000



def _meas_steps(outs) -> list[int]:
    return [m.step for k, m in outs if k == P.MEAS]


def test_real_time_pacing_and_follow(dataset, tmp_path):
    """Real time: step k is published once k-1 step lengths have passed; --fast --follow: at most --lead steps
    ahead of the followed filter, and no longer once it is silent for FOLLOW_S."""
    from conftest import LogicCtx

    from lmsim_zenoh.nodes.dataset import DatasetLogic
    from lmsim_zenoh.runtime.pacing import FOLLOW_S

    rt = DatasetLogic(DatasetOptions(directory=str(dataset), robot=1, steps=100))
    out = list(rt.start(LogicCtx(), 10.0))
    assert [k for k, _ in out] == [P.TRUTH_INIT, P.TRUTH_LANDMARKS]
    init = out[0][1]
    assert init.source["robot"] == 1 and init.source["noise"] == "calibrate" and init.run == rt.run
    assert _meas_steps(rt.tick(10.0)) == [1]
    assert _meas_steps(rt.tick(10.0 + 0.02 * 4.5)) == [2, 3, 4, 5]  # step k at 10 + (k - 1) dt
    assert rt.deadline() == pytest.approx(10.0 + 0.02 * 5)
    assert _meas_steps(rt.tick(100.0))[-1] == 100 and rt.deadline() == math.inf and rt.tick(200.0) == []

    fast = DatasetLogic(DatasetOptions(directory=str(dataset), robot=1, fast=True, follow="naive", lead=50,
                                       journal=str(tmp_path / "j")))
    fast.start(LogicCtx(), 0.0)
    sent = _meas_steps(fast.tick(0.0))
    assert len(sent) > 50  # nobody to follow yet: a first batch goes out
    state = P.FilterState(10, 0.2, "naive", np.zeros(3), np.eye(3), np.zeros(0, np.int64), np.zeros((0, 2)),
                          np.zeros((0, 2, 2)), run=fast.run)
    fast.handle(f"{P.FILTER_STATE}/naive", state, 0.01)
    assert fast.tick(0.02) == []  # the filter is far behind: wait for it
    assert _meas_steps(fast.tick(0.02 + FOLLOW_S))  # silent: no longer waited for
    # the journal holds every published step's command, in order, for a restart
    lines = (tmp_path / "j").read_text().splitlines()
    assert len(lines) - 1 == fast.sent and lines[1].split() == [repr(c) for c in
                                                                 (fast.data.cmd[0] * fast.data.dt).tolist()]


def test_source_on_the_wire():
    init = P.TruthInit(np.zeros(3), 0.02, source={"dataset": "mrclam", "robot": 3, "t0": 1248444187.156})
    back = P.TruthInit.from_wire(msgpack.unpackb(msgpack.packb(init.to_wire())))
    assert back.source == {"dataset": "mrclam", "robot": 3, "t0": 1248444187.156}
    assert isinstance(back.source["robot"], int)
    for bad in ({"x": True}, {"x": "y" * 300}, {f"k{i}": 1 for i in range(17)}, {"bad name!": 1}, {"x": [1]}):
        with pytest.raises(P.DecodeError):
            P.TruthInit.from_wire({**init.to_wire(), "source": bad})


def test_demo_mcap_records_the_dataset_run(tmp_path, dataset):
    """``lmsim demo --dataset ... --mcap`` records it like any run: every step, and the init with the dataset's
    original start time."""
    from conftest import free_port

    from lmsim_zenoh.tools.mcap_io import read_messages

    rec = tmp_path / "run.mcap"
    r = _lmsim("demo", "--dataset", f"mrclam:{dataset}", "--robot", "2", "--headless", "--steps", "300", "--out",
               str(tmp_path / "out"), "--mcap", str(rec), "--listen", f"tcp/127.0.0.1:{free_port()}", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    keys: dict[str, int] = {}
    init = None
    for m in read_messages(rec):
        keys[m.key] = keys.get(m.key, 0) + 1
        if m.key == P.TRUTH_INIT:
            init = P.TruthInit.from_wire(msgpack.unpackb(m.payload))
    assert keys[P.MEAS] == keys[P.TRUTH_POSE] == 300 and keys[f"{P.FILTER_STATE}/ekf_slam"] >= 300
    assert init is not None and init.source["robot"] == 2
    assert init.source["t0"] == pytest.approx(load_mrclam(dataset, 2).t0, abs=1e-6)
