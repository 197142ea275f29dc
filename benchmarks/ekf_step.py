"""EKF-SLAM step cost: ms per predict + update (8 known-id observations) at n landmarks.

Compares lmsim_zenoh.filters.EkfSlam (O(n^2) per step) with the textbook dense
EKF measured in the same run (dense F P F^T predict, dense H, K = P H^T S^-1,
P = (I - K H) P: O(n^3)). One BLAS thread, so the numbers are per core.

    /work/venv/bin/python benchmarks/ekf_step.py [--reps 30] [--sizes 20,100,500,1000]
"""

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from lmsim_zenoh.core import motion, sensing  # noqa: E402
from lmsim_zenoh.core.config import NOISE_PROFILES  # noqa: E402
from lmsim_zenoh.core.geometry import wrap, wrap_angle  # noqa: E402
from lmsim_zenoh.filters import EkfSlam, noise_covariances  # noqa: E402

M = 8  # observations per step
V, W = noise_covariances(NOISE_PROFILES["low"])


def build(n: int, rng: np.random.Generator) -> tuple[EkfSlam, np.ndarray]:
    """A filter holding n landmarks (inserted 8 per step through the public API), and the true map."""
    a = rng.uniform(-np.pi, np.pi, n)
    d = rng.uniform(0.5, 3.0, n)
    xy = np.column_stack([d * np.cos(a), d * np.sin(a)])
    f = EkfSlam([0.0, 0.0, 0.0], V, W)
    for k in range(0, n, M):
        f.predict(0.0, 0.01)
        ids = np.arange(k, min(n, k + M))
        r, b = sensing.range_bearing(f.mean[:3], xy[ids])
        f.update(ids, r + rng.normal(0, 0.01, ids.size), b + rng.normal(0, 0.01, ids.size))
    return f, xy


def readings(pose: np.ndarray, xy: np.ndarray, ids: np.ndarray, rng: np.random.Generator):
    r, b = sensing.range_bearing(pose, xy[ids])
    return r + rng.normal(0, 0.01, ids.size), wrap_angle(b + rng.normal(0, 0.01, ids.size))


def dense_step(x: np.ndarray, P: np.ndarray, slots: np.ndarray, r: np.ndarray, b: np.ndarray, fwd: float,
               ang: float) -> tuple[np.ndarray, np.ndarray]:
    """The textbook dense EKF-SLAM step (the baseline)."""
    N = x.size
    F3, G3 = motion.jacobians(x[:3], fwd)
    F = np.eye(N)
    F[:3, :3] = F3
    G = np.zeros((N, 2))
    G[:3] = G3
    x = x.copy()
    x[:3] = motion.move(x[:3], fwd, ang)
    P = F @ P @ F.T + G @ V @ G.T
    H = np.zeros((2 * slots.size, N))
    nu = np.zeros(2 * slots.size)
    for k, s in enumerate(slots):
        j = 3 + 2 * s
        z, Hx, Hl = sensing.observation_jacobians(x[:3], x[j : j + 2])
        H[2 * k : 2 * k + 2, :3] = Hx
        H[2 * k : 2 * k + 2, j : j + 2] = Hl
        nu[2 * k : 2 * k + 2] = r[k] - z[0], wrap(b[k] - z[1])
    S = H @ P @ H.T + np.kron(np.eye(slots.size), W)
    K = np.linalg.solve(S, H @ P).T
    x = x + K @ nu
    P = (np.eye(N) - K @ H) @ P
    return x, P


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=100, help="timed steps per n (the mean then includes "
                    "one periodic symmetrization of P, every 100 updates)")
    ap.add_argument("--sizes", default="20,100,500,1000")
    ap.add_argument("--dense-max", type=int, default=1000, help="largest n for the dense baseline")
    ap.add_argument("--dense-reps", type=int, default=5)
    args = ap.parse_args()
    print(f"numpy {np.__version__}; one BLAS thread; {M} known-id observations per step; median of reps")
    print(f"{'n':>6} {'N':>6} {'EkfSlam ms':>11} {'(mean)':>8} {'dense ms':>10} {'dense/ours':>11}")
    for n in (int(s) for s in args.sizes.split(",")):
        rng = np.random.default_rng(n)
        f, xy = build(n, rng)
        ours = []
        for _ in range(args.reps + 2):
            ids = rng.choice(n, M, replace=False)
            r, b = readings(f.mean[:3], xy, ids, rng)
            t0 = time.perf_counter()
            f.predict(0.01, 0.001)
            f.update(ids, r, b)
            ours.append(time.perf_counter() - t0)
        ms, mean = 1e3 * float(np.median(ours[2:])), 1e3 * float(np.mean(ours[2:]))
        dense = float("nan")
        if n <= args.dense_max:
            x, P = f.mean.copy(), f.cov.copy()
            reps = args.dense_reps if n >= 500 else min(args.reps, 30)
            ts = []
            for _ in range(reps):
                slots = rng.choice(n, M, replace=False)  # ids are 0..n-1 in slot order here
                r, b = readings(x[:3], xy, slots, rng)
                t0 = time.perf_counter()
                dense_step(x, P, slots, r, b, 0.01, 0.001)
                ts.append(time.perf_counter() - t0)
            dense = 1e3 * float(np.median(ts))
        print(f"{n:>6} {3 + 2 * n:>6} {ms:>11.3f} {mean:>8.3f} {dense:>10.2f} {dense / ms:>10.1f}x",
              flush=True)


if __name__ == "__main__":
    main()
