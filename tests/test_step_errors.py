"""metrics.step_errors (the recorder's per-state scoring) equals pose_errors and nees on random steps,
including non-positive-definite covariances (NaN) and heading errors across ±pi."""

from __future__ import annotations

import numpy as np

from lmsim_zenoh.core import metrics as M


def test_step_errors_equal_the_array_versions():
    rng = np.random.default_rng(1)
    for k in range(2000):
        t = rng.uniform(-5, 5, 3)
        e = t + rng.normal(0, 0.1, 3)
        A = rng.normal(0, 0.1, (3, 3))
        P = A @ A.T + np.eye(3) * 1e-4
        if k % 7 == 0:
            P = np.diag([0.01, 0.0, 0.01])  # a known coordinate: not positive definite
        if k % 11 == 0:
            e[2] = t[2] + 3.1  # wraps
        pos, yaw = M.pose_errors(t, e)
        n = M.nees(t, e, P)[0]
        a = M.step_errors(t, e, P)
        assert abs(a[0] - pos[0]) < 1e-12 and abs(a[1] - yaw[0]) < 1e-12
        assert (np.isnan(n) and np.isnan(a[2])) or abs(a[2] - n) <= 1e-9 * max(1.0, abs(n)), (a[2], n)
