"""``lmsim dataset mrclam DIR --robot N``: one robot of a recorded dataset on the bus, as the simulator would.

The node publishes what ``lmsim sim`` publishes, so the filters, the recorder, the viewer, replay and batch take
it unchanged: ``sim/truth/init`` (the Vicon pose at the start, dt, the noise profile, and constraints and sensor
limits that hold for the whole log, so the plausibility checks accept every genuine step: a robot that reverses,
a sighting at the edge of the field of view), ``sim/truth/landmarks`` (the surveyed map, subjects as ids), then
per step ``sim/meas`` (the odometry integrated over the step as the executed command, the landmark sightings that
fall in it) and ``sim/truth/pose`` (Vicon at the step's end), stamped with a run id, with the sim's history
(``history/<key>``, ``--history`` steps) and journal: a dataset node restarted on its journal publishes the steps
it had published again (its history covers the whole run) and goes on from there. ``source`` in the init names the
dataset, the robot, the log's original start time ``t0`` and how the noise was found.

The data drives: no ``sim/cmd``. Real time: one step every dt. ``--fast``: as fast as the ``--follow`` filters
take them, at most ``--lead`` steps ahead of the slowest (:mod:`lmsim_zenoh.runtime.pacing`, as the landmark
tour). ``--noise calibrate`` (the default) estimates the four sigmas from the ground truth
(:mod:`lmsim_zenoh.core.calibration`); ``--sigma-*`` values win over it. The parser is
:mod:`lmsim_zenoh.core.mrclam` (fixed steps over the irregular logs; misread barcodes and sightings of other
robots are left out and counted).
"""

from __future__ import annotations

import math
import secrets
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from lmsim_zenoh.core.calibration import WINDOW_S, NoiseEstimate, calibrate
from lmsim_zenoh.core.config import DEFAULT_NOISE, NOISE_PROFILES, ConfigError, NoiseProfile
from lmsim_zenoh.core.geometry import wrap_angle
from lmsim_zenoh.core.motion import Constraints
from lmsim_zenoh.core.mrclam import MrclamRun, load_mrclam
from lmsim_zenoh.core.options import comma_list, opt
from lmsim_zenoh.core.sensing import SensorLimits
from lmsim_zenoh.runtime.journal import Journal, config_digest
from lmsim_zenoh.runtime.node import LogicBase, NodeDef, Out, Port
from lmsim_zenoh.runtime.pacing import FollowPacing
from lmsim_zenoh.wire import protocol as P

KINDS = ("mrclam",)
NOISE_CHOICES = ("calibrate", *NOISE_PROFILES)
FAST_BATCH = 256  # --fast: steps published per tick at most (the node stays responsive to stops and states)
LIMIT_MARGIN = 1.05  # the announced limits over the log's extremes (the plausibility checks add 10 sigma too)
FOV_MARGIN = 0.05  # rad beyond the widest bearing seen
SIGMAS = ("sigma_fwd", "sigma_ang", "sigma_range", "sigma_bearing")


@dataclass(frozen=True)
class DatasetOptions:
    kind: str = opt("mrclam", "dataset format", choices=KINDS, positional=True)
    directory: str = opt("", "the dataset's directory (Barcodes.dat, Landmark_Groundtruth.dat, RobotN_*.dat)",
                         positional=True, metavar="DIR")
    robot: int = opt(1, "the robot (subject) to play")
    dt: float = opt(0.02, "step length (s): the irregular logs are resampled on fixed steps")
    steps: int | None = opt(None, "play at most the first N steps (default: the whole log)", run="steps")
    fast: bool = opt(False, "as fast as the --follow filters take the steps instead of 1/dt in real time",
                     run="fast")
    follow: str = opt("", "--fast: filters (state names, comma-separated) that pace the steps (default: none)")
    lead: int = opt(1000, "--fast: steps allowed ahead of the slowest --follow filter")
    noise: str | None = opt(None, "noise profile announced to the filters: calibrate (from the ground truth; the "
                            "default) or a named profile", choices=NOISE_CHOICES, run="noise")
    sigma_fwd: float | None = opt(None, "odometry sigma per step on the distance (m; wins over --noise)")
    sigma_ang: float | None = opt(None, "odometry sigma per step on the turn (rad; wins over --noise)")
    sigma_range: float | None = opt(None, "range sigma (m; wins over --noise)")
    sigma_bearing: float | None = opt(None, "bearing sigma (rad; wins over --noise)")
    window: float = opt(WINDOW_S, "--noise calibrate: odometry window (s)")
    journal: str | None = opt(None, "record the published steps in FILE; a node started on an existing journal "
                              "publishes them again and continues the run", metavar="FILE", run="journal")
    history: int = opt(P.DEFAULT_HISTORY, "steps of sim/meas and sim/truth/pose kept for late or restarted filters")

    def check(self) -> None:
        if not self.directory:
            raise ValueError("give the dataset's directory: lmsim dataset mrclam DIR --robot N")
        if not (math.isfinite(self.dt) and P.MIN_DT <= self.dt <= 10.0):
            raise ValueError(f"--dt must be in [{P.MIN_DT:g}, 10] s")
        if self.steps is not None and self.steps < 1:
            raise ValueError("--steps must be >= 1")
        if self.history < 1 or self.lead < 1 or not 0 < self.window <= 60:
            raise ValueError("--history and --lead must be >= 1, --window in (0, 60] s")
        if not all(P.valid_name(n) for n in comma_list(self.follow)):
            raise ValueError(f"--follow {self.follow!r}: filter names are letters, digits, '_', '-', '.'")
        for name in SIGMAS:
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"--{name.replace('_', '-')} must be a positive number")


def load_run(o: DatasetOptions) -> MrclamRun:
    """The dataset of ``o``; a malformed or missing file is a ConfigError (one line, exit status 2)."""
    try:
        return load_mrclam(Path(o.directory).expanduser(), o.robot, o.dt)
    except ValueError as e:
        raise ConfigError(f"dataset: {e}") from None


def run_steps(o: DatasetOptions, run: MrclamRun) -> int:
    return min(o.steps, run.steps) if o.steps is not None else run.steps


def noise_of(o: DatasetOptions, run: MrclamRun) -> tuple[NoiseProfile, NoiseEstimate | None]:
    """The announced noise: a named profile or the calibrated one (a sigma the data cannot give: the default
    profile's), with the explicit ``--sigma-*`` over it; and the estimate when calibrated."""
    est = None
    if (o.noise or "calibrate") == "calibrate":
        est = calibrate(run, o.window)
        fallback = NOISE_PROFILES[DEFAULT_NOISE]
        base = NoiseProfile(*(v if math.isfinite(v) else getattr(fallback, k) for k, v in
                              (("sigma_fwd", est.sigma_fwd), ("sigma_ang", est.sigma_ang),
                               ("sigma_range", est.sigma_range), ("sigma_bearing", est.sigma_bearing))))
    else:
        base = NOISE_PROFILES[o.noise]
    given = {k: getattr(o, k) for k in SIGMAS if getattr(o, k) is not None}
    return replace(base, **given), est


def limits_of(run: MrclamRun) -> tuple[Constraints, SensorLimits, float]:
    """Constraints and sensor limits that every step of the log satisfies (with a margin), and the world's bound."""
    d, a = run.cmd[:, 0] * run.dt, run.cmd[:, 1] * run.dt
    constraints = Constraints(d_max=float(max(d.max(initial=0.0), 0.0)) * LIMIT_MARGIN,
                              th_max=min(float(np.abs(a).max(initial=0.0)) * LIMIT_MARGIN, math.pi),
                              d_min=float(min(d.min(initial=0.0), 0.0)) * LIMIT_MARGIN)
    z = np.vstack([np.zeros((0, 3)), *[s for s in run.sightings if s.shape[0]]])
    if z.shape[0]:
        b = wrap_angle(z[:, 2])
        sensor = SensorLimits(range_max=float(z[:, 1].max()) * LIMIT_MARGIN,
                              fov_min=max(float(b.min()) - FOV_MARGIN, -math.pi),
                              fov_max=min(float(b.max()) + FOV_MARGIN, math.pi))
    else:
        sensor = SensorLimits()
    xy = np.vstack([run.truth[:, :2], run.landmark_xy, run.init_pose[None, :2]])
    bound = float(math.ceil(np.abs(xy).max() + 1.0))
    return constraints, sensor, bound


def step_command(run: MrclamRun, k: int) -> tuple[float, float]:
    """The executed command of step ``k``: the odometry's distance and turn over the step."""
    return float(run.cmd[k - 1, 0] * run.dt), float(run.cmd[k - 1, 1] * run.dt)


def step_messages(run: MrclamRun, k: int, run_id: str) -> list[Out]:
    """Step ``k`` (1-based) as the sim publishes it: the measurement first, then the true pose. A subject seen twice
    in one step keeps its first sighting (the plausibility checks take an id once per step)."""
    s = run.sightings[k - 1]
    if s.shape[0] > 1:
        _, first = np.unique(s[:, 0], return_index=True)
        s = s[np.sort(first)]
    t = k * run.dt
    meas = P.Meas(k, t, step_command(run, k), s[:, 0].astype(np.int64), s[:, 1].copy(), wrap_angle(s[:, 2]), run_id)
    return [(P.MEAS, meas), (P.TRUTH_POSE, P.TruthPose(k, t, run.truth[k - 1].copy(), None, run_id))]


class DatasetLogic(LogicBase):
    """Publishes the steps of one robot's log in order (real time, or paced by the followed filters)."""

    def __init__(self, o: DatasetOptions) -> None:
        self.o = o
        self.data = data = load_run(o)
        self.n = run_steps(o, data)
        self.noise, self.estimate = noise_of(o, data)
        self.constraints, self.sensor, self.bound = limits_of(data)
        self.run = secrets.token_hex(8)
        digest = config_digest((o.kind, str(Path(o.directory).expanduser().resolve()), o.robot, o.dt, self.n,
                                self.noise))
        self.journal = Journal(o.journal, digest, self.run) if o.journal else None
        if self.journal is not None:
            self.run = self.journal.run
        self.sent = 0
        self.follow = frozenset(comma_list(o.follow)) if o.fast else frozenset()
        self.pacing: FollowPacing | None = None
        self.t0 = 0.0
        self._rate = (time.monotonic(), 0)
        self.told_end = False

    def given(self) -> list[str]:
        """The sigmas given explicitly (they win over --noise)."""
        return [k for k in SIGMAS if getattr(self.o, k) is not None]

    def source(self) -> dict[str, str | float]:
        d = self.data
        return {"dataset": self.o.kind, "directory": Path(self.o.directory).name[-P.MAX_SOURCE_TEXT:], "robot": d.robot,
                "t0": d.t0, "steps": self.n, "noise": self.o.noise or "calibrate",
                **{k: v for k, v in d.counts.items() if k in ("sightings", "misread_barcodes", "robot_sightings")},
                **({"sigmas_given": ",".join(self.given())} if self.given() else {})}

    def start(self, ctx, now: float) -> list[Out]:
        super().start(ctx, now)
        d, n = self.data, self.noise
        self.pacing = FollowPacing(self.o.lead, ctx.log)
        ctx.log.info("%s %s robot %d: %d steps of %g s from t0 %.3f, %d landmarks, counts %s", self.o.kind,
                     self.o.directory, d.robot, self.n, d.dt, d.t0, len(d.landmark_ids), d.counts)
        ctx.log.info("noise %s: sigma fwd=%.6g ang=%.6g range=%.6g bearing=%.6g%s%s", self.o.noise or "calibrate",
                     n.sigma_fwd,
                     n.sigma_ang, n.sigma_range, n.sigma_bearing,
                     f" (calibrated over {self.estimate.windows} odometry windows of {self.estimate.window_steps} "
                     f"steps and {self.estimate.sightings} sightings; range bias {self.estimate.range_bias:.4g} m, "
                     f"bearing bias {self.estimate.bearing_bias:.4g} rad)" if self.estimate else "",
                     f"; given: {', '.join(self.given())}" if self.given() else "")
        init = P.TruthInit(d.init_pose.copy(), d.dt, noise=n, constraints=self.constraints, sensor=self.sensor,
                           hide_ids=False, bound=self.bound, run=self.run, source=self.source())
        out: list[Out] = [(P.TRUTH_INIT, init), (P.TRUTH_LANDMARKS, P.TruthLandmarks(d.landmark_ids.copy(),
                                                                                      d.landmark_xy.copy()))]
        if self.journal is not None and len(self.journal):
            done = min(len(self.journal), self.n)
            ctx.log.info("resuming run %s from %s: publishing %d steps again", self.run, self.journal.path, done)
            for k in range(1, done + 1):
                out += step_messages(d, k, self.run)
            self.sent = done
        self.t0 = now - self.sent * d.dt
        return out

    def handle(self, key: str, msg, now: float) -> list[Out]:
        if key.startswith(P.FILTER_STATE + "/") and msg.filter in self.follow and msg.run in (None, self.run) \
                and msg.step <= self.sent:
            self.pacing.follow(msg.filter, msg.step, self.sent, now)
        return self._pump(now)

    def tick(self, now: float) -> list[Out]:
        return self._pump(now)

    def deadline(self) -> float:
        if self.sent >= self.n:
            return math.inf
        if self.o.fast:
            return -math.inf if not self.pacing.paced(self.sent + 1, time.monotonic()) else math.inf
        return self.t0 + self.sent * self.data.dt

    def _pump(self, now: float) -> list[Out]:
        out: list[Out] = []
        while self.sent < self.n and len(out) < 2 * FAST_BATCH:
            k = self.sent + 1
            if self.o.fast and self.pacing.paced(k, now):
                break
            if not self.o.fast and now < self.t0 + (k - 1) * self.data.dt:
                break
            if self.journal is not None:
                self.journal.append(*step_command(self.data, k))  # before publishing, as the sim
            out += step_messages(self.data, k, self.run)
            self.sent = k
        if self.sent >= self.n and not self.told_end:
            self.told_end = True
            self.ctx.log.info("published all %d steps of robot %d; the history stays up until the node is stopped",
                              self.n, self.data.robot)
        return out

    def close(self) -> None:
        if self.journal is not None:
            self.journal.close()

    def status(self) -> str:
        now, steps = time.monotonic(), self.sent
        t0, s0 = self._rate
        self._rate = (now, steps)
        return f"step {steps}/{self.n} ({(steps - s0) / max(now - t0, 1e-9):.0f} steps/s)"


NODE = NodeDef(
    command="dataset", summary="play one robot of a recorded dataset (UTIAS MRCLAM) as the simulator would",
    options=DatasetOptions,
    inputs=lambda o: tuple(Port(f"{P.FILTER_STATE}/{n}", observe=True, keep=1024, newest=True)
                           for n in (comma_list(o.follow) if o.fast else ())),
    outputs=lambda o: (Port(P.TRUTH_INIT), Port(P.TRUTH_LANDMARKS), Port(P.MEAS, cache=o.history),
                       Port(P.TRUTH_POSE, cache=o.history)),
    make=DatasetLogic)
