"""The noise calibration's estimators (lmsim_zenoh.core.calibration) on data of known statistics: the gated RMS
of white readings, the per-reading sigma of correlated ones, the random walk's per-step sigma."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lmsim_zenoh.core.calibration import _per_step, gated_sigmas, windowed_sigma


def test_gated_sigmas_are_the_inliers_rms_not_the_outliers():
    rng = np.random.default_rng(3)
    n = 40_000
    dr, db = rng.normal(0, 0.1, n), rng.normal(0, 0.01, n)
    bad = rng.random(n) < 0.03
    dr[bad] += rng.uniform(2.0, 5.0, bad.sum())  # gross outliers, 20-50 sigma
    sr, sb, inside = gated_sigmas(dr, db, gate=25.0)
    assert sr == pytest.approx(0.1, rel=0.02) and sb == pytest.approx(0.01, rel=0.02)
    assert inside == pytest.approx(0.97, abs=0.005)
    # heavier tails than a Gaussian widen it where a MAD would not: the filter meets those readings
    t = rng.standard_t(3, n) * 0.1
    st, _, _ = gated_sigmas(t, db, gate=25.0)
    mad = 1.4826 * float(np.median(np.abs(t)))
    assert st > 1.2 * mad


def test_windowed_sigma_counts_the_correlation_of_a_landmarks_readings():
    rng = np.random.default_rng(4)
    steps = np.arange(0, 100_000, 10)  # a reading every 10 steps
    subject = rng.integers(6, 9, steps.size)
    white = rng.normal(0, 0.1, steps.size)
    assert windowed_sigma(white, steps, subject, 250) == pytest.approx(0.1, rel=0.05)
    # one error shared by a landmark's readings within each 250-step window: n readings of it then carry
    # the information of one, and the white-equivalent sigma is sqrt(n) times the reading's
    group = subject * 10**6 + steps // 250
    _, inv = np.unique(group, return_inverse=True)
    shared = rng.normal(0, 0.1, inv.max() + 1)[inv]
    per_group = np.bincount(inv).mean()
    got = windowed_sigma(shared, steps, subject, 250)
    assert got == pytest.approx(0.1 * math.sqrt(float(np.mean(np.bincount(inv) ** 2)) / per_group), rel=0.08)
    assert got > 2.5 * 0.1


def test_random_walk_per_step_sigma():
    rng = np.random.default_rng(5)
    m = rng.integers(100, 250, 5000)
    e = np.array([rng.normal(0, 0.002, k).sum() for k in m])
    assert _per_step(e, m) == pytest.approx(0.002, rel=0.03)
    assert math.isnan(_per_step(np.zeros(0), np.zeros(0)))
