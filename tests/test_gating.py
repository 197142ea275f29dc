"""The outlier gate of the landmark-updating filters (lmsim_zenoh/filters/gating.py), graph_slam on degenerate
steps, and the filters on a stretch of real data (UTIAS MRCLAM Dataset 6, skipped when absent)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import DATASET6
from filter_sim import run_filter, simulate

from lmsim_zenoh.core import metrics
from lmsim_zenoh.core.config import NOISE_PROFILES
from lmsim_zenoh.filters import FILTERS, make_filter, noise_covariances
from lmsim_zenoh.filters.gating import OutlierGate, inflation, mahalanobis2

GATED = ("ekf_loc", "ukf_loc", "ekf_map", "ekf_slam", "ukf_slam", "graph_slam")
MRCLAM6 = DATASET6


def _with_outlier(run, step: int) -> tuple[list, int]:
    """The run's readings with one more at ``step``: a landmark seen before, 2 m farther than it is."""
    seen = {int(i) for ids, _, _ in run.meas[:step] for i in ids}
    ids, r, b = run.meas[step]
    lid = next(i for i in ids.tolist() if i in seen)
    k = ids.tolist().index(lid)
    meas = list(run.meas)
    meas[step] = (np.append(ids, lid), np.append(r, r[k] + 2.0), np.append(b, b[k]))
    return meas, lid


@pytest.mark.parametrize("kind", GATED)
def test_an_outlier_is_gated_and_counted_and_genuine_readings_are_not(kind):
    run = simulate(seed=3, steps=300)
    clean = make_filter(kind, run.poses[0], run.V, run.W)
    a = run_filter(clean, run)
    assert a.final.stats == {"gated": 0, "readmitted": 0}  # the simulator's Gaussian readings all pass
    meas, _ = _with_outlier(run, 150)
    dirty = make_filter(kind, run.poses[0], run.V, run.W)
    b = run_filter(dirty, run, meas)
    assert b.final.stats == {"gated": 1, "readmitted": 0}
    np.testing.assert_allclose(b.pos_err, a.pos_err, atol=1e-9)  # as if the outlier had not been there
    np.testing.assert_allclose(b.final.landmarks, a.final.landmarks, atol=1e-9)
    ungated = run_filter(make_filter(kind, run.poses[0], run.V, run.W, outlier_gate=math.inf), run, meas)
    assert ungated.final.stats["gated"] == 0
    moved = max(np.abs(ungated.pos_err - a.pos_err).max(), np.abs(ungated.final.landmarks - a.final.landmarks).max(
        initial=0.0))
    assert moved > 1e-3  # the outlier does move an ungated filter


@pytest.mark.parametrize("kind", ["ekf_slam", "graph_slam", "ekf_loc"])
def test_the_default_gate_drops_no_genuine_reading_at_high_noise(kind):
    run = simulate(seed=0, steps=1000, noise=NOISE_PROFILES["high"])
    res = run_filter(make_filter(kind, run.poses[0], run.V, run.W), run)
    assert res.final.stats["gated"] == 0


@pytest.mark.parametrize("kind", ["ekf_loc", "ukf_loc"])
def test_a_lost_filter_recovers_through_readmission(kind):
    """Started 0.6 m and 0.2 rad off with a covariance that claims 1 cm: every reading fails the gate."""
    run = simulate(seed=1, steps=600)
    start = run.poses[0] + [0.6, -0.4, 0.2]
    P0 = np.diag([1e-4, 1e-4, 1e-5])
    stuck = run_filter(_loc(kind, start, run, P0, readmit=0), run)
    assert stuck.pos_err[-50:].min() > 0.3 and stuck.final.stats["readmitted"] == 0
    back = run_filter(_loc(kind, start, run, P0), run)
    assert back.final.stats["readmitted"] >= 1
    assert back.pos_err[-100:].max() < 0.1
    assert back.final.stats["gated"] < stuck.final.stats["gated"]


def _loc(kind, start, run, P0, **opts):
    return FILTERS[kind](start, run.V, run.W, P0=P0, **opts)


def test_inflation_brings_the_reading_to_the_gate():
    nu, Sx, W = np.array([1.0, 0.2]), np.diag([0.01, 0.001]), np.diag([0.01, 0.001])
    a = inflation(nu, Sx + W, Sx, 25.0)
    assert a > 1
    assert mahalanobis2(nu[None], (a * Sx + W)[None])[0] == pytest.approx(25.0, rel=1e-6)
    assert inflation(np.array([0.01, 0.0]), Sx + W, Sx, 25.0) == 1.0  # inside the gate already


def test_readmission_needs_a_run_of_two_landmarks():
    g = OutlierGate(25.0, 3)
    far = np.array([100.0])
    for _ in range(5):  # one landmark's burst of bad readings: all gated, never re-admitted
        use, back = g.screen(np.array([7]), far)
        assert not use[0] and not back[0]
    use, back = g.screen(np.array([8]), far)  # a second landmark disagrees too: the filter is lost
    assert use[0] and back[0]
    assert g.stats() == {"gated": 5, "readmitted": 1}
    use, _ = g.screen(np.array([7, 8]), np.array([1.0, 100.0]))  # a reading that passes ends the run
    assert list(use) == [True, False] and g.streak == {8: 1}


def test_options_are_checked():
    run = simulate(seed=0, steps=5)
    for bad in (dict(outlier_gate=0.0), dict(readmit=-1)):
        with pytest.raises(ValueError):
            make_filter("ekf_slam", run.poses[0], run.V, run.W, **bad)


def test_graph_slam_on_degenerate_steps_does_not_raise():
    """Stops, then creeping straight steps (d = 0.00134 m, dtheta = 0 exactly), a landmark seen once, readings
    while standing: every step is a valid input, none may raise, and the smoothed trajectory is finite."""
    pytest.importorskip("gtsam")
    V, W = noise_covariances(NOISE_PROFILES["low"])
    g = make_filter("graph_slam", [0.0, 0.0, 0.0], V, W)
    lm = {1: (2.0, 0.5), 2: (1.0, -1.5), 3: (3.0, 2.0)}

    def read(pose, which):
        ids = np.array(which, dtype=np.int64)
        xy = np.array([lm[i] for i in which]).reshape(-1, 2)
        r = np.hypot(xy[:, 0] - pose[0], xy[:, 1] - pose[1])
        b = np.arctan2(xy[:, 1] - pose[1], xy[:, 0] - pose[0]) - pose[2]
        return ids, r, b

    pose = np.zeros(3)
    plan = [((0.0, 0.0), [1])] * 50 + [((0.00134, 0.0), [])] * 400 + [((0.00134, 0.0), [3])] \
        + [((0.00134, 0.0), [])] * 2 + [((0.0, 0.0), [1, 2])] * 30 + [((0.00134, 0.0), [1])] * 200
    for (fwd, ang), which in plan:
        g.predict(fwd, ang)
        pose = pose + [fwd * math.cos(pose[2]), fwd * math.sin(pose[2]), ang]
        g.update(*read(pose, which))
        est = g.estimate()
        assert np.all(np.isfinite(est.pose)) and np.all(np.isfinite(est.pose_cov))
    sm = g.smoothed_trajectory()
    assert sm.shape == (len(plan), 3) and np.all(np.isfinite(sm))
    assert np.abs(sm[-1, :2] - pose[:2]).max() < 1e-3


@pytest.mark.skipif(not MRCLAM6.is_dir(), reason=f"the MRCLAM Dataset 6 copy is not at {MRCLAM6}")
@pytest.mark.parametrize("kind", ["ekf_loc", "ekf_slam", "graph_slam"])
def test_real_data_stretch_beats_dead_reckoning(kind):
    """Robot 3 of Dataset 6, its first 8,000 steps (160 s), calibrated noise: the filter stays well below dead
    reckoning (robot 3 is the one where the ungated EKF-SLAM diverged)."""
    from lmsim_zenoh.core.calibration import calibrate
    from lmsim_zenoh.core.mrclam import load_mrclam

    run = load_mrclam(MRCLAM6, 3)
    V, W = noise_covariances(calibrate(run).profile())
    lo, hi = 0, 8_000
    start = run.init_pose
    errs = {}
    for k in ("naive", kind):
        f = make_filter(k, start, V, W)
        if f.needs_truth_landmarks:
            f.set_true_landmarks(run.landmark_ids, run.landmark_xy)
        poses = np.zeros((hi - lo, 3))
        for j, s in enumerate(range(lo, hi)):
            f.predict(*(run.cmd[s] * run.dt).tolist())
            z = run.sightings[s].reshape(-1, 3)
            f.update(z[:, 0].astype(np.int64), z[:, 1], z[:, 2])
            poses[j] = f.estimate().pose
        pos, _ = metrics.pose_errors(run.truth[lo:hi], poses)
        errs[k] = float(np.sqrt(np.mean(pos**2)))
    assert errs[kind] < 0.35 and errs[kind] < 0.5 * errs["naive"], errs


def test_stats_travel_on_the_wire_and_bad_ones_are_rejected():
    import jsonschema
    import msgpack
    from conftest import schema_for

    from lmsim_zenoh.wire import protocol as P

    run = simulate(seed=3, steps=200)
    meas, _ = _with_outlier(run, 150)
    est = run_filter(make_filter("ekf_slam", run.poses[0], run.V, run.W), run, meas).final
    payload = P.encode(est.to_filter_state(200, 10.0, "ekf_slam"))
    jsonschema.validate(P.to_json_compatible(msgpack.unpackb(payload, raw=False)), schema_for("filter/state/x"))
    assert P.decode("filter/state/ekf_slam", payload).stats == {"gated": 1, "readmitted": 0}
    d = msgpack.unpackb(payload, raw=False)
    for bad in ({"gated": -1}, {"gated": 1.5}, {"no/slash": 1}, {f"k{i}": 1 for i in range(P.MAX_STATS + 1)}, [1]):
        with pytest.raises(P.DecodeError):
            P.decode("filter/state/ekf_slam", msgpack.packb({**d, "stats": bad}))


@pytest.mark.skipif(not MRCLAM6.is_dir(), reason=f"the MRCLAM Dataset 6 copy is not at {MRCLAM6}")
def test_real_data_smoothed_blind_stretches():
    """Robot 4 of Dataset 6, the whole log (it goes up to 78 s without a sighting): between keyframes the
    smoothed steps follow the odometry's random walk bridged to the next keyframe (0.314 m measured; spreading
    the mismatch in proportion to the steps gave 0.401 m)."""
    from lmsim_zenoh.core.calibration import calibrate
    from lmsim_zenoh.core.mrclam import load_mrclam

    run = load_mrclam(MRCLAM6, 4)
    V, W = noise_covariances(calibrate(run).profile())
    f = make_filter("graph_slam", run.init_pose, V, W)
    move = run.cmd * run.dt
    for k in range(run.steps):
        f.predict(float(move[k, 0]), float(move[k, 1]))
        z = run.sightings[k].reshape(-1, 3)
        f.update(z[:, 0].astype(np.int64), z[:, 1], z[:, 2])
    pos, _ = metrics.pose_errors(run.truth, f.smoothed_trajectory())
    assert float(np.sqrt(np.mean(pos**2))) < 0.36
