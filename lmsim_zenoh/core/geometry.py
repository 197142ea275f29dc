"""Small geometric helpers shared by the models and the filters."""

from __future__ import annotations

import numpy as np

MAX_COORD = 1e6  # metres: a position, bound, range or goal beyond this is rejected as no simulation
WORLD_BOUND = 10.0  # metres: the default world [-WORLD_BOUND, WORLD_BOUND]^2 (a scenario's [world] bound), also
# assumed when sim/truth/init gives no bound; the shipped map images (lmsim_zenoh.core.maps) are drawn for it
# Rerun's 2D views are y-down; the viewer gives its ``world`` entity this scale so the world is y-up, and a
# position picked in the world view (whose origin is the root) maps back to world metres by the same scale.
VIEW_SCALE_XY = (1.0, -1.0)


def wrap_angle(a):
    """Wrap an angle (scalar or array) to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def wrap(a: float) -> float:
    """Scalar version of :func:`wrap_angle` returning a Python float."""
    return float((a + np.pi) % (2.0 * np.pi) - np.pi)
