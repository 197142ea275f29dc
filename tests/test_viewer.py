"""The Rerun viewer: logic on synthetic messages, a headless run's .rrd read back, late joiners, bad input."""

from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path

import cv2
import msgpack
import numpy as np
import pytest
from conftest import Procs, free_port, wait_for

from lmsim_zenoh.wire import protocol as P

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

# --------------------------------------------------------------------------- helpers

def read_rrd(path: Path) -> dict[str, list]:
    by: dict[str, list] = {}
    for c in RrdReader(str(path)).stream().to_chunks():
        by.setdefault(c.entity_path, []).append(c)
    return by


def temporal_steps(chunks: list) -> np.ndarray:
    parts = [c.to_record_batch().column("step").to_numpy() for c in chunks if not c.is_static]
    return np.sort(np.concatenate(parts)) if parts else np.zeros(0, np.int64)


def static_points(chunks: list) -> np.ndarray:
    st = [c for c in chunks if c.is_static]
    assert st, "no static chunk"
    col = st[-1].to_record_batch().column("Points2D:positions")
    return col[0].values.flatten().to_numpy().reshape(-1, 2)


def has_component(chunks: list, prefix: str, static: bool | None = None) -> bool:
    return any(any(n.startswith(prefix) for n in c.to_record_batch().schema.names)
               for c in chunks if static is None or c.is_static == static)


def log_texts(chunks: list) -> list[str]:
    return [t for c in chunks for row in c.to_record_batch().column("TextLog:text").to_pylist() for t in row]


def write_map(path: Path) -> Path:
    """A 200x200 white map with a black block in its upper-left quarter (world x < 0, y > 0)."""
    img = np.full((200, 200, 3), 255, np.uint8)
    img[20:60, 20:60] = 0
    cv2.imwrite(str(path), img)
    return path


def state(name: str, step: int, n_lm: int = 3) -> P.FilterState:
    lms = np.array([[float(i), 2.0] for i in range(n_lm)]).reshape(-1, 2)
    return P.FilterState(step, step * 0.05, name, np.array([0.1 * step, 0.0, 0.0]), np.diag([0.04, 0.01, 0.001]),
                         np.arange(n_lm), lms, np.tile(np.diag([0.09, 0.01]), (n_lm, 1, 1)))


def truth(step: int) -> P.TruthPose:
    return P.TruthPose(step, step * 0.05, np.array([0.1 * step, 0.05, 0.0]))


# --------------------------------------------------------------------------- unit

def test_ellipse_strips_are_n_sigma_and_rotated() -> None:
    from lmsim_zenoh.tools.report import ellipse_strips

    th = 0.5
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    cov = R @ np.diag([4.0, 1.0]) @ R.T  # sigmas 2 and 1 along a rotated frame
    ring = ellipse_strips(np.array([[1.0, -1.0]]), cov[None], n_sigma=2.0, n_points=400)[0]
    d = ring - [1.0, -1.0]
    r = np.hypot(*d.T)
    assert r.max() == pytest.approx(4.0, rel=1e-3) and r.min() == pytest.approx(2.0, rel=1e-3)
    major = d[np.argmax(r)]
    assert abs(abs(np.arctan2(major[1], major[0])) % np.pi - th) < 0.02
    # Mahalanobis distance of every outline point is n_sigma.
    m = np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d)
    assert np.allclose(m, 4.0)


def test_rerun_url_and_zenoh_endpoints_are_separate_flags(tmp_path: Path) -> None:
    from lmsim_zenoh.nodes.viewer import grpc_url

    assert grpc_url("http://host:9090/?url=rerun+http://host:9876/proxy") == "rerun+http://host:9876/proxy"
    assert grpc_url("http://host:9876") == "rerun+http://host:9876/proxy"
    assert grpc_url("rerun+https://example.org/proxy") == "rerun+https://example.org/proxy"
    for argv, needle in ((["--connect", "rerun+http://127.0.0.1:9876/proxy"], "--rerun-connect"),
                         (["--rerun-connect", "tcp/127.0.0.1:7447"], "expected a Rerun URL")):
        p = subprocess.run([sys.executable, "-m", "lmsim_zenoh", "viewer", *argv], capture_output=True, text=True,
                           timeout=30, cwd=tmp_path)
        lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
        assert p.returncode == 2 and len(lines) == 1 and needle in lines[0], p.stderr


def test_unreachable_viewer_url_is_an_error_at_start(tmp_path: Path) -> None:
    port = free_port()  # nothing listens there
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "lmsim_zenoh", "viewer", "--rerun-connect",
                        f"rerun+http://127.0.0.1:{port}/proxy"],
                       capture_output=True, text=True, timeout=30, cwd=tmp_path)
    assert p.returncode == 2, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "cannot reach the Rerun viewer" in lines[0], p.stderr
    assert time.monotonic() - t0 < 15


def saved_viewer(path: Path):
    """A SimViewer whose recording goes to ``path``; returns (recording, viewer)."""
    from lmsim_zenoh.tools.rerun_log import SimViewer

    rec = rr.RecordingStream("lmsim-test")
    rec.save(path)
    v = SimViewer(rec)
    v.start()
    return rec, v


def saved(rec, path: Path, v=None) -> dict[str, list]:
    """Finish the recording of :func:`saved_viewer` (``v``: its viewer, whose held rows go out first) and read it
    back."""
    if v is not None:
        v.close()
    rec.flush(timeout_sec=5)
    rec.disconnect()
    return read_rrd(path)


def test_batches_log_every_pose_and_the_heavy_frame_of_every_kth_step(tmp_path: Path) -> None:
    path = tmp_path / "unit.rrd"
    rec, v = saved_viewer(path)
    v.push(P.TRUTH_LANDMARKS, P.TruthLandmarks(np.arange(4), np.array([[0, 1], [1, 1], [2, 1], [3, 1.0]])))
    for k in range(1, 51):  # one batch, as when the viewer falls behind
        v.push(P.TRUTH_POSE, truth(k))
        v.push("filter/state/a", state("a", k))
        v.push("filter/state/b", state("b", k, n_lm=k % 5))
    st = v.drain()
    assert (st.truth, st.states, st.frames, st.skipped) == (50, 100, 2 * 5, 0)  # steps 10, 20, ..., 50
    v.push(P.TRUTH_POSE, truth(53))  # a gap: 51, 52 missing
    v.drain()
    by = saved(rec, path, v)
    assert len(static_points(by["/world/landmarks/true"])) == 4
    for f in ("a", "b"):
        assert list(temporal_steps(by[f"/world/filters/{f}/pose"])) == list(range(1, 51))
        assert list(temporal_steps(by[f"/errors/position/{f}"])) == list(range(1, 51))
        assert list(temporal_steps(by[f"/errors/nees/{f}"])) == list(range(1, 51))
        for e in ("cov", "landmarks", "landmark_cov"):
            assert list(temporal_steps(by[f"/world/filters/{f}/{e}"])) == [10, 20, 30, 40, 50], e
        # Sent in batches: one chunk per entity here (a drain within batch_s of the first, then close(); two if
        # a loaded machine stalled between them for longer than that).
        assert len([c for c in by[f"/world/filters/{f}/pose"] if not c.is_static]) <= 2
    # The rows of a step keep their own instances: b has k % 5 landmarks at step k (none at 10, 20, ...).
    lm = [c for c in by["/world/filters/b/landmarks"] if not c.is_static][0].to_record_batch()
    assert [len(r) for r in lm.column("Points2D:positions").to_pylist()] == [0] * 5
    lm = [c for c in by["/world/filters/a/landmark_cov"] if not c.is_static][0].to_record_batch()
    assert [len(r) for r in lm.column("LineStrips2D:strips").to_pylist()] == [3] * 5
    assert list(temporal_steps(by["/world/truth/pose"])) == [*range(1, 51), 53]
    texts = log_texts(by["/log"])
    assert any("step gap in sim/truth/pose: 50 -> 53" in t for t in texts), texts
    # Colours per filter by order of appearance: different.
    ca = [c for c in by["/world/filters/a/pose"] if c.is_static][0].to_record_batch().column("Arrows2D:colors")
    cb = [c for c in by["/world/filters/b/pose"] if c.is_static][0].to_record_batch().column("Arrows2D:colors")
    assert ca.to_pylist() != cb.to_pylist()


def test_rays_of_every_kth_step_however_many_come_in_one_batch(tmp_path: Path) -> None:
    """A fast run hands the viewer hundreds of steps per drain: the rays of each 10th step are drawn, from the true
    pose of that step (which may come in a later drain)."""
    path = tmp_path / "rays.rrd"
    rec, v = saved_viewer(path)
    meas = [P.Meas(k, k * 0.05, (1.0, 0.0), np.array([3, -1]), np.array([2.0, 3.0]), np.array([0.1, -0.2]))
            for k in range(1, 1001)]
    for k in range(1, 991):
        v.push(P.TRUTH_POSE, truth(k))
    for m in meas:
        v.push(P.MEAS, m)
    v.drain()
    for k in range(991, 1001):  # the true poses of the last steps after their measurements
        v.push(P.TRUTH_POSE, truth(k))
    v.drain()
    rays = saved(rec, path, v)["/world/meas/rays"]
    assert list(temporal_steps(rays)) == list(range(10, 1001, 10))
    rows = [c for c in rays if not c.is_static][0].to_record_batch()
    first = rows.column("LineStrips2D:strips").to_pylist()[0]  # step 10: two rays from the true pose (1.0, 0.05)
    assert np.allclose(first[0][0], [1.0, 0.05]) and np.allclose(first[0][1], [1.0 + 2 * np.cos(0.1),
                                                                               0.05 + 2 * np.sin(0.1)])
    assert rows.column("LineStrips2D:labels").to_pylist()[0] == ["3", "?"]


def test_the_planners_answers_to_goals_are_in_the_log_and_a_rejected_goal_is_not_drawn(tmp_path: Path) -> None:
    path = tmp_path / "goals.rrd"
    rec, v = saved_viewer(path)
    v.push(P.PLAN_GOAL, P.PlanGoal(-3.0, 1.2, token="t-1"))
    v.push(P.PLAN_GOAL_ACK, P.PlanGoalAck(-3.0, 1.2, False, "goal (-3.00, 1.20) is inside an obstacle", token="t-1"))
    v.drain()
    v.push(P.PLAN_GOAL, P.PlanGoal(3.0, -7.0, token="t-2"))
    v.push(P.PLAN_GOAL_ACK, P.PlanGoalAck(3.0, -7.0, True, "accepted", token="t-2"))
    v.drain()
    by = saved(rec, path, v)
    texts = log_texts(by["/log"])
    assert "the planner rejected goal (-3.00, 1.20): goal (-3.00, 1.20) is inside an obstacle" in texts, texts
    assert "the planner took goal (3.00, -7.00): accepted" in texts, texts
    assert has_component(by["/world/plan/goal"], "Clear:is_recursive")
    assert has_component(by["/world/plan/goal"], "Points2D:positions")
    # While the planner pursues a goal, a rejected one gives way to it.
    rec, v = saved_viewer(tmp_path / "pursued.rrd")
    v.push(P.PLAN_PATH, P.PlanPath(3, 0.15, np.array([[0.0, 0.0], [3.0, -7.0]]), (3.0, -7.0), "goal"))
    v.push(P.PLAN_GOAL, P.PlanGoal(-3.0, 1.2, token="t-3"))
    v.push(P.PLAN_GOAL_ACK, P.PlanGoalAck(-3.0, 1.2, False, "inside an obstacle", token="t-3"))
    v.drain()
    goal = saved(rec, tmp_path / "pursued.rrd", v)["/world/plan/goal"]
    assert not has_component(goal, "Clear:is_recursive")
    last = [c for c in goal if not c.is_static][-1].to_record_batch().column("Points2D:positions").to_pylist()[-1]
    assert last == [[3.0, -7.0]]


# --------------------------------------------------------------------------- processes

LAUNCH = """
scenario = "scenarios/default.toml"

[[node]]
name = "sim"
command = "sim"
args = ["--map", "{map}"]

[[node]]
name = "filters"
command = "filter"
args = ["--type", "ekf_slam,naive"]

[[node]]
name = "viewer"
command = "viewer"

[[node]]
name = "trajectory"
command = "trajectory"
wait_for = ["sim", "filters", "viewer"]
"""


def test_headless_run_rrd_has_truth_estimates_errors_and_grid(tmp_path: Path) -> None:
    import json

    launch = tmp_path / "viewer_test.toml"
    launch.write_text(LAUNCH.format(map=write_map(tmp_path / "map.png")))
    out, rrd, steps = tmp_path / "out", tmp_path / "out" / "run.rrd", 300
    p = subprocess.run([sys.executable, "-m", "lmsim_zenoh", "demo", "--config", str(launch), "--headless",
                        "--steps", str(steps), "--seed", "1", "--out", str(out), "--rrd", str(rrd)],
                       capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert (out / "summary.png").stat().st_size > 10_000
    by = read_rrd(rrd)
    # True landmarks: static, all of them.
    assert len(static_points(by["/world/landmarks/true"])) == summary["true_landmarks"] == 20
    assert not any(not c.is_static for c in by["/world/landmarks/true"])
    # An estimated pose at every step for each filter (step 0 is the initial state).
    for f in ("ekf_slam", "naive"):
        got = set(temporal_steps(by[f"/world/filters/{f}/pose"]).tolist())
        assert set(range(1, steps + 1)) <= got, f"{f}: missing {sorted(set(range(1, steps + 1)) - got)[:10]}"
        assert has_component(by[f"/world/filters/{f}/cov"], "LineStrips2D:strips", static=False)
        assert set(range(1, steps + 1)) <= set(temporal_steps(by[f"/errors/position/{f}"]).tolist())
        assert set(range(1, steps + 1)) <= set(temporal_steps(by[f"/errors/heading/{f}"]).tolist())
        assert len(temporal_steps(by[f"/errors/landmarks/{f}"])) >= steps
    assert has_component(by["/world/filters/ekf_slam/landmark_cov"], "LineStrips2D:strips", static=False)
    # The heavy frames of a fast run: every 10th step (the viewer's --every), not just the last of each batch.
    tenth = set(range(10, steps + 1, 10))
    for e in ("filters/ekf_slam/cov", "filters/ekf_slam/landmarks", "filters/ekf_slam/landmark_cov",
              "filters/naive/cov", "meas/rays"):
        got = set(temporal_steps(by[f"/world/{e}"]).tolist())
        assert tenth <= got <= set(range(0, steps + 1, 10)), (e, sorted(tenth - got)[:10])
    # Few chunks: rows go out per entity in batches (2 s with --save alone), not one chunk per step.
    assert len([c for c in by["/world/truth/pose"] if not c.is_static]) < 10
    # NEES where the pose covariance is positive definite (not at step 1, right after a zero initial P).
    assert set(range(2, steps + 1)) <= set(temporal_steps(by["/errors/nees/ekf_slam"]).tolist())
    assert set(range(1, steps + 1)) <= set(temporal_steps(by["/world/truth/pose"]).tolist())
    assert has_component(by["/world/meas/rays"], "LineStrips2D:strips")
    # The grid image, static, beneath everything.
    assert has_component(by["/world/grid"], "Image:buffer", static=True)
    assert has_component(by["/world"], "Transform3D:scale", static=True)


def test_late_viewer_gets_latched_landmarks_and_grid(procs: Procs, router: str, zsession, tmp_path: Path) -> None:
    import zenoh.ext as zx

    published: set[str] = set()
    subs = [zx.declare_advanced_subscriber(zsession, k, lambda s: published.add(str(s.key_expr)),
                                           history=zx.HistoryConfig(detect_late_publishers=True, max_samples=1))
            for k in (P.TRUTH_LANDMARKS, P.GRID)]
    sim = procs.start("sim", "--map", str(write_map(tmp_path / "map.png")), "--connect", router, name="sim")
    # The viewer starts after the simulator published its latched keys (seen here).
    wait_for(lambda: published == {P.TRUTH_LANDMARKS, P.GRID} or sim.poll() is not None, 30, "the latched keys")
    for sub in subs:
        sub.undeclare()
    assert sim.poll() is None, procs.log(sim)
    rrd = tmp_path / "late.rrd"
    viewer = procs.start("viewer", "--save", str(rrd), "--connect", router, name="viewer")
    wait_for(lambda: "recording to" in procs.log(viewer), 20, "viewer start")
    time.sleep(2.0)  # history of the latched keys arrives within ms; leave margin for a loaded machine
    assert procs.stop(viewer) == 0, procs.log(viewer)
    by = read_rrd(rrd)
    assert len(static_points(by["/world/landmarks/true"])) == 20
    assert has_component(by["/world/grid"], "Image:buffer", static=True)


def _garbage_for(key: str) -> list[bytes]:
    rng = np.random.default_rng(1)
    nan = float("nan")
    common = [rng.bytes(97), b"", b"\xc1", msgpack.packb([1, 2, 3]), msgpack.packb({"v": 2}),
              msgpack.packb({"v": 1, "step": "three", "t": None, "pose": "here"}),
              msgpack.packb({"v": 1, "step": 1, "t": nan, "pose": [nan, 0.0, 0.0]})]
    huge = {"v": 1, "step": 5, "t": 0.1, "filter": "x", "pose": [0.0, 0.0, 0.0], "pose_cov": [0.0] * 9,
            "ids": list(range(200_000)), "landmarks": [[0.0, 0.0]] * 3, "landmark_cov": [[0.0] * 4] * 3,
            "xy": [[0.0, 0.0]] * 200_001, "path": [[0.0, 0.0]] * 200_001, "rows": 100_000, "cols": 100_000,
            "resolution": 0.1, "origin": [0.0, 0.0], "raw": b"\x00", "inflated": b"\x00",
            "cmd": [0.0, 0.0], "ranges": [1.0] * 200_001, "bearings": [0.0], "x": nan, "y": 0.0}
    return [*common, msgpack.packb(huge)]


def test_malformed_payloads_on_every_key_do_not_crash_it(procs: Procs, router: str, tmp_path: Path) -> None:
    from lmsim_zenoh.runtime.bus import Bus, BusConfig

    rrd = tmp_path / "bad.rrd"
    viewer = procs.start("viewer", "--save", str(rrd), "--connect", router, name="viewer")
    wait_for(lambda: "recording to" in procs.log(viewer), 20, "viewer start")
    keys = [P.TRUTH_POSE, P.TRUTH_LANDMARKS, P.TRUTH_INIT, P.MEAS, P.GRID, "filter/state/bad", P.PLAN_PATH,
            P.PLAN_GOAL]
    with Bus(BusConfig(connect=(router,), mode="client"), "test") as bus:
        pubs = {k: bus.publisher(k) for k in keys}
        import zenoh

        # bytes as they are, no encoding; blocking, so a loaded machine's full queue does not drop them
        raw = {k: bus.session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK) for k in keys}
        for pub in pubs.values():
            pub.wait_matched(5.0)
        # The raw publishers too: a latched key's encoded publisher can match before a plain one does.
        wait_for(lambda: all(pub.matching_status.matching for pub in raw.values()), 10, "raw publishers matched")

        sent = [-math.inf]

        def dropped_all() -> bool:  # every 2 s, the garbage again for each key the viewer has not reported yet
            missing = [k for k in keys if f"malformed payload on {k}" not in procs.log(viewer)]
            if missing and time.monotonic() - sent[0] > 2.0:
                sent[0] = time.monotonic()
                for k in missing:
                    for payload in _garbage_for(k):
                        raw[k].put(payload)
            return not missing

        wait_for(dropped_all, 60, "the viewer to drop the garbage of every key")
        assert viewer.poll() is None, procs.log(viewer)
        # Valid data afterwards is still logged (the filter's states last: one link to the router delivers in
        # order, so once its status line counts them, what was put before is in too).
        pubs[P.TRUTH_LANDMARKS].put(P.TruthLandmarks(np.arange(3), np.array([[1.0, 1.0], [2, 2], [3, 3]])))
        pubs[P.PLAN_PATH].put(P.PlanPath(10, 0.5, np.array([[0.0, 0.0], [1.0, 1.0]]), (1.0, 1.0)))
        for k in range(1, 11):
            pubs[P.TRUTH_POSE].put(truth(k))
            pubs["filter/state/bad"].put(state("bad", k))
        wait_for(lambda: "filter states bad=10" in procs.log(viewer), 60, "the viewer to log the valid data")
    assert viewer.poll() is None, procs.log(viewer)
    assert procs.stop(viewer) == 0, procs.log(viewer)
    text = procs.log(viewer)
    assert "Traceback" not in text, text
    for k in keys:
        assert f"malformed payload on {k}" in text, (k, text)
    by = read_rrd(rrd)
    assert len(static_points(by["/world/landmarks/true"])) == 3
    assert list(temporal_steps(by["/world/filters/bad/pose"])) == list(range(1, 11))
    assert has_component(by["/world/plan/path"], "LineStrips2D:strips")
    logs = log_texts(by["/log"])
    assert any("malformed payload" in t for t in logs), logs

