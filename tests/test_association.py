"""Association helpers: ambiguity rejection."""

import numpy as np
import pytest
from filter_sim import simulate_tour

from lmsim_zenoh.filters import EkfSlam
from lmsim_zenoh.filters.association import drop_ambiguous, greedy_assign


def test_lone_detection_between_two_close_landmarks_is_dropped():
    d2 = np.array([[1.0, 2.5]])  # both inside the gate, nearly equally likely
    a = greedy_assign(d2, 9.21)
    assert a.tolist() == [0]
    assert drop_ambiguous(d2, a, 9.21, 6.0).tolist() == [-1]


def test_two_detections_of_two_close_landmarks_are_kept():
    d2 = np.array([[1.0, 2.5], [2.0, 0.5]])  # mutual exclusion resolves it
    a = greedy_assign(d2, 9.21)
    assert a.tolist() == [0, 1]
    assert drop_ambiguous(d2, a, 9.21, 6.0).tolist() == [0, 1]


def test_clear_winner_is_kept():
    d2 = np.array([[0.5, 8.0, 40.0]])
    assert drop_ambiguous(d2, greedy_assign(d2, 9.21), 9.21, 6.0).tolist() == [0]


@pytest.mark.parametrize("association", ["known", "nearest"])
def test_ekf_slam_estimate_is_the_confirmed_part_of_the_state_at_every_step(association):
    """estimate() keeps its slot order between steps; after every step (inserts, confirmations and, with
    clutter in nearest mode, tentative landmarks pruned) it must equal the state read out directly."""
    run = simulate_tour(seed=4, steps=600, noise="high")
    f = EkfSlam(run.poses[0], run.V, run.W, association=association, candidate_ttl=3)
    rng = np.random.default_rng(0)
    pruned = 0
    for (fwd, ang), (ids, r, b) in zip(run.cmds, run.meas, strict=True):
        f.predict(float(fwd), float(ang))
        if association == "nearest":  # hidden ids, plus a one-off clutter reading now and then (pruned later)
            ids = np.full(len(r), -1)
            if rng.random() < 0.2:
                ids, r, b = np.append(ids, -1), np.append(r, rng.uniform(1, 5)), np.append(b, rng.uniform(-1, 1))
        n_before = f._n
        f.update(ids, r, b)
        pruned += f._n < n_before
        e = f.estimate()
        n, mean, cov = f._n, f.mean, f.cov
        own = f._ids[:n]
        slots = np.flatnonzero(own >= 0)
        slots = slots[np.argsort(own[slots], kind="stable")]
        assert np.array_equal(e.ids, own[slots])
        assert np.array_equal(e.landmarks, mean[3:].reshape(-1, 2)[slots])
        for k, s in enumerate(slots):
            block = cov[3 + 2 * s : 5 + 2 * s, 3 + 2 * s : 5 + 2 * s]
            assert np.array_equal(e.landmark_cov[k], 0.5 * (block + block.T))
        assert np.array_equal(e.pose, mean[:3])
    assert association == "known" or pruned > 0


def test_ekf_slam_keeps_a_bounded_number_of_stacked_noise_matrices():
    """A step's stacked noise matrix is kept per reading count only for small counts: steps of every count up
    to 120 readings (what forged measurements could send) leave at most NOISE_BLOCKS_KEPT of them, 0.4 MB."""
    from lmsim_zenoh.filters import ekf_slam

    run = simulate_tour(seed=1, steps=5)
    f = EkfSlam(run.poses[0], run.V, run.W)
    ids = np.arange(120)
    r, b = np.full(120, 2.0), np.linspace(-1.5, 1.5, 120)
    f.update(ids, r, b)
    for m in range(1, 121):
        f.predict(0.01, 0.0)
        f.update(ids[:m], r[:m], b[:m])
    assert len(f._wblocks) <= ekf_slam.NOISE_BLOCKS_KEPT
    assert sum(a.nbytes for a in f._wblocks.values()) <= 0.4e6
    assert np.isfinite(f.cov).all()
