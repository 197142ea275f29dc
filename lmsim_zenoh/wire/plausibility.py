"""Plausibility of per-step payloads: well-formed is not enough, a reading must be one the announced
sensor could have produced. Pure functions of the message and ``sim/truth/init``; no Zenoh.

A measurement is implausible, and dropped whole (so that the genuine one for the same step can
still be taken), when:

* it has more than ``MAX_DETECTIONS`` detections (a step's cost stays bounded);
* a range is beyond ``range_max + MARGIN_SIGMAS * sigma_range`` or a bearing outside
  ``(fov_min, fov_max)`` widened by ``MARGIN_SIGMAS * sigma_bearing`` (10 sigma: a genuine reading
  is never that far out);
* ids are hidden although the sim said it shows them (or the reverse), an id repeats in one step,
  or an id is not in the announced map (when the map is known);
* the executed command lies outside the announced constraints, or ``t`` is not ``step * dt``.
"""

from __future__ import annotations

import math

from lmsim_zenoh.wire import protocol as P

MAX_DETECTIONS = 500  # detections per step a filter accepts (documented in README)
MARGIN_SIGMAS = 10.0
EPS = 1e-9


def meas_problem(m: P.Meas, init: P.TruthInit, map_ids: frozenset[int] | None = None,
                 max_detections: int = MAX_DETECTIONS) -> str | None:
    """Why ``m`` cannot come from the simulator announced by ``init`` (None: it can)."""
    n = len(m.ids)
    if n > max_detections:
        return f"{n} detections (at most {max_detections} per step)"
    if abs(m.t - m.step * init.dt) > 1e-6 * max(1.0, m.step * init.dt):
        return f"t {m.t} is not step x dt = {m.step * init.dt}"
    c = init.constraints
    if c is not None and not (c.d_min - EPS <= m.cmd[0] <= c.d_max + EPS and abs(m.cmd[1]) <= c.th_max + EPS):
        return (f"executed command {list(m.cmd)} outside the constraints (d_min {c.d_min}, d_max {c.d_max}, "
                f"th_max {c.th_max})")
    if n == 0:
        return None
    return _readings_problem(m, init) or _ids_problem(m, init, map_ids)


def _readings_problem(m: P.Meas, init: P.TruthInit) -> str | None:
    s = init.sensor
    if s is None:
        return None
    sr = init.noise.sigma_range if init.noise else 0.0
    sb = init.noise.sigma_bearing if init.noise else 0.0
    r_max = s.range_max + MARGIN_SIGMAS * sr + EPS
    # Python floats: a step has a handful of readings, for which numpy's per-call cost is the whole cost.
    r_top = max(m.ranges.tolist())
    if r_top > r_max:
        return f"range {r_top:g} beyond the sensor's {r_max:g} m"
    lo, hi = s.fov_min - MARGIN_SIGMAS * sb, s.fov_max + MARGIN_SIGMAS * sb
    if hi - lo < 2 * math.pi:
        b = m.bearings.tolist()
        if min(b) < -math.pi - EPS or max(b) > math.pi + EPS:
            return "bearing outside [-pi, pi]"
        # Distance of each bearing to the widened field of view, on the circle.
        centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        for x in b:
            if abs((x - centre + math.pi) % (2 * math.pi) - math.pi) > half + EPS:
                return f"bearing {x:g} outside the field of view [{lo:g}, {hi:g}]"
    return None


def _ids_problem(m: P.Meas, init: P.TruthInit, map_ids: frozenset[int] | None) -> str | None:
    ids = m.ids.tolist()
    hidden = [i < 0 for i in ids]
    if init.hide_ids:
        return None if all(hidden) else "ids given although the simulator hides them"
    if any(hidden):
        return "hidden ids (-1) although the simulator shows them"
    if len(set(ids)) != len(ids):
        return "an id repeats within one step"
    if map_ids is not None:
        unknown = [i for i in ids if i not in map_ids]
        if unknown:
            return f"id(s) {unknown[:5]} not in the announced map"
    return None


def pose_problem(p: P.TruthPose, init: P.TruthInit) -> str | None:
    """Why a true pose cannot belong to the run announced by ``init`` (None: it can)."""
    if abs(p.t - p.step * init.dt) > 1e-6 * max(1.0, p.step * init.dt):
        return f"t {p.t} is not step x dt"
    return None
