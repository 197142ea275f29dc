"""The filter interface: one class per estimator, fed one simulator step at a time.

A filter sees exactly what a filter process receives on ``sim/meas``: the
executed (clipped, noise-free) command of the step and that step's detections.
Per step the caller does::

    f.predict(fwd, ang)                  # meas.cmd
    f.update(ids, ranges, bearings)      # meas.ids / ranges / bearings (ids -1 when hidden)
    est = f.estimate()                   # -> filter/state/<name>

Localization filters (``needs_truth_landmarks``) are given the true map once
with :meth:`Filter.set_true_landmarks`; mapping filters (``needs_truth_pose``)
get the step's true pose with :meth:`Filter.set_true_pose` before ``update``.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any, ClassVar

import numpy as np

from lmsim_zenoh.core.config import NoiseProfile
from lmsim_zenoh.wire.protocol import FilterState


@dataclass(frozen=True)
class Estimate:
    """A filter's published state: maps 1:1 onto :class:`~lmsim_zenoh.wire.protocol.FilterState`.

    ``landmark_cov[k]`` is the 2x2 marginal covariance of ``landmarks[k]`` (id ``ids[k]``). ``stats``: the
    filter's counters so far (non-negative integers by name: ``gated``, ``readmitted`` of the outlier gate,
    :mod:`~lmsim_zenoh.filters.gating`), published as the state's optional ``stats``.
    """

    pose: np.ndarray  # (3,)
    pose_cov: np.ndarray  # (3, 3)
    ids: np.ndarray  # (n,) int64
    landmarks: np.ndarray  # (n, 2)
    landmark_cov: np.ndarray  # (n, 2, 2)
    id_source: str = "truth"  # "filter" when the ids are the filter's own (unknown data association)
    stats: Mapping[str, int] | None = None  # counters of the run so far, e.g. {"gated": 3, "readmitted": 1}

    def to_filter_state(self, step: int, t: float, filter_name: str, lost: bool = False,
                        run: str | None = None) -> FilterState:
        return FilterState(step, t, filter_name, self.pose, self.pose_cov, self.ids, self.landmarks,
                           self.landmark_cov, self.id_source, lost, run,
                           dict(self.stats) if self.stats else None)


def noise_covariances(noise: NoiseProfile) -> tuple[np.ndarray, np.ndarray]:
    """(V, W): process-noise covariance of the command and measurement-noise covariance of a reading."""
    return (np.diag([noise.sigma_fwd**2, noise.sigma_ang**2]),
            np.diag([noise.sigma_range**2, noise.sigma_bearing**2]))


def _as_cov(M, what: str) -> np.ndarray:
    M = np.array(M, dtype=float)
    if M.shape != (2, 2) or not np.all(np.isfinite(M)):
        raise ValueError(f"{what} must be a finite 2x2 covariance matrix, got shape {M.shape}")
    if not np.allclose(M, M.T) or np.linalg.eigvalsh(0.5 * (M + M.T)).min() < 0:
        raise ValueError(f"{what} must be symmetric positive semi-definite")
    return 0.5 * (M + M.T)


def as_readings(ids, ranges, bearings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate one step's detections: equal-length 1-D arrays (ids int64, ranges/bearings float)."""
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    ranges = np.asarray(ranges, dtype=float).reshape(-1)
    bearings = np.asarray(bearings, dtype=float).reshape(-1)
    if not len(ids) == len(ranges) == len(bearings):
        raise ValueError(f"ids, ranges, bearings lengths differ: {len(ids)}, {len(ranges)}, {len(bearings)}")
    return ids, ranges, bearings


class Filter(abc.ABC):
    """Base class of every estimator.

    Subclasses set ``name`` (the filter kind, e.g. ``"ekf_slam"``), declare their options in a nested
    frozen dataclass ``Options`` (fields made with :func:`lmsim_zenoh.core.options.opt`: the CLI flags and
    launch-file options of the kind come from it), and implement :meth:`predict`, :meth:`update` and
    :meth:`estimate`. ``V`` is the 2x2 covariance of the command noise (fwd, ang), ``W`` the 2x2
    covariance of a reading's noise (range, bearing).

    Options have their defaults in ``Options`` only: a filter is built with an ``Options`` instance, or
    with some of its fields as keywords (``EkfSlam(pose, V, W, association="nearest")``), or both (the
    keywords replace the instance's fields); the constructor takes them as ``options, **given`` and
    passes both on to ``Filter.__init__``, which sets :attr:`options`. Only constructor arguments that
    are not options (an initial covariance, a capacity) have their own defaults, keyword-only.
    """

    name: ClassVar[str] = ""

    @dataclass(frozen=True)
    class Options:
        """The kind's constructor options (none here)."""

    needs_truth_landmarks: ClassVar[bool] = False  # wants set_true_landmarks() once
    needs_truth_pose: ClassVar[bool] = False  # wants set_true_pose() before every update()
    smooths: ClassVar[bool] = False  # smoothed_trajectory() gives the poses of all steps given all the data

    def __init__(self, init_pose, V, W, options: Filter.Options | None = None, **given: Any) -> None:
        pose = np.array(init_pose, dtype=float).reshape(-1)
        if pose.shape != (3,) or not np.all(np.isfinite(pose)):
            raise ValueError(f"init_pose must be 3 finite numbers (x, y, theta), got {init_pose!r}")
        self.init_pose = pose
        self.V = _as_cov(V, "V")
        self.W = _as_cov(W, "W")
        self.options = self.options_from(options, **given)

    @classmethod
    def options_from(cls, options: Filter.Options | None = None, /, **given: Any) -> Filter.Options:
        """The kind's options: ``options`` (default ``cls.Options()``: every field its default) with the fields
        named in ``given`` replaced. TypeError for another kind's options or a name that is no field."""
        if options is None:
            options = cls.Options()
        elif not isinstance(options, cls.Options):
            raise TypeError(f"{cls.__name__} takes {cls.__name__}.Options, got {type(options).__name__}")
        unknown = set(given) - {f.name for f in fields(cls.Options)}
        if unknown:
            raise TypeError(f"{cls.__name__} has no option(s) {', '.join(sorted(unknown))}")
        return replace(options, **given) if given else options

    @abc.abstractmethod
    def predict(self, fwd: float, ang: float) -> None:
        """Propagate the state by one executed command (fwd metres, then ang radians)."""

    @abc.abstractmethod
    def update(self, ids: np.ndarray, ranges: np.ndarray, bearings: np.ndarray) -> None:
        """Correct the state with one step's detections (ids are -1 when the simulator hides them)."""

    @abc.abstractmethod
    def estimate(self) -> Estimate:
        """The current state as published on ``filter/state/<name>``."""

    def set_true_landmarks(self, ids: np.ndarray, xy: np.ndarray) -> None:  # noqa: B027 - optional hook
        """Give the filter the true map (used by localization filters; default: ignored)."""

    def set_true_pose(self, pose: np.ndarray) -> None:  # noqa: B027 - optional hook
        """Give the filter the step's true pose (used by mapping filters; default: ignored)."""

    def smoothed_trajectory(self) -> np.ndarray:
        """(steps x 3) smoothed poses of every update() so far; only for a kind with ``smooths = True``
        (the filter node publishes it on ``filter/smoothed/<name>`` after the run's last step)."""
        raise NotImplementedError(f"{self.name} does not smooth")


def empty_landmarks() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ids, landmarks, landmark_cov) of an estimate without landmarks."""
    return np.zeros(0, dtype=np.int64), np.zeros((0, 2)), np.zeros((0, 2, 2))
