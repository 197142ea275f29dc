"""Small geometric helpers shared by the models and the filters."""

from __future__ import annotations

import numpy as np

MAX_COORD = 1e6  # metres: a position, bound, range or goal beyond this is rejected as no simulation


def wrap_angle(a):
    """Wrap an angle (scalar or array) to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def wrap(a: float) -> float:
    """Scalar version of :func:`wrap_angle` returning a Python float."""
    return float((a + np.pi) % (2.0 * np.pi) - np.pi)
