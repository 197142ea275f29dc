"""Graph SLAM on gtsam: a pose graph with landmarks, solved incrementally by iSAM2.

Variables: one Pose2 x_k per executed (non-stop) command, x_0 the initial pose;
one Point2 l_j per landmark id. Factors:

    prior     x_0 ~ N(init_pose, diag(prior_sigmas)^2)            tight: the map frame is the initial pose
    odometry  between(x_k, x_k+1) = T(u) Exp(v_T),  T(u) = Pose2(fwd, 0, ang)
              motion.move is x' = x (+) Pose2(fwd + v_fwd, 0, ang + v_ang) exactly, so the noise in the
              Pose2 tangent space at T(u) is v_T = J v,  J = d Log(T(u)^-1 T(u + v)) / dv at v = 0
                = [[cos ang, 0], [-sin ang, 0], [0, 1]],
              Sigma = J V J^T + diag(odom_floor^2): the floor makes it positive definite (J V J^T has
              rank 2: the vehicle cannot move sideways)
    reading   BearingRangeFactor2D(x_k, l_j): (beta, r) = (bearing, range) of l_j from x_k + w,  w ~ N(0, W)

A stop command (:func:`~lmsim_zenoh.core.motion.is_stop`) adds no pose: the
vehicle stood still, so the step's readings attach to the previous pose. New
poses are initialised by composing the last estimate with T(u), new landmarks
by the inverse observation from that prediction. Each step is one
``ISAM2.update`` (with ``relinearize_threshold`` / ``relinearize_skip``). With
``factorization="auto"`` iSAM2 runs Cholesky and, if it ever reports an
indeterminant system (a sparse early graph), is rebuilt once from all factors
with QR and stays on QR.

Estimate per step: the current pose and landmark means (MAP given all data so
far) and their marginal covariances, in the world frame like
:class:`~lmsim_zenoh.filters.ekf_slam.EkfSlam`: gtsam's Pose2 covariance is in
the body frame (retract x Exp(d)), so it is rotated, Sigma_w = A Sigma A^T,
A = blockdiag(R(theta), 1). Landmark marginals are recomputed every
``marginals_every`` steps (and whenever a landmark is new); between recomputes
the last ones are published. The pose marginal is computed every step (it is
cheap: the newest pose sits at the root of the Bayes tree), so NEES stays
meaningful; with ``pose_marginal="propagate"`` it is computed with the landmark
marginals only, and in between propagated from the last one with the EKF
prediction P' = F P F^T + G V G^T through the executed commands (conservative:
it ignores the readings since).

:meth:`smoothed_trajectory` returns the smoothed poses of all steps so far: the
batch MAP solution (Levenberg-Marquardt on all factors, started from iSAM2's
estimate, which is only relinearised where a variable moved more than
``relinearize_threshold``). Association: known ids only (a -1 id raises
``ValueError``; use ukf_slam or ekf_slam with association="nearest").

Cost: iSAM2 updates only the cliques touched by the new factors (amortised
near-constant per step on exploration, more on loop closures); the marginals
cost O(n) Bayes-tree queries every ``marginals_every`` steps.
"""

from __future__ import annotations

import importlib.util
import sys
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

import numpy as np

from lmsim_zenoh.core import motion, sensing
from lmsim_zenoh.filters.base import Estimate, Filter, as_readings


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
        self._factors = gtsam.NonlinearFactorGraph()  # every factor, for a rebuild with QR
        self._graph = gtsam.NonlinearFactorGraph()  # pending: added to iSAM2 at the next update()
        self._values = gtsam.Values()
        self._k = 0  # index of the newest pose
        self._pose = gtsam.Pose2(*self.init_pose)  # estimate of the newest pose
        self._graph.add(gtsam.PriorFactorPose2(X(0), self._pose, gtsam.noiseModel.Diagonal.Sigmas(
            np.array(prior_sigmas))))
        self._values.insert(X(0), self._pose)
        self._step_pose: list[int] = []  # pose index of each step (update() call)
        self._lm_ids: list[int] = []  # landmark ids in order of first sight
        self._lm_known: set[int] = set()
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
        k = self._k
        T = gtsam.Pose2(float(fwd), 0.0, float(ang))
        noise = gtsam.noiseModel.Gaussian.Covariance(odometry_covariance(ang, self.V, self.odom_floor))
        self._graph.add(gtsam.BetweenFactorPose2(X(k), X(k + 1), T, noise))
        th = self._pose.theta()
        self._pose = self._pose.compose(T)
        self._values.insert(X(k + 1), self._pose)
        self._k = k + 1
        F, G = motion.jacobians(np.array([0.0, 0.0, th]), fwd)
        P = F @ self._pose_cov @ F.T + G @ self.V @ G.T
        self._pose_cov = 0.5 * (P + P.T)  # the propagated covariance, replaced by the marginal below

    def update(self, ids: np.ndarray, ranges: np.ndarray, bearings: np.ndarray) -> None:
        ids, ranges, bearings = as_readings(ids, ranges, bearings)
        if ids.size and ids.min() < 0:
            raise ValueError("graph_slam needs landmark ids; got id -1 (use ukf_slam/ekf_slam association='nearest')")
        self._steps += 1
        self._step_pose.append(self._k)
        xk = X(self._k)
        pose = np.array([self._pose.x(), self._pose.y(), self._pose.theta()])
        new = False
        for j, r, b in zip(ids.tolist(), ranges.tolist(), bearings.tolist(), strict=True):
            self._graph.add(gtsam.BearingRangeFactor2D(xk, L(j), gtsam.Rot2(b), r, self._meas_noise))
            if j not in self._lm_known:
                self._lm_known.add(j)
                self._lm_ids.append(j)
                self._values.insert(L(j), gtsam.Point2(*sensing.inverse(pose, r, b)))
                new = True
        if self._graph.size() == 0:
            return  # a stop without readings: nothing new
        self._solve()
        self._pose = self.isam.calculateEstimatePose2(xk)
        self._lm_xy = np.array([self.isam.calculateEstimatePoint2(L(j)) for j in self._lm_ids]).reshape(-1, 2)
        refresh = new or self._steps % self.marginals_every == 0
        if refresh:
            self._lm_cov = np.array([self.isam.marginalCovariance(L(j)) for j in self._lm_ids]).reshape(-1, 2, 2)
            self._lm_cov = 0.5 * (self._lm_cov + self._lm_cov.transpose(0, 2, 1))
        if refresh or self.pose_marginal == "every":
            self._pose_cov = world_pose_cov(self._pose.theta(), self.isam.marginalCovariance(xk))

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
            # Cholesky found the system indeterminant: rebuild on QR from all factors and initial guesses.
            self._qr = True
            self.isam = self._new_isam()
            self.isam.update(self._factors, self._init)
            for _ in range(3):
                self.isam.update()  # a few more Gauss-Newton steps from the dead-reckoned guesses

    def estimate(self) -> Estimate:
        order = np.argsort(np.array(self._lm_ids, dtype=np.int64), kind="stable")
        return Estimate(np.array([self._pose.x(), self._pose.y(), self._pose.theta()]), self._pose_cov.copy(),
                        np.array(self._lm_ids, dtype=np.int64)[order], self._lm_xy[order].copy(),
                        self._lm_cov[order].copy(), "truth")

    # ------------------------------------------------------------------ smoothing

    def smoothed_trajectory(self, refine: bool = True) -> np.ndarray:
        """(steps x 3) smoothed poses (x, y, theta) of steps 1..N (a stop step repeats the pose before it).

        With ``refine`` the batch solution: Levenberg-Marquardt on all factors, started from iSAM2's
        estimate (a few iterations: iSAM2 is close; iSAM2 itself is left as it is); else iSAM2's estimate.
        """
        if not self._step_pose:
            return np.zeros((0, 3))
        est = self.isam.calculateEstimate()
        if refine:
            est = gtsam.LevenbergMarquardtOptimizer(self._factors, est).optimize()
        poses = {}
        out = np.empty((len(self._step_pose), 3))
        for s, k in enumerate(self._step_pose):
            if k not in poses:
                p = est.atPose2(X(k)) if est.exists(X(k)) else self._values.atPose2(X(k))  # pending pose
                poses[k] = (p.x(), p.y(), p.theta())
            out[s] = poses[k]
        return out
