"""Graph SLAM on gtsam: a pose graph with landmarks, solved incrementally by iSAM2.

Variables: Pose2 keyframes x_0 (the initial pose), x_1, ...: one for each step with readings after a
motion (a step's readings are what ties a pose to the map); one Point2 l_j per landmark id. Factors:

    prior     x_0 ~ N(init_pose, diag(prior_sigmas)^2)            tight: the map frame is the initial pose
    odometry  between(x_a, x_b) = T_1 ... T_n Exp(e),  the steps' motions T_i = Pose2(fwd, 0, ang) since x_a
              motion.move is x' = x (+) Pose2(fwd + v_fwd, 0, ang + v_ang) exactly, so one step's noise in the
              Pose2 tangent space at T is v_T = J v,  J = d Log(T(u)^-1 T(u + v)) / dv at v = 0
                = [[cos ang, 0], [-sin ang, 0], [0, 1]],
              Sigma_T = J V J^T + diag(odom_floor^2) (the floor makes it positive definite: J V J^T has rank 2,
              the vehicle cannot move sideways); composed, e = sum_i Ad(T_i+1 ... T_n)^-1 v_i, its covariance
              accumulated step by step as C <- Ad(T^-1) C Ad(T^-1)^T + Sigma_T (the same Gaussian the
              per-step chain of factors gives, to first order)
    reading   BearingRangeFactor2D(x_k, l_j): (beta, r) = (bearing, range) of l_j from x_k + w,  w ~ N(0, W),
              with a robust noise model (``robust``: gtsam's Huber or Cauchy M-estimator, threshold
              ``robust_k`` sigmas): a reading far from the graph's answer pulls linearly, not quadratically

Why keyframes: odometry alone adds no information the composition does not have, and one pose per step
made the graph of a 740 s MRCLAM log 40,000 poses long (347 s for 38,000 steps). It also broke Cholesky:
each step's factor holds the pose sideways with the sigma ``odom_floor`` (1e-4 m, information 1e8), and
thousands of such nearly rigid 1-2 mm steps in a row made iSAM2's system numerically indeterminate
(MRCLAM Dataset 6, robot 3: "Indeterminate linear system ... near x10053" with factorization cholesky; the
same chain factorised with a floor of 1e-3 m). A composed factor's sideways sigma grows with the heading
noise over its steps, so the system stays well conditioned (robot 3 runs on Cholesky throughout).
Between keyframes the newest pose is the composed prediction and its covariance the EKF-propagated one;
a stop command (:func:`~lmsim_zenoh.core.motion.is_stop`) moves nothing, and the readings of a step with
no motion since the last keyframe attach to it.

Outliers: before its factor is added, a reading of a known landmark passes the chi-square
``outlier_gate`` (:mod:`~lmsim_zenoh.filters.gating`) with S = Hx P_pose Hx^T + Hl P_l Hl^T + W from the
current marginals; the ``readmit``-th gated reading in a row (two landmarks or more) is added after all.

New keyframes are initialised with the composed motion, new landmarks by the inverse observation from
that prediction. Each step with readings is one ``ISAM2.update`` (with ``relinearize_threshold`` /
``relinearize_skip``). With ``factorization="auto"`` iSAM2 runs Cholesky and, if it ever reports an
indeterminant system (a sparse early graph), is rebuilt once from all factors with QR and stays on QR.

Estimate per step: the current pose and landmark means (MAP given all data so
far) and their marginal covariances, in the world frame like
:class:`~lmsim_zenoh.filters.ekf_slam.EkfSlam`: gtsam's Pose2 covariance is in
the body frame (retract x Exp(d)), so it is rotated, Sigma_w = A Sigma A^T,
A = blockdiag(R(theta), 1). Landmark marginals are recomputed every
``marginals_every`` steps (and whenever a landmark is new); between recomputes
the last ones are published. The pose marginal is computed every keyframe (it is
cheap: the newest pose sits at the root of the Bayes tree), so NEES stays
meaningful; with ``pose_marginal="propagate"`` it is computed with the landmark
marginals only, and in between propagated from the last one with the EKF
prediction P' = F P F^T + G V G^T through the executed commands (conservative:
it ignores the readings since).

:meth:`smoothed_trajectory` returns the smoothed poses of all steps so far: the batch MAP solution of
the keyframes (Levenberg-Marquardt on all factors, started from iSAM2's estimate, which is only
relinearised where a variable moved more than ``relinearize_threshold``), and between keyframes a and b
the steps' composed motion from x_a corrected by the mismatch at x_b, d = Log((x_a T_ab)^-1 x_b), as the
odometry's random walk distributes it: step i gets E[e_i | e_b = d] = C_i Ad(T_ib^-1)^T C_b^-1 d (C_i the
covariance accumulated to step i, the one ``predict`` builds; a Gaussian bridge, 0 at x_a and d at x_b).
Real data goes tens of seconds between sightings (MRCLAM Dataset 6 robot 4, up to 78 s: 0.401 m smoothed ATE with the
mismatch spread in proportion to the steps, 0.314 m bridged); on the simulator's tours, which see landmarks
nearly every step, the two differ by less than 2 mm. Association: known ids only (a -1 id raises
``ValueError``; use ukf_slam or ekf_slam with association="nearest").

Cost: iSAM2 updates only the cliques touched by the new factors (amortised
near-constant per step on exploration, more on loop closures); the marginals
cost O(n) Bayes-tree queries every ``marginals_every`` steps.
"""

from __future__ import annotations

import importlib.util
import math
import sys
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

import numpy as np

from lmsim_zenoh.core import motion, sensing
from lmsim_zenoh.core.geometry import wrap_angle
from lmsim_zenoh.filters.base import Estimate, Filter, as_readings
from lmsim_zenoh.filters.gating import GATE_HELP, OUTLIER_GATE, READMIT, READMIT_HELP, OutlierGate, mahalanobis2


def _lazy_module(name: str) -> ModuleType:
    """``name`` imported on first use (the stdlib's LazyLoader): every lmsim process imports the filter
    registry for its declared options, and only a graph_slam filter needs gtsam's 0.2 s and its memory."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.find_spec(name)
    if spec is None or spec.loader is None:
        raise ImportError(f"graph_slam needs the {name} package (pip install {name})")
    spec.loader = importlib.util.LazyLoader(spec.loader)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


gtsam = _lazy_module("gtsam")


ZERO3 = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


def X(k: int) -> int:
    return gtsam.symbol("x", k)


def L(j: int) -> int:
    return gtsam.symbol("l", j)


def odometry_covariance(ang: float, V: np.ndarray, floor: float) -> np.ndarray:
    """Covariance of the Pose2 tangent-space noise of the relative motion Pose2(fwd + v_fwd, 0, ang + v_ang)."""
    c, s = np.cos(ang), np.sin(ang)
    J = np.array([[c, 0.0], [-s, 0.0], [0.0, 1.0]])
    S = J @ V @ J.T + floor * floor * np.eye(3)
    return 0.5 * (S + S.T)


def world_pose_cov(theta: float, C: np.ndarray) -> np.ndarray:
    """Body-frame Pose2 tangent covariance -> world-frame (x, y, theta) covariance."""
    c, s = np.cos(theta), np.sin(theta)
    A = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    P = A @ C @ A.T
    return 0.5 * (P + P.T)


class GraphSlam(Filter):
    """Incremental smoothing and mapping (iSAM2) with known landmark ids (see the module docstring)."""

    name = "graph_slam"
    smooths = True

    @dataclass(frozen=True)
    class Options:
        odom_floor: float = field(default=1e-4, metadata={
            "help": "std dev (m, rad) added to each odometry axis so its covariance is positive definite"})
        relinearize_threshold: float = field(default=0.05, metadata={
            "help": "iSAM2: relinearise a variable whose update exceeds this"})
        relinearize_skip: int = field(default=1, metadata={"help": "iSAM2: check relinearisation every k updates"})
        factorization: str = field(default="auto", metadata={
            "help": "iSAM2 factorization (auto: Cholesky, QR once Cholesky fails)",
            "choices": ("auto", "cholesky", "qr")})
        marginals_every: int = field(default=10, metadata={
            "help": "recompute the landmark marginal covariances every k steps"})
        pose_marginal: str = field(default="every", metadata={
            "help": "pose covariance: the iSAM2 marginal every step, or propagated between marginal steps",
            "choices": ("every", "propagate")})
        robust: str = field(default="huber", metadata={
            "help": "noise model of the landmark readings: Gaussian with a Huber or Cauchy M-estimator "
                    "(gtsam.noiseModel.Robust), or none (plain Gaussian)", "choices": ("huber", "cauchy", "none")})
        robust_k: float = field(default=3.0, metadata={
            "help": "the M-estimator's threshold / scale, in standard deviations of the whitened reading error"})
        outlier_gate: float = field(default=OUTLIER_GATE, metadata={"help": GATE_HELP})
        readmit: int = field(default=READMIT, metadata={"help": READMIT_HELP})

    def __init__(self, init_pose, V, W, options: GraphSlam.Options | None = None, *,
                 prior_sigmas: tuple[float, float, float] = (1e-6, 1e-6, 1e-6), **given: Any) -> None:
        super().__init__(init_pose, V, W, options, **given)
        o = self.options
        prior_sigmas = tuple(float(s) for s in prior_sigmas)
        if len(prior_sigmas) != 3 or min(prior_sigmas) <= 0:
            raise ValueError("prior_sigmas must be 3 positive std devs")
        if o.odom_floor <= 0 or o.relinearize_threshold < 0 or o.relinearize_skip < 1 or o.marginals_every < 1:
            raise ValueError("odom_floor > 0, relinearize_threshold >= 0, relinearize_skip >= 1, "
                             "marginals_every >= 1 required")
        if o.factorization not in ("auto", "cholesky", "qr"):
            raise ValueError(f"factorization must be auto, cholesky or qr, got {o.factorization!r}")
        if o.robust not in ("huber", "cauchy", "none") or not o.robust_k > 0:
            raise ValueError(f"robust must be huber, cauchy or none and robust_k > 0, got {o.robust!r}, {o.robust_k!r}")
        if o.pose_marginal not in ("every", "propagate"):
            raise ValueError(f"pose_marginal must be 'every' or 'propagate', got {o.pose_marginal!r}")
        self.odom_floor = float(o.odom_floor)
        self.marginals_every = int(o.marginals_every)
        self.pose_marginal = o.pose_marginal
        self._qr = o.factorization == "qr"
        self._auto = o.factorization == "auto"
        self._relin = (float(o.relinearize_threshold), int(o.relinearize_skip))
        self.isam = self._new_isam()
        # W is (range, bearing); BearingRangeFactor2D measures (bearing, range).
        self._meas_noise = gtsam.noiseModel.Gaussian.Covariance(self.W[::-1, ::-1].copy())
        if o.robust != "none":
            est = (gtsam.noiseModel.mEstimator.Huber if o.robust == "huber" else gtsam.noiseModel.mEstimator.Cauchy)
            self._meas_noise = gtsam.noiseModel.Robust.Create(est.Create(float(o.robust_k)), self._meas_noise)
        self.outliers = OutlierGate(float(o.outlier_gate), int(o.readmit))
        self._factors = gtsam.NonlinearFactorGraph()  # every factor, for a rebuild with QR
        self._graph = gtsam.NonlinearFactorGraph()  # pending: added to iSAM2 at the next update()
        self._values = gtsam.Values()
        self._k = 0  # index of the newest pose
        self._pose = gtsam.Pose2(*self.init_pose)  # estimate of the newest pose
        self._graph.add(gtsam.PriorFactorPose2(X(0), self._pose, gtsam.noiseModel.Diagonal.Sigmas(
            np.array(prior_sigmas))))
        self._values.insert(X(0), self._pose)
        # per step (update() call): (keyframe index, the motion since that keyframe, steps since it, the covariance
        # of that motion's tangent-space noise)
        self._step_pose: list[tuple[int, Any, int, tuple]] = []
        self._key_motion: list[tuple[Any, int, tuple]] = []  # per keyframe k >= 1: (motion from k - 1, steps, cov)
        self._acc = gtsam.Pose2()  # the motion since the newest keyframe,
        self._acc_cov = ZERO3  # the covariance of its tangent-space noise (rows of floats),
        self._V_fl = (float(self.V[0, 0]), float(self.V[0, 1]), float(self.V[1, 1]))
        self._acc_steps = 0  # and the steps it took
        self._lm_ids: list[int] = []  # landmark ids in order of first sight
        self._lm_index: dict[int, int] = {}  # landmark id -> its row in _lm_xy, _lm_cov
        self._order = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))  # estimate(): rows, ids in id order
        self._lm_xy = np.zeros((0, 2))
        self._lm_cov = np.zeros((0, 2, 2))
        self._lm_cov_n = 0  # landmarks covered by the last marginals
        self._pose_cov = np.zeros((3, 3))
        self._steps = 0
        self._init = gtsam.Values()  # every initial guess, for a rebuild with QR

    def _new_isam(self) -> gtsam.ISAM2:
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(self._relin[0])
        p.relinearizeSkip = self._relin[1]
        if self._qr:
            p.setFactorization("QR")
        return gtsam.ISAM2(p)

    # ------------------------------------------------------------------ filter interface

    def predict(self, fwd: float, ang: float) -> None:
        if motion.is_stop(fwd, ang):
            return  # the vehicle stood still: same pose, no factor
        fwd, ang = float(fwd), float(ang)
        T = gtsam.Pose2(fwd, 0.0, ang)
        # The motion since the newest keyframe pose, and the covariance of its tangent-space noise: with
        # A Exp(e_A) T Exp(e_T) = A T Exp(Ad(T^-1) e_A + e_T), C <- Ad(T^-1) C Ad(T^-1)^T + Sigma_T, where
        # Ad(T^-1) = [[c, s, s fwd], [-s, c, c fwd], [0, 0, 1]] (c, s of ang). In Python floats: numpy's
        # per-call cost on 3x3 matrices was most of a step.
        c, s = math.cos(ang), math.sin(ang)
        (a00, a01, a02), (_, a11, a12), (_, _, a22) = self._acc_cov
        u0, u1 = s * fwd, c * fwd
        # R = Ad C (rows), then R Ad^T; C symmetric
        r00, r01, r02 = c * a00 + s * a01 + u0 * a02, c * a01 + s * a11 + u0 * a12, c * a02 + s * a12 + u0 * a22
        r10, r11, r12 = -s * a00 + c * a01 + u1 * a02, -s * a01 + c * a11 + u1 * a12, -s * a02 + c * a12 + u1 * a22
        v00, v01, v11 = self._V_fl
        f2 = self.odom_floor * self.odom_floor
        # Sigma_T = J V J^T + floor^2 I, J = [[c, 0], [-s, 0], [0, 1]] (odometry_covariance)
        b00 = c * r00 + s * r01 + u0 * r02 + c * c * v00 + f2
        b01 = -s * r00 + c * r01 + u1 * r02 - c * s * v00
        b02 = r02 + c * v01
        b11 = -s * r10 + c * r11 + u1 * r12 + s * s * v00 + f2
        b12 = r12 - s * v01
        b22 = a22 + v11 + f2
        self._acc_cov = ((b00, b01, b02), (b01, b11, b12), (b02, b12, b22))
        self._acc = self._acc.compose(T)
        self._acc_steps += 1
        th = self._pose.theta()
        self._pose = self._pose.compose(T)
        # the propagated covariance, replaced by the marginal at the next keyframe
        self._pose_cov = motion.pose_cov_step(self._pose_cov, self.V, fwd, math.cos(th), math.sin(th))

    def _keyframe(self) -> None:
        """A pose variable for the newest pose: the odometry since the last one becomes one between factor."""
        if self._acc_steps == 0:
            return  # no motion since the last keyframe: the readings attach to it
        k = self._k
        self._graph.add(gtsam.BetweenFactorPose2(X(k), X(k + 1), self._acc,
                                                 gtsam.noiseModel.Gaussian.Covariance(np.array(self._acc_cov))))
        self._values.insert(X(k + 1), self._pose)
        self._key_motion.append((self._acc, self._acc_steps, self._acc_cov))
        self._k = k + 1
        self._acc, self._acc_cov, self._acc_steps = gtsam.Pose2(), ZERO3, 0

    def update(self, ids: np.ndarray, ranges: np.ndarray, bearings: np.ndarray) -> None:
        ids, ranges, bearings = as_readings(ids, ranges, bearings)
        if ids.size and ids.min() < 0:
            raise ValueError("graph_slam needs landmark ids; got id -1 (use ukf_slam/ekf_slam association='nearest')")
        self._steps += 1
        use = self._screen(ids, ranges, bearings)
        if not use.any():
            # Odometry alone tells the graph nothing the prediction does not: the newest pose is the composed one
            # and its covariance the propagated one (predict); the motion goes in with the next readings.
            self._step_pose.append((self._k, self._acc, self._acc_steps, self._acc_cov))
            return
        self._keyframe()
        self._step_pose.append((self._k, gtsam.Pose2(), 0, ZERO3))
        xk = X(self._k)
        pose = np.array([self._pose.x(), self._pose.y(), self._pose.theta()])
        new = False
        for j, r, b in zip(ids[use].tolist(), ranges[use].tolist(), bearings[use].tolist(), strict=True):
            self._graph.add(gtsam.BearingRangeFactor2D(xk, L(j), gtsam.Rot2(b), r, self._meas_noise))
            if j not in self._lm_index:
                self._lm_index[j] = len(self._lm_ids)
                self._lm_ids.append(j)
                self._values.insert(L(j), gtsam.Point2(*sensing.inverse(pose, r, b)))
                new = True
        self._solve()
        try:
            self._read_back(xk, new)
        except RuntimeError:  # Cholesky may fail in the marginals' queries too: same remedy as in _solve
            if not self._auto or self._qr:
                raise
            self._rebuild_qr()
            self._read_back(xk, new)

    def _read_back(self, xk: int, new: bool) -> None:
        """The newest pose, the landmarks and (when due) their marginal covariances from iSAM2."""
        self._pose = self.isam.calculateEstimatePose2(xk)
        self._lm_xy = np.array([self.isam.calculateEstimatePoint2(L(j)) for j in self._lm_ids]).reshape(-1, 2)
        refresh = new or self._steps % self.marginals_every == 0
        if refresh:
            self._lm_cov = np.array([self.isam.marginalCovariance(L(j)) for j in self._lm_ids]).reshape(-1, 2, 2)
            self._lm_cov = 0.5 * (self._lm_cov + self._lm_cov.transpose(0, 2, 1))
        if refresh or self.pose_marginal == "every":
            self._pose_cov = world_pose_cov(self._pose.theta(), self.isam.marginalCovariance(xk))

    def _screen(self, ids: np.ndarray, ranges: np.ndarray, bearings: np.ndarray) -> np.ndarray:
        """Mask of the readings that pass the outlier gate (:mod:`~lmsim_zenoh.filters.gating`): the innovation
        against the predicted pose and the landmark's estimate, S = Hx P_pose Hx^T + Hl P_l Hl^T + W with the
        current marginals (their correlation left out). A landmark's first reading is not tested; a
        re-admitted reading is simply added (the robust noise model bounds its pull, and the graph needs no
        covariance inflation to come back: it re-solves with all the data)."""
        if ids.size == 0:
            return np.zeros(0, dtype=bool)
        use = np.ones(ids.size, dtype=bool)
        if not math.isfinite(self.outliers.gate):
            return use
        k = np.array([self._lm_index.get(j, -1) for j in ids.tolist()], dtype=np.int64)
        seen = np.flatnonzero(k >= 0)
        if seen.size == 0:
            return use
        pose = np.array([self._pose.x(), self._pose.y(), self._pose.theta()])
        zhat, Hx, Hl = sensing.observation_jacobians_many(pose, self._lm_xy[k[seen]])
        S = Hx @ self._pose_cov @ Hx.transpose(0, 2, 1) + Hl @ self._lm_cov[k[seen]] @ Hl.transpose(0, 2, 1) + self.W
        nu = np.stack([ranges[seen] - zhat[:, 0], wrap_angle(bearings[seen] - zhat[:, 1])], axis=1)
        ok, _ = self.outliers.screen(ids[seen], mahalanobis2(nu, S))
        use[seen] = ok
        return use

    def _solve(self) -> None:
        graph, values = self._graph, self._values
        self._graph, self._values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        self._factors.push_back(graph)
        self._init.insert(values)
        try:
            self.isam.update(graph, values)
        except RuntimeError:
            if not self._auto or self._qr:
                raise
            self._rebuild_qr()

    def _rebuild_qr(self) -> None:
        """Cholesky found the system indeterminant: rebuild on QR from all factors and initial guesses."""
        self._qr = True
        self.isam = self._new_isam()
        self.isam.update(self._factors, self._init)
        for _ in range(3):
            self.isam.update()  # a few more Gauss-Newton steps from the dead-reckoned guesses

    def estimate(self) -> Estimate:
        if len(self._order[1]) != len(self._lm_ids):  # landmarks were added: their id order moved
            ids = np.array(self._lm_ids, dtype=np.int64)
            order = np.argsort(ids, kind="stable")
            self._order = (order, ids[order])
        order, ids = self._order
        return Estimate(np.array([self._pose.x(), self._pose.y(), self._pose.theta()]), self._pose_cov.copy(),
                        ids.copy(), self._lm_xy[order], self._lm_cov[order], "truth", self.outliers.stats())

    # ------------------------------------------------------------------ smoothing

    def smoothed_trajectory(self, refine: bool = True) -> np.ndarray:
        """(steps x 3) smoothed poses (x, y, theta) of steps 1..N (a stop step repeats the pose before it).

        With ``refine`` the batch solution: Levenberg-Marquardt on all factors, started from iSAM2's
        estimate (a few iterations: iSAM2 is close; iSAM2 itself is left as it is); else iSAM2's estimate.
        """
        if not self._step_pose:
            return np.zeros((0, 3))
        if self._graph.size():  # factors not yet in iSAM2
            self._solve()
        est = self.isam.calculateEstimate()
        if refine:
            params = gtsam.LevenbergMarquardtParams()
            params.setRelativeErrorTol(1e-9)  # converged, not stopped early: the answer must not depend on the start
            est = gtsam.LevenbergMarquardtOptimizer(self._factors, est, params).optimize()
        keys = [est.atPose2(X(k)) for k in range(self._k + 1)]
        # Between keyframes a and b the steps are the odometry from a, corrected by the mismatch at b,
        # d = Log((K_a T_ab)^-1 K_b), as the odometry's random walk says: step i's error e_i (covariance C_i) and
        # the end's, e_b = Ad(T_ib^-1) e_i + (the later steps' noise), are jointly Gaussian, so given e_b = d
        # step i's is E[e_i | d] = C_i Ad(T_ib^-1)^T C_b^-1 d (a Gaussian bridge: 0 at a, d at b; a heading
        # error early in a long stretch moves the positions after it, where a spread in proportion to the
        # steps would not), and the pose K_a T_ai Exp(E[e_i | d]).
        gain = [np.linalg.solve(np.array(C), gtsam.Pose2.Logmap(keys[a].compose(T).between(keys[a + 1])))
                for a, (T, _, C) in enumerate(self._key_motion)]  # C_b^-1 d
        out = np.empty((len(self._step_pose), 3))
        for s, (a, T, i, C) in enumerate(self._step_pose):
            p = keys[a]
            if i:
                p = p.compose(T)
                if a < len(gain):
                    ad = T.inverse().compose(self._key_motion[a][0]).inverse().AdjointMap()  # Ad(T_ib^-1)
                    p = p.compose(gtsam.Pose2.Expmap(np.array(C) @ (ad.T @ gain[a])))
            out[s] = (p.x(), p.y(), p.theta())
        return out
