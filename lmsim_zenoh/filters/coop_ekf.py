"""Cooperative localization: one EKF over the joint pose of N robots on the true map, fused with the robots'
sightings of each other.

State: the poses x = (x_0, ..., x_{N-1}), x_k = (x, y, theta), and the 3N x 3N covariance P.

    predict k   x_k' = move(x_k, u_k); rows and columns of block k by F_k, block (k, k) + G_k V_k G_k^T
                (the cross-covariances move with the robot: P_kj' = F_k P_kj)
    landmarks   robot k's readings as ekf_loc fuses them (one batched update, the same outlier gate and
                re-admission, :mod:`~lmsim_zenoh.filters.gating`), H non-zero in block k only
    robots      robot k's sighting of robot j: z = h(x_k, (x_j, y_j)) + w, the landmark model with robot
                j's position as the landmark, H = [Hx in block k, Hl in block j's x, y]

A robot sighting is used only if its innovation passes the chi-square ``robot_gate`` with its own
S = H P H^T + W_robot (2 DOF, as :func:`~lmsim_zenoh.filters.gating.mahalanobis2`); it is never
re-admitted: a robot sighting that does not fit says nothing about which of the two robots is lost,
and the landmarks re-admit a lost robot's pose already. Gated ones are counted, as are the sightings
of a robot whose estimate coincides with the sighting robot's (no bearing to linearise about).

Without robot sightings P stays block-diagonal and every robot's estimate is the one ekf_loc gives
it alone (to rounding). Cooperation moves information between the robots only through the sightings
and the cross-covariances they create. Pure numpy; no bus.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from lmsim_zenoh.core import motion, sensing
from lmsim_zenoh.core.geometry import wrap
from lmsim_zenoh.filters.ekf_loc import KnownMap
from lmsim_zenoh.filters.gating import OUTLIER_GATE, READMIT, OutlierGate, inflation, mahalanobis2

MIN_SEPARATION = 1e-6  # m: a sighting of a robot whose estimate is on the sighting robot's is not linearised


@dataclass(frozen=True)
class CoopOptions:
    outlier_gate: float = OUTLIER_GATE  # landmark readings, as ekf_loc's
    readmit: int = READMIT  # landmark readings, as ekf_loc's
    robot_gate: float = OUTLIER_GATE  # robot sightings: chi-square 2 DOF, never re-admitted
    use_robots: bool = True  # False: the robot sightings are ignored (N independent ekf_loc, jointly)


def _covs(M, n: int, what: str) -> np.ndarray:
    """One 2x2 covariance per robot, from one shared (2, 2) or per-robot (n, 2, 2) array."""
    M = np.asarray(M, dtype=float)
    if M.shape == (2, 2):
        M = np.broadcast_to(M, (n, 2, 2))
    if M.shape != (n, 2, 2) or not np.all(np.isfinite(M)):
        raise ValueError(f"{what} must be one 2x2 covariance or one per robot ({n}), got shape {M.shape}")
    return np.array(M)


class CoopEkf(KnownMap):
    """The joint EKF of :mod:`this module <lmsim_zenoh.filters.coop_ekf>`. Robots are indices 0..N-1."""

    name = "coop_ekf"

    def __init__(self, init_poses, V, W, W_robot=None, options: CoopOptions | None = None, *, P0=None) -> None:
        x0 = np.asarray(init_poses, dtype=float).reshape(-1, 3)
        self.n = int(x0.shape[0])
        if self.n < 1 or not np.all(np.isfinite(x0)):
            raise ValueError("need the finite start poses of one robot or more, (N, 3)")
        self.options = options or CoopOptions()
        self.V = _covs(V, self.n, "V")
        self.W = _covs(W, self.n, "W")
        self.W_robot = self.W.copy() if W_robot is None else _covs(W_robot, self.n, "W_robot")
        self.x = x0.reshape(-1).copy()
        self.x[2::3] = [wrap(a) for a in self.x[2::3]]
        self.P = np.zeros((3 * self.n, 3 * self.n)) if P0 is None else np.array(P0, dtype=float).reshape(
            3 * self.n, 3 * self.n)
        self.gates = [OutlierGate(float(self.options.outlier_gate), int(self.options.readmit)) for _ in range(self.n)]
        self.robot_used = 0
        self.robot_gated = 0
        KnownMap.set_true_landmarks(self, np.zeros(0, dtype=np.int64), np.zeros((0, 2)))  # none yet

    def _block(self, k: int) -> slice:
        if not 0 <= k < self.n:
            raise ValueError(f"robot index {k} not in [0, {self.n})")
        return slice(3 * k, 3 * k + 3)

    def predict(self, k: int, fwd: float, ang: float) -> None:
        """Robot ``k``'s odometry step (a stop leaves the state as it is, as motion.propagate does)."""
        b = self._block(k)
        if motion.is_stop(fwd, ang):
            return
        F, G = motion.jacobians(self.x[b], fwd)
        self.x[b] = motion.move(self.x[b], fwd, ang)
        P = self.P
        P[b, :] = F @ P[b, :]
        P[:, b] = P[:, b] @ F.T
        P[b, b] += G @ self.V[k] @ G.T
        self.P = 0.5 * (P + P.T)

    def _fuse(self, H: np.ndarray, nu: np.ndarray, R: np.ndarray) -> None:
        """x += K nu, Joseph-form P, for the stacked rows H (2m x state size) and their noise R (2m x 2m)."""
        PHt = self.P @ H.T
        S = H @ PHt
        S = 0.5 * (S + S.T) + R
        K = np.linalg.solve(S, PHt.T).T
        self.x = self.x + K @ nu
        th = self.x[2:3 * self.n:3]
        self.x[2:3 * self.n:3] = (th + np.pi) % (2.0 * np.pi) - np.pi
        IKH = np.eye(self.x.size) - K @ H
        P = IKH @ self.P @ IKH.T + K @ R @ K.T
        self.P = 0.5 * (P + P.T)

    def update_landmarks(self, k: int, ids, ranges, bearings) -> None:
        """Robot ``k``'s landmark readings (ids of the true map; unknown ids, and hidden ones, are skipped)."""
        b = self._block(k)
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        ranges, bearings = np.asarray(ranges, float).reshape(-1), np.asarray(bearings, float).reshape(-1)
        idx = np.array([self._index.get(int(i), -1) for i in ids.tolist()], dtype=np.int64)
        use = np.flatnonzero(idx >= 0)
        m = use.size
        if m == 0:
            return
        zhat, Hk, _ = sensing.observation_jacobians_many(self.x[b], self._map_xy[idx[use]])
        nuk = np.column_stack([ranges[use] - zhat[:, 0],
                               (bearings[use] - zhat[:, 1] + np.pi) % (2.0 * np.pi) - np.pi])
        Pkk = self.P[b, b]
        Sx = Hk @ Pkk @ Hk.transpose(0, 2, 1)
        W = self.W[k]
        ok, back = self.gates[k].screen(self._map_ids[idx[use]], mahalanobis2(nuk, Sx + W))
        if back.any():  # a lost robot: widen its own pose block until the re-admitted sightings fit the gate
            alpha = max(inflation(nuk[j], Sx[j] + W, Sx[j], self.gates[k].gate) for j in np.flatnonzero(back))
            self.P[b, b] = self.P[b, b] + (alpha - 1.0) * Pkk
        if not ok.any():
            return
        Hk, nuk = Hk[ok], nuk[ok]
        m = Hk.shape[0]
        H = np.zeros((2 * m, self.x.size))
        H[:, b] = Hk.reshape(2 * m, 3)
        self._fuse(H, nuk.reshape(-1), np.kron(np.eye(m), W))

    def update_robots(self, k: int, others, ranges, bearings) -> None:
        """Robot ``k``'s sightings of the robots ``others`` (indices; itself and unknown ones are skipped)."""
        if not self.options.use_robots:
            return
        b = self._block(k)
        others = np.asarray(others, dtype=np.int64).reshape(-1)
        ranges, bearings = np.asarray(ranges, float).reshape(-1), np.asarray(bearings, float).reshape(-1)
        rows, nus = [], []
        R = self.W_robot[k]
        for j, r, be in zip(others.tolist(), ranges.tolist(), bearings.tolist(), strict=True):
            if not 0 <= j < self.n or j == k:
                continue
            xk, xj = self.x[b], self.x[3 * j:3 * j + 2]
            if math.hypot(xj[0] - xk[0], xj[1] - xk[1]) < MIN_SEPARATION:  # no bearing to linearise about
                self.robot_gated += 1
                continue
            zhat, Hx, Hl = sensing.observation_jacobians(xk, xj)
            H = np.zeros((2, self.x.size))
            H[:, b], H[:, 3 * j:3 * j + 2] = Hx, Hl
            nu = np.array([r - zhat[0], wrap(be - zhat[1])])
            S = H @ self.P @ H.T + R
            if mahalanobis2(nu[None], S[None])[0] > self.options.robot_gate:
                self.robot_gated += 1
                continue
            rows.append(H)
            nus.append(nu)
        if rows:
            self.robot_used += len(rows)
            self._fuse(np.vstack(rows), np.concatenate(nus), np.kron(np.eye(len(rows)), R))

    def pose(self, k: int) -> np.ndarray:
        return self.x[self._block(k)].copy()

    def pose_cov(self, k: int) -> np.ndarray:
        b = self._block(k)
        return self.P[b, b].copy()

    def poses(self) -> np.ndarray:
        return self.x[:3 * self.n].reshape(-1, 3).copy()

    def stats(self) -> dict[str, int]:
        return {"gated": sum(g.gated for g in self.gates), "readmitted": sum(g.readmitted for g in self.gates),
                "robot_used": self.robot_used, "robot_gated": self.robot_gated}


class CoopSlam(CoopEkf):
    """Cooperative EKF-SLAM: the joint state of the robots' poses and the landmarks they have seen, known ids.

    State [x_0 .. x_{N-1}, l_a, l_b, ...]: a landmark enters at its first reading by any robot, from that
    robot's updated pose, as ekf_slam inserts one (P_ll = Gx P_kk Gx^T + Gz W_k Gz^T, its cross-covariances
    Gx P_k:); the further readings of a new id in the same step are not used. Readings of landmarks in
    the state are fused in one batched update per robot, gated with their full S (the landmark's
    uncertainty included) and re-admitted as ekf_slam does, inflating the reading robot's pose block.
    Readings with a negative (hidden) id are skipped. The map is shared, so the robots cooperate through
    it even with ``use_robots`` off; the robot sightings are fused as in :class:`CoopEkf`.
    """

    name = "coop_slam"

    def __init__(self, init_poses, V, W, W_robot=None, options: CoopOptions | None = None, *, P0=None) -> None:
        super().__init__(init_poses, V, W, W_robot, options, P0=P0)
        self._slot: dict[int, int] = {}  # landmark id -> the state index of its x

    def set_true_landmarks(self, ids: np.ndarray, xy: np.ndarray) -> None:
        raise ValueError("coop_slam maps the landmarks itself: it takes no true map")

    def update_landmarks(self, k: int, ids, ranges, bearings) -> None:
        b = self._block(k)
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        ranges, bearings = np.asarray(ranges, float).reshape(-1), np.asarray(bearings, float).reshape(-1)
        known = [i for i, lid in enumerate(ids.tolist()) if lid in self._slot]
        new: dict[int, int] = {}
        for i, lid in enumerate(ids.tolist()):
            if lid >= 0 and lid not in self._slot:
                new.setdefault(lid, i)
        if known:
            self._update_known(k, b, ids[known], ranges[known], bearings[known])
        for lid, i in new.items():
            self._insert(k, b, lid, float(ranges[i]), float(bearings[i]))

    def _update_known(self, k: int, b: slice, ids: np.ndarray, ranges: np.ndarray, bearings: np.ndarray) -> None:
        offs = [self._slot[i] for i in ids.tolist()]
        zhat, Hx, Hl = sensing.observation_jacobians_many(self.x[b], np.array([self.x[o:o + 2] for o in offs]))
        nuk = np.column_stack([ranges - zhat[:, 0], (bearings - zhat[:, 1] + np.pi) % (2.0 * np.pi) - np.pi])
        m = len(offs)
        H = np.zeros((m, 2, self.x.size))
        H[:, :, b] = Hx
        for j, o in enumerate(offs):
            H[j, :, o:o + 2] = Hl[j]
        S = np.einsum("mik,kl,mjl->mij", H, self.P, H)
        Pkk = self.P[b, b]
        Sx = Hx @ Pkk @ Hx.transpose(0, 2, 1)
        W = self.W[k]
        ok, back = self.gates[k].screen(ids, mahalanobis2(nuk, S + W))
        if back.any():
            alpha = max(inflation(nuk[j], S[j] + W, Sx[j], self.gates[k].gate) for j in np.flatnonzero(back))
            self.P[b, b] = self.P[b, b] + (alpha - 1.0) * Pkk
        if ok.any():
            m = int(ok.sum())
            self._fuse(H[ok].reshape(2 * m, -1), nuk[ok].reshape(-1), np.kron(np.eye(m), W))

    def _insert(self, k: int, b: slice, lid: int, r: float, beta: float) -> None:
        pose = self.x[b].copy()
        Gx, Gz = sensing.inverse_jacobians(pose, r, beta)
        n0 = self.x.size
        P = np.zeros((n0 + 2, n0 + 2))
        P[:n0, :n0] = self.P
        Plx = Gx @ self.P[b, :]
        P[n0:, :n0], P[:n0, n0:] = Plx, Plx.T
        Pll = Gx @ self.P[b, b] @ Gx.T + Gz @ self.W[k] @ Gz.T
        P[n0:, n0:] = 0.5 * (Pll + Pll.T)
        self.P = P
        self.x = np.concatenate([self.x, sensing.inverse(pose, r, beta)])
        self._slot[lid] = n0

    def landmarks(self) -> tuple[np.ndarray, np.ndarray]:
        """(ids ascending, xy (n, 2)) of the mapped landmarks."""
        ids = np.array(sorted(self._slot), dtype=np.int64)
        return ids, np.array([self.x[self._slot[i]:self._slot[i] + 2] for i in ids.tolist()]).reshape(-1, 2)


def run_fleet(f: CoopEkf, cmds: np.ndarray, landmark_readings: Sequence[Sequence[np.ndarray]],
              robot_readings: Sequence[Sequence[np.ndarray]]) -> np.ndarray:
    """Feed ``f`` a whole run and return the pose estimates (steps, N, 3) after each step.

    ``cmds`` (steps, N, 2) are the per-step motions (fwd, ang); ``landmark_readings[t][k]`` is robot k's
    (m, 3) array of (id, range, bearing) at step t, ``robot_readings[t][k]`` its (m, 3) robot sightings
    (robot index, range, bearing). Per step: every robot predicts, then each robot in index order fuses
    its landmarks, then its robot sightings."""
    cmds = np.asarray(cmds, dtype=float)
    steps = cmds.shape[0]
    out = np.zeros((steps, f.n, 3))
    for t in range(steps):
        for k in range(f.n):
            f.predict(k, float(cmds[t, k, 0]), float(cmds[t, k, 1]))
        for k in range(f.n):
            lm = landmark_readings[t][k]
            if lm.size:
                f.update_landmarks(k, lm[:, 0].astype(np.int64), lm[:, 1], lm[:, 2])
            rb = robot_readings[t][k]
            if rb.size:
                f.update_robots(k, rb[:, 0].astype(np.int64), rb[:, 1], rb[:, 2])
        out[t] = f.x[:3 * f.n].reshape(-1, 3)
    return out
