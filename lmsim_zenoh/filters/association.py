"""Data association helpers for hidden landmark ids.

* :func:`gated_nearest` - the pipeline every associating filter uses: innovations
  of each reading against each candidate's predicted reading (bearing wrapped),
  squared Mahalanobis distances with the candidates' innovation covariances S,
  then :func:`greedy_assign` (and optionally :func:`drop_ambiguous`).
* :func:`in_reach` - the range prefilter: the candidates within reach of a step's readings.

* :func:`greedy_assign` - mutually exclusive gated nearest neighbour: all
  (detection, landmark) pairs inside the chi-square gate are taken in order of
  increasing Mahalanobis distance, each detection and each landmark at most once.
* :class:`CandidateTracker` - detections that match no landmark become
  *candidates* (a world position and its covariance). A candidate is promoted
  to a landmark on its ``confirm``-th sighting; one not seen for ``ttl`` update
  steps expires, so a one-off outlier never becomes a phantom landmark.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from lmsim_zenoh.core import sensing
from lmsim_zenoh.core.geometry import wrap_angle
from lmsim_zenoh.filters import gating

CHI2_2DOF_99 = 9.21  # 99% gate for a 2-D innovation


def mahalanobis2(nu: np.ndarray, S: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distances nu^T S^-1 nu; ``nu`` (..., 2), ``S`` (..., 2, 2) broadcastable."""
    nu, S = np.asarray(nu, dtype=float), np.asarray(S, dtype=float)
    shape = np.broadcast_shapes(nu.shape[:-1], S.shape[:-2])
    nu = np.broadcast_to(nu, (*shape, 2))
    sol = np.linalg.solve(np.broadcast_to(S, (*shape, 2, 2)), nu[..., None])[..., 0]
    return np.einsum("...i,...i->...", nu, sol)


class SlamAssociation:
    """The association steps of a joint SLAM filter (EKF and UKF alike).

    * known ids (:meth:`_update_known`): readings of landmarks already in the state are fused in one
      batched update; new ids are then inserted from the updated pose, and further readings of an id
      inserted in this step are fused in a second batched update;
    * nearest neighbour (:meth:`_update_nearest`): :func:`gated_nearest` with ambiguity rejection; a
      reading farther than ``new_gate`` from every landmark enters as a tentative landmark (id -1),
      confirmed on its ``confirm``-th sighting, pruned after ``candidate_ttl`` unseen steps.

    The filter provides ``_slot`` (id -> state slot), ``_batch_update(slots, ranges, bearings)``,
    ``_insert(ids, ranges, bearings)``, ``_predicted_readings(slots)``, ``_prune_tentative()``,
    ``_pose_and_landmarks()``, ``_pose_block()``, the bookkeeping arrays ``_ids``, ``_hits``, ``_last_seen``
    and ``outliers`` (an :class:`~lmsim_zenoh.filters.gating.OutlierGate`: with known ids, readings of landmarks
    already in the state pass it before the update; a landmark's first reading has nothing to be tested against).
    """

    _slot: dict[int, int]
    _ids: np.ndarray
    _hits: np.ndarray
    _last_seen: np.ndarray
    _steps: int
    _next_id: int
    gate: float
    new_gate: float
    ambiguity: float
    confirm: int
    prefilter_margin: float
    outliers: gating.OutlierGate

    def _update_known(self, ids: np.ndarray, ranges: np.ndarray, bearings: np.ndarray) -> None:
        ids_l = ids.tolist()
        if ids_l and min(ids_l) < 0:
            raise ValueError("association='known' needs landmark ids; got id -1 (use association='nearest')")
        slot_of = self._slot
        slots_l = [slot_of.get(i, -1) for i in ids_l]
        if -1 not in slots_l:  # every landmark already in the state: the usual step, without masks
            slots = np.array(slots_l, dtype=np.int64)
            ok = self._screen(ids, slots, ranges, bearings)
            if ok is None:
                self._batch_update(slots, ranges, bearings)
            else:
                self._batch_update(slots[ok], ranges[ok], bearings[ok])
            return
        slots = np.array(slots_l, dtype=np.int64)
        known = np.flatnonzero(slots >= 0)
        ok = self._screen(ids[known], slots[known], ranges[known], bearings[known])
        if ok is not None:
            known = known[ok]
        self._batch_update(slots[known], ranges[known], bearings[known])
        new_idx = np.flatnonzero(slots < 0)
        if new_idx.size == 0:
            return
        _, first = np.unique(ids[new_idx], return_index=True)
        first = np.sort(new_idx[first])
        self._insert(ids[first], ranges[first], bearings[first])
        again = np.setdiff1d(new_idx, first)  # further readings of an id inserted in this step
        if again.size:
            self._batch_update(np.array([self._slot[int(i)] for i in ids[again]], dtype=np.int64),
                               ranges[again], bearings[again])

    def _screen(self, ids: np.ndarray, slots: np.ndarray, ranges: np.ndarray,
                bearings: np.ndarray) -> np.ndarray | None:
        """The outlier gate (:mod:`~lmsim_zenoh.filters.gating`) over readings of landmarks in the state: None
        when every reading is used, else the mask of those used; a re-admitted reading first inflates the
        pose covariance (``_pose_block()``, scaled in place) to fit it."""
        if ids.size == 0 or not math.isfinite(self.outliers.gate):
            return None
        zhat, S = self._predicted_readings(slots)
        nu = np.stack([ranges - zhat[:, 0], wrap_angle(bearings - zhat[:, 1])], axis=1)
        use, back = self.outliers.screen(ids, gating.mahalanobis2(nu, S))
        if back.any():
            pose, lms = self._pose_and_landmarks()
            Pxx = self._pose_block()
            _, Hx, _ = sensing.observation_jacobians_many(pose, lms[slots[back]])
            Sx = Hx @ Pxx @ Hx.transpose(0, 2, 1)
            alpha = max(gating.inflation(n, s, sx, self.outliers.gate) for n, s, sx in zip(nu[back], S[back], Sx,
                                                                                          strict=True))
            Pxx *= alpha
        return None if use.all() else use

    def _update_nearest(self, ranges: np.ndarray, bearings: np.ndarray) -> None:
        m = ranges.size
        if m == 0:
            return
        match = np.full(m, -1, dtype=np.int64)
        near = np.zeros(m, dtype=bool)  # inside new_gate of some landmark
        pose, lms = self._pose_and_landmarks()
        cand = in_reach(pose, lms, ranges, self.prefilter_margin)
        if cand.size:
            zhat, S = self._predicted_readings(cand)
            a, d2 = gated_nearest(ranges, bearings, zhat, S, self.gate, self.ambiguity)
            match[a >= 0] = cand[a[a >= 0]]
            near = d2.min(axis=1) < self.new_gate
        hit = match >= 0
        self._batch_update(match[hit], ranges[hit], bearings[hit])
        self._sighted(match[hit])
        free = np.flatnonzero(~hit & ~near)
        if free.size:
            first = len(lms)
            self._insert(np.full(free.size, -1, dtype=np.int64), ranges[free], bearings[free])
            self._sighted(np.arange(first, first + free.size))
        self._prune_tentative()

    def _sighted(self, slots: np.ndarray) -> None:
        """Count sightings; a tentative landmark seen ``confirm`` times gets its public id."""
        self._hits[slots] += 1
        self._last_seen[slots] = self._steps
        for s in slots[(self._ids[slots] < 0) & (self._hits[slots] >= self.confirm)]:
            self._ids[s] = self._next_id
            self._next_id += 1

    def _pose_and_landmarks(self) -> tuple[np.ndarray, np.ndarray]:
        """The pose mean (3,) and the landmark means (n, 2) in slot order."""
        raise NotImplementedError

    def _batch_update(self, slots: np.ndarray, ranges: np.ndarray, bearings: np.ndarray) -> None:
        raise NotImplementedError

    def _pose_block(self) -> np.ndarray:
        """A writable view of the 3x3 pose block of the joint covariance."""
        raise NotImplementedError

    def _insert(self, ids: np.ndarray, ranges: np.ndarray, bearings: np.ndarray) -> None:
        raise NotImplementedError

    def _predicted_readings(self, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def _prune_tentative(self) -> None:
        raise NotImplementedError


def in_reach(pose: np.ndarray, xy: np.ndarray, ranges: np.ndarray, margin: float) -> np.ndarray:
    """Indices of the rows of ``xy`` within ``max(ranges) + margin`` of ``pose`` (the only ones worth testing)."""
    if ranges.size == 0 or xy.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    reach = float(ranges.max()) + margin
    return np.flatnonzero(np.sum((xy - pose[:2]) ** 2, axis=1) <= reach * reach)


def gated_nearest(ranges: np.ndarray, bearings: np.ndarray, zhat: np.ndarray, S: np.ndarray, gate: float,
                  ambiguity: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Gated, mutually exclusive nearest-neighbour association of m readings to c candidates.

    ``zhat`` (c, 2) are the candidates' predicted (range, bearing), ``S`` (c, 2, 2) their
    innovation covariances. Returns (candidate index of each reading or -1, the (m, c) squared
    Mahalanobis distances). With ``ambiguity``, matches with a close rival are dropped
    (:func:`drop_ambiguous`).
    """
    nu = np.stack([ranges, bearings], axis=1)[:, None, :] - zhat[None]
    nu[..., 1] = wrap_angle(nu[..., 1])
    d2 = mahalanobis2(nu, S[None])
    a = greedy_assign(d2, gate)
    if ambiguity is not None:
        a = drop_ambiguous(d2, a, gate, ambiguity)
    return a, d2


def greedy_assign(d2: np.ndarray, gate: float) -> np.ndarray:
    """Column assigned to each row of the (m x c) distance matrix ``d2``, or -1; pairs must be < gate."""
    m = d2.shape[0]
    out = np.full(m, -1, dtype=np.int64)
    if d2.size == 0:
        return out
    ii, jj = np.nonzero(d2 < gate)
    used = np.zeros(d2.shape[1], dtype=bool)
    for k in np.argsort(d2[ii, jj], kind="stable"):
        i, j = ii[k], jj[k]
        if out[i] < 0 and not used[j]:
            out[i] = j
            used[j] = True
    return out


def drop_ambiguous(d2: np.ndarray, assigned: np.ndarray, gate: float, margin: float) -> np.ndarray:
    """Unassign rows whose match has a rival: another column inside the gate, not taken by another
    row, and less than ``margin`` farther than the match. Returns a new assignment array."""
    out = assigned.copy()
    taken = np.zeros(d2.shape[1], dtype=bool)
    taken[assigned[assigned >= 0]] = True
    for i in np.flatnonzero(assigned >= 0):
        j = assigned[i]
        rivals = d2[i][~taken]
        if rivals.size and rivals.min() < gate and rivals.min() - d2[i, j] < margin:
            out[i] = -1
    return out


@dataclass
class CandidateTracker:
    """Tentative landmarks waiting for confirmation (see the module docstring)."""

    gate: float = CHI2_2DOF_99
    confirm: int = 3
    ttl: int = 10
    xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    cov: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)))
    hits: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    last_seen: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __len__(self) -> int:
        return int(self.hits.shape[0])

    def observe(self, step: int, points: np.ndarray, covs: np.ndarray) -> np.ndarray:
        """Match this step's unassociated detections (world ``points`` (k,2), ``covs`` (k,2,2)).

        Returns a boolean mask of the detections whose candidate is confirmed now;
        confirmed candidates leave the tracker (the caller inserts them as landmarks).
        """
        keep = step - self.last_seen <= self.ttl
        self._select(keep)
        k = points.shape[0]
        confirmed = np.zeros(k, dtype=bool)
        if k == 0:
            return confirmed
        if len(self):
            d2 = mahalanobis2(points[:, None, :] - self.xy[None], covs[:, None] + self.cov[None])
            match = greedy_assign(d2, self.gate)
        else:
            match = np.full(k, -1, dtype=np.int64)
        hit = match >= 0
        j = match[hit]
        self.hits[j] += 1
        self.xy[j] = points[hit]
        self.cov[j] = covs[hit]
        self.last_seen[j] = step
        new = ~hit
        self.xy = np.concatenate([self.xy, points[new]])
        self.cov = np.concatenate([self.cov, covs[new]])
        self.hits = np.concatenate([self.hits, np.ones(int(new.sum()), dtype=np.int64)])
        self.last_seen = np.concatenate([self.last_seen, np.full(int(new.sum()), step, dtype=np.int64)])
        slot = match.copy()
        slot[new] = len(self) - int(new.sum()) + np.arange(int(new.sum()))
        done = self.hits[slot] >= self.confirm
        confirmed[done] = True
        drop = np.zeros(len(self), dtype=bool)
        drop[slot[done]] = True
        self._select(~drop)
        return confirmed

    def _select(self, mask: np.ndarray) -> None:
        self.xy, self.cov = self.xy[mask], self.cov[mask]
        self.hits, self.last_seen = self.hits[mask], self.last_seen[mask]
