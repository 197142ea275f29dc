"""The unscented transform with Van der Merwe's scaled sigma points, angle-aware (shared by the UKFs).

For an n-dimensional Gaussian N(mu, P) with a square root P = L L^T:

    lambda = alpha^2 (n + kappa) - n,          gamma = sqrt(n + lambda)
    X_0 = mu,   X_j = mu + gamma L[:, j],   X_{n+j} = mu - gamma L[:, j]      (j = 1..n)
    Wm_0 = lambda / (n + lambda),   Wc_0 = Wm_0 + (1 - alpha^2 + beta),   Wm_j = Wc_j = 1 / (2 (n + lambda))

``alpha`` sets the spread of the points around the mean (small: close to the
linearisation, 1: the unscaled transform), ``beta`` adds prior knowledge of the
distribution's 4th moment to the centre weight (2 is optimal for a Gaussian) and
``kappa`` is the secondary scaling (0, or 3 - n to match the Gaussian kurtosis).

Through y = f(x), with Y_i = f(X_i):

    ybar = sum_i Wm_i Y_i          (angle components: circular mean, atan2(sum Wm_i sin, sum Wm_i cos))
    dY_i = Y_i - ybar              (angle components wrapped to [-pi, pi))
    Pyy  = sum_i Wc_i dY_i dY_i^T
    Pxy  = sum_i Wc_i (X_i - mu) dY_i^T = L E,   E[j] = gamma Wm_j (dY_j - dY_{n+j})

The circular mean is computed relative to Y_0 (the same value, rotation
invariance of atan2; it avoids cancellation with the large weights of a small
alpha). Writing Pxy as L E gives the statistical-linearisation ("regression")
matrix of y on x without inverting P: P^+ Pxy = R E with R = P^+ L
(:func:`sqrt_psd`), which is how the marginal UKFs carry a transform of a few
state components to the rest of the state through the cross-covariances.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from lmsim_zenoh.core.geometry import wrap_angle


@dataclass(frozen=True)
class SigmaWeights:
    """Weights of the 2n + 1 scaled sigma points of an n-dimensional Gaussian."""

    Wm: np.ndarray  # (2n+1,) mean weights
    Wc: np.ndarray  # (2n+1,) covariance weights
    gamma: float  # sqrt(n + lambda): the points sit gamma square-root columns from the mean


@lru_cache(maxsize=256)
def merwe_weights(n: int, alpha: float, beta: float, kappa: float) -> SigmaWeights:
    """The scaled sigma-point weights (see the module docstring); ``n + lambda`` must be positive."""
    lam = alpha * alpha * (n + kappa) - n
    if n + lam <= 0:
        raise ValueError(f"alpha^2 (n + kappa) must be > 0 (n={n}, alpha={alpha}, kappa={kappa})")
    Wm = np.full(2 * n + 1, 0.5 / (n + lam))
    Wc = Wm.copy()
    Wm[0] = lam / (n + lam)
    Wc[0] = Wm[0] + (1.0 - alpha * alpha + beta)
    Wm.flags.writeable = False
    Wc.flags.writeable = False
    return SigmaWeights(Wm, Wc, float(np.sqrt(n + lam)))


def sqrt_psd(P: np.ndarray, rtol: float = 1e-12) -> tuple[np.ndarray, np.ndarray]:
    """(L, R) with L L^T = P and R = P^+ L, for a (batch of) symmetric positive semi-definite P.

    L is the Cholesky factor when P is positive definite (every pivot above ``rtol`` times the
    largest variance); otherwise (e.g. the
    zero pose covariance of a filter anchored at its initial pose) L = U sqrt(Lambda)
    from the eigendecomposition, eigenvalues below ``rtol`` times the largest
    (or negative rounding) treated as zero, and R = U Lambda^(-1/2) on the others.
    """
    P = np.asarray(P, dtype=float)
    try:
        L = np.linalg.cholesky(P)
        d2 = np.diagonal(L, axis1=-2, axis2=-1) ** 2
        scale = np.diagonal(P, axis1=-2, axis2=-1).max(axis=-1, keepdims=True)
        if np.all(d2 > rtol * scale):  # else singular up to rounding: the inverse would blow up
            return L, np.swapaxes(np.linalg.inv(L), -1, -2)
    except np.linalg.LinAlgError:
        pass
    lam, U = np.linalg.eigh(0.5 * (P + np.swapaxes(P, -1, -2)))
    tol = rtol * np.maximum(lam.max(axis=-1, keepdims=True), 0.0)
    ok = lam > np.maximum(tol, 1e-300)
    s = np.sqrt(np.where(ok, lam, 0.0))
    return U * s[..., None, :], U * np.where(ok, 1.0 / np.where(ok, s, 1.0), 0.0)[..., None, :]


def sigma_points(mu: np.ndarray, L: np.ndarray, gamma: float) -> np.ndarray:
    """The (2n+1, n) sigma points mu, mu + gamma L[:, j], mu - gamma L[:, j] (batched over leading axes)."""
    mu = np.asarray(mu, dtype=float)
    D = gamma * np.swapaxes(L, -1, -2)  # row j = gamma L[:, j]
    return np.concatenate([mu[..., None, :], mu[..., None, :] + D, mu[..., None, :] - D], axis=-2)


def weighted_mean(Y: np.ndarray, Wm: np.ndarray, angles: Sequence[int] | np.ndarray = ()) -> np.ndarray:
    """sum_i Wm_i Y_i over the sigma-point axis (-2), the ``angles`` components as circular means."""
    m = np.einsum("i,...ij->...j", Wm, Y)
    a = np.asarray(angles, dtype=np.int64)
    if a.size:
        ref = Y[..., 0, a]
        d = Y[..., a] - ref[..., None, :]
        s = np.einsum("i,...ij->...j", Wm, np.sin(d))
        c = np.einsum("i,...ij->...j", Wm, np.cos(d))
        m[..., a] = wrap_angle(ref + np.arctan2(s, c))
    return m


def residuals(Y: np.ndarray, ybar: np.ndarray, angles: Sequence[int] | np.ndarray = ()) -> np.ndarray:
    """Y_i - ybar with the ``angles`` components wrapped."""
    d = Y - ybar[..., None, :]
    a = np.asarray(angles, dtype=np.int64)
    if a.size:
        d[..., a] = wrap_angle(d[..., a])
    return d


def moments(dY: np.ndarray, w: SigmaWeights) -> tuple[np.ndarray, np.ndarray]:
    """(Pyy, E) from the residuals dY (..., 2n+1, m): Pyy = sum Wc dY dY^T and E (..., n, m) with Pxy = L E."""
    Pyy = np.einsum("i,...ij,...ik->...jk", w.Wc, dY, dY)
    n = (dY.shape[-2] - 1) // 2
    E = (w.gamma * w.Wm[1]) * (dY[..., 1 : n + 1, :] - dY[..., n + 1 :, :])
    return 0.5 * (Pyy + np.swapaxes(Pyy, -1, -2)), E


@dataclass(frozen=True)
class Transformed:
    """The unscented transform of N(mu, P) through f: mean, covariance, and the cross-covariance with x."""

    mean: np.ndarray  # (m,)
    cov: np.ndarray  # (m, m) Pyy, without any additive noise
    cross: np.ndarray  # (n, m) Pxy
    gain: np.ndarray  # (n, m) P^+ Pxy: the regression of y on x (y ~ ybar + gain^T (x - mu))


def unscented_transform(f: Callable[[np.ndarray], np.ndarray], mu: np.ndarray, P: np.ndarray,
                        alpha: float = 1.0, beta: float = 2.0, kappa: float = 0.0,
                        angles_out: Sequence[int] = ()) -> Transformed:
    """Propagate N(mu, P) through ``f`` (which maps a (k, n) batch of points to (k, m))."""
    mu = np.asarray(mu, dtype=float).reshape(-1)
    n = mu.size
    w = merwe_weights(n, float(alpha), float(beta), float(kappa))
    L, R = sqrt_psd(np.asarray(P, dtype=float).reshape(n, n))
    Y = np.asarray(f(sigma_points(mu, L, w.gamma)), dtype=float)
    Y = Y.reshape(2 * n + 1, -1)
    ybar = weighted_mean(Y, w.Wm, angles_out)
    Pyy, E = moments(residuals(Y, ybar, angles_out), w)
    return Transformed(ybar, Pyy, L @ E, R @ E)


def marginal_update(x: np.ndarray, P: np.ndarray, a: np.ndarray, h: Callable[[np.ndarray], np.ndarray],
                    z: np.ndarray, Wz: np.ndarray, alpha: float = 1.0, beta: float = 2.0, kappa: float = 0.0,
                    angles_z: Sequence[int] = (), angles_x: Sequence[int] = (),
                    iterations: int = 1, nullspace: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """UKF update of the whole state (x, P) with z = h(x[a]) + w, w ~ N(0, Wz), in place; returns (nu, S).

    Only the components ``a`` (the ones h reads) get sigma points; the cross-covariance
    of the rest of the state with z is P[:, a] P_aa^+ P_az (exact when h is linear):

        zbar, P_zz, P_az = UT of h over N(x[a], P[a, a]),   S = P_zz + Wz,   nu = z - zbar (angles wrapped)
        P_xz = P[:, a] P_aa^+ P_az,   K = P_xz S^-1,   x += K nu,   P -= K S K^T

    With ``iterations`` > 1 the update is the iterated posterior linearisation filter
    (Garcia-Fernandez et al. 2015): the statistical linear regression of h,
    z ~ A x[a] + b + e, e ~ N(0, Omega), A = P_az^T P_aa^+, Omega = P_zz - A P_aa A^T, is
    recomputed over the current posterior's (x[a], P[a, a]) and the prior is updated
    with it again (S = A P_aa A^T + Omega + Wz, K = P[:, a] A^T S^-1); the first pass is
    the update above. Intermediate passes touch only the rows ``a``.

    With ``nullspace`` N (|a| x k), the observability-constrained update: the regression is
    projected to the nearest matrix (Frobenius norm) with A N = 0, A* = A (I - N (N^T N)^-1 N^T),
    so the update gains no information along N (directions the measurements cannot see, e.g. a
    global translation and rotation of a SLAM state); the linearisation error Omega is kept:
    S = A* P_aa A*^T + Omega + Wz, K = P[:, a] A*^T S^-1.

    Cost: O(iterations |a|^3 + N |a| m + N^2 m) for an N-dimensional state and m measurements.
    """
    a = np.asarray(a, dtype=np.int64)
    z = np.asarray(z, dtype=float).reshape(-1)
    az = np.asarray(angles_z, dtype=np.int64)
    ang_a = np.flatnonzero(np.isin(a, np.asarray(angles_x, dtype=np.int64)))  # angle components within a
    x0a, P0a = x[a].copy(), P[np.ix_(a, a)].copy()
    if nullspace is not None:
        N = np.asarray(nullspace, dtype=float).reshape(a.size, -1)
        NtN_inv_Nt = np.linalg.solve(N.T @ N, N.T)
    mu, Pa = x0a, P0a
    for it in range(max(1, int(iterations))):
        t = unscented_transform(h, mu, Pa, alpha, beta, kappa, angles_z)
        A = t.gain.T  # (m x |a|)
        Omega = t.cov - A @ Pa @ A.T  # what the linear regression does not explain
        if nullspace is not None:
            A = A - (A @ N) @ NtN_inv_Nt
        d = x0a - mu
        d[ang_a] = wrap_angle(d[ang_a])
        nu = z - t.mean
        if az.size:
            nu[az] = wrap_angle(nu[az])
        nu -= A @ d  # innovation of the prior under the linearisation at mu
        if it == 0 and nullspace is None:
            S = t.cov + Wz
        else:
            S = A @ P0a @ A.T + 0.5 * (Omega + Omega.T) + Wz
        S = 0.5 * (S + S.T)
        Lc = np.linalg.cholesky(S)
        last = it == max(1, int(iterations)) - 1
        rows = slice(None) if last else a
        Pxz = P[rows][:, a] @ A.T  # P_{rows, a} A^T (= P_xz on the first pass)
        B = np.linalg.solve(Lc, Pxz.T)  # K S K^T = B^T B,  K nu = B^T Lc^-1 nu
        dx = B.T @ np.linalg.solve(Lc, nu)
        if last:
            x += dx
            ax = np.asarray(angles_x, dtype=np.int64)
            if ax.size:
                x[ax] = wrap_angle(x[ax])
            P -= B.T @ B
            P[...] = 0.5 * (P + P.T)
            return nu, S
        mu = x0a + dx
        mu[ang_a] = wrap_angle(mu[ang_a])
        Pa = P0a - B.T @ B
        Pa = 0.5 * (Pa + Pa.T)
    raise AssertionError("unreachable")
