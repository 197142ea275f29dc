"""Parser for the UTIAS MRCLAM datasets (Leung et al., IJRR 2011): one robot's log on fixed steps.

A dataset directory holds ``Barcodes.dat`` (subject -> barcode), ``Landmark_Groundtruth.dat``
(subject, x, y, sd x, sd y) and per robot ``RobotN_Groundtruth.dat`` (time, x, y, theta: Vicon),
``RobotN_Odometry.dat`` (time, v, w: velocity commands, irregular) and ``RobotN_Measurement.dat``
(time, *barcode*, range, bearing). Lines starting with ``#`` are comments.

The logs are resampled on fixed steps of ``dt`` from ``t0`` = the first instant both odometry and
truth exist, to the last such instant:

* ``cmd[k]`` is the mean (v, w) over [t0 + k dt, t0 + (k+1) dt]: each odometry sample holds until
  the next one (a zero-order hold), integrated exactly, so no motion is lost between samples;
* ``truth[k]`` is the Vicon pose linearly interpolated at the step's *end* (theta unwrapped first);
* ``sightings[k]`` are the landmark sightings timed in [t0 + k dt, t0 + (k+1) dt), barcodes mapped
  to subjects. Sightings of other robots (subjects without a surveyed position) and misread
  barcodes (not in Barcodes.dat) are left out and counted, as are sightings outside the steps.

Pure numpy, no I/O beyond reading the files; malformed input raises ``ValueError`` naming the
file and line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

BARCODES = "Barcodes.dat"
LANDMARKS = "Landmark_Groundtruth.dat"
# Stamps are Unix seconds (milliseconds in the files): as float64 they carry ~1e-7 s of rounding, which over
# a 0.02 s step is a 1e-5 error in a mean velocity. They are rebased on whole microseconds (exact as integers)
# before any arithmetic; a stamp on a step boundary goes to the later step, with this slack in steps.
STAMP_TOL = 1e-6


@dataclass(frozen=True)
class MrclamRun:
    """One robot of an MRCLAM dataset on fixed steps (see the module docstring for the resampling)."""

    robot: int
    dt: float
    t0: float  # the log's original start time (s, dataset clock)
    init_pose: np.ndarray  # (3,) Vicon pose at t0
    landmark_ids: np.ndarray  # (M,) subjects
    landmark_xy: np.ndarray  # (M, 2) surveyed positions
    cmd: np.ndarray  # (N, 2) mean (v, w) over each step
    truth: np.ndarray  # (N, 3) Vicon pose at each step's end, theta in (-pi, pi]
    sightings: list[np.ndarray]  # N arrays (k, 3): subject, range, bearing
    counts: dict[str, int]
    landmark_sd: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (M, 2) survey std-devs

    @property
    def steps(self) -> int:
        return int(self.cmd.shape[0])


def read_table(path: Path, columns: int, integers: tuple[int, ...] = ()) -> np.ndarray:
    """The numeric rows of an MRCLAM ``.dat`` file as an (n, columns) float array.

    Comment (``#``) and blank lines are skipped; a row with another column count, a value that is
    not a number or is not finite, or a non-integer in one of the ``integers`` columns (subjects,
    barcodes) raises ``ValueError`` with ``file:line``.
    """
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    rows: list[list[float]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) != columns:
            raise ValueError(f"{path}:{lineno}: expected {columns} columns, got {len(parts)}")
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise ValueError(f"{path}:{lineno}: not a number in {s[:60]!r}") from None
        if not all(math.isfinite(v) for v in vals):
            raise ValueError(f"{path}:{lineno}: non-finite value in {s[:60]!r}")
        if any(vals[c] != round(vals[c]) for c in integers):
            raise ValueError(f"{path}:{lineno}: a subject or barcode is not an integer in {s[:60]!r}")
        rows.append(vals)
    return np.asarray(rows, dtype=float).reshape(len(rows), columns)


def _timed(path: Path, columns: int, min_rows: int, integers: tuple[int, ...] = ()) -> np.ndarray:
    """A time-stamped table, rows in time order (a stable sort keeps equal stamps in file order)."""
    a = read_table(path, columns, integers)
    if a.shape[0] < min_rows:
        raise ValueError(f"{path}: {a.shape[0]} data rows, need at least {min_rows}")
    if np.any(np.diff(a[:, 0]) < 0):
        a = a[np.argsort(a[:, 0], kind="stable")]
    return a


def _rebase(tables: tuple[np.ndarray, ...]) -> int:
    """Rewrite the tables' stamps (column 0) in place as seconds since the earliest whole microsecond."""
    us = [np.rint(a[:, 0] * 1e6) for a in tables]
    base = min(int(u[0]) for u in us if u.size)
    for a, u in zip(tables, us, strict=True):
        a[:, 0] = (u - base) / 1e6
    return base


def read_barcodes(directory: Path) -> dict[int, int]:
    """Barcode -> subject, from Barcodes.dat."""
    path = directory / BARCODES
    a = read_table(path, 2, integers=(0, 1)).astype(np.int64)
    subjects, barcodes = a[:, 0], a[:, 1]
    out: dict[int, int] = {}
    for s, b in zip(subjects.tolist(), barcodes.tolist(), strict=True):
        if b in out and out[b] != s:
            raise ValueError(f"{path}: barcode {b} names two subjects ({out[b]} and {s})")
        out[b] = s
    return out


def read_landmarks(directory: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ids, xy, sd) of the surveyed landmarks, ids ascending."""
    path = directory / LANDMARKS
    a = read_table(path, 5, integers=(0,))
    if a.shape[0] == 0:
        raise ValueError(f"{path}: no landmarks")
    ids = a[:, 0].astype(np.int64)
    if np.unique(ids).size != ids.size:
        raise ValueError(f"{path}: a subject is listed twice")
    order = np.argsort(ids)
    return ids[order], a[order, 1:3], a[order, 3:5]


def integrate_hold(t: np.ndarray, values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Integral of a zero-order-hold signal over consecutive intervals [edges[i], edges[i+1]].

    Sample j holds ``values[j]`` from ``t[j]`` to ``t[j+1]`` (the last one to +inf); before ``t[0]``
    the signal is zero. Returns (len(edges) - 1, values.shape[1]).
    """
    seg = np.diff(t)[:, None] * values[:-1]
    cum = np.vstack([np.zeros((1, values.shape[1])), np.cumsum(seg, axis=0)])  # integral up to t[j]
    j = np.searchsorted(t, edges, side="right") - 1
    inside = j >= 0
    jc = np.clip(j, 0, None)
    at = cum[jc] + (edges - t[jc])[:, None] * values[jc]
    at[~inside] = 0.0
    return np.diff(at, axis=0)


def interpolate_pose(gt: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Vicon pose (x, y, theta) at ``times``, linear in x, y and the unwrapped angle; theta in (-pi, pi]."""
    th = np.unwrap(gt[:, 3])
    out = np.column_stack([np.interp(times, gt[:, 0], gt[:, 1]), np.interp(times, gt[:, 0], gt[:, 2]),
                           np.interp(times, gt[:, 0], th)])
    out[:, 2] = -((-out[:, 2] + np.pi) % (2.0 * np.pi) - np.pi)  # (-pi, pi]
    return out


def _sightings(meas: np.ndarray, barcodes: dict[int, int], landmark_ids: np.ndarray,
               t0: float, dt: float, n: int) -> tuple[list[np.ndarray], dict[str, int]]:
    codes = meas[:, 1].astype(np.int64)
    known = set(landmark_ids.tolist())
    subject = np.array([barcodes.get(b, -1) for b in codes.tolist()], dtype=np.int64)
    misread = subject < 0
    robot = ~misread & ~np.isin(subject, list(known))
    landmark = ~misread & ~robot
    step = np.floor((meas[:, 0] - t0) / dt + STAMP_TOL).astype(np.int64)
    in_steps = (step >= 0) & (step < n)
    keep = landmark & in_steps
    rows = np.column_stack([subject[keep].astype(float), meas[keep, 2], meas[keep, 3]])
    bounds = np.searchsorted(step[keep], np.arange(n + 1), side="left")  # step[keep] is sorted
    per_step = [rows[bounds[k]:bounds[k + 1]] for k in range(n)]
    counts = {"sightings": int(keep.sum()), "misread_barcodes": int(misread.sum()),
              "robot_sightings": int(robot.sum()), "sightings_outside_steps": int((landmark & ~in_steps).sum()),
              "measurement_rows": int(meas.shape[0])}
    return per_step, counts


def _open(directory: Path, dt: float) -> tuple[Path, dict[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """A dataset directory's barcodes and surveyed landmarks, once ``dt`` and the directory are checked."""
    directory = Path(directory)
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
    if not directory.is_dir():
        raise ValueError(f"{directory}: not a directory")
    return directory, read_barcodes(directory), read_landmarks(directory)


def load_mrclam(directory: Path, robot: int, dt: float = 0.02) -> MrclamRun:
    """Robot ``robot`` of the MRCLAM dataset in ``directory`` on fixed steps of ``dt`` seconds."""
    directory, barcodes, (ids, xy, sd) = _open(directory, dt)
    if robot not in barcodes.values() or robot in set(ids.tolist()):
        raise ValueError(f"{directory / BARCODES}: robot {robot} is not a robot subject of this dataset")
    stem = directory / f"Robot{robot}"
    gt = _timed(stem.with_name(stem.name + "_Groundtruth.dat"), 4, 2)
    odo_path = stem.with_name(stem.name + "_Odometry.dat")
    odo = _timed(odo_path, 3, 1)
    meas_path = stem.with_name(stem.name + "_Measurement.dat")
    meas = _timed(meas_path, 4, 0, integers=(1,))
    base_us = _rebase((gt, odo, meas))
    t0 = float(max(gt[0, 0], odo[0, 0]))
    t_end = float(min(gt[-1, 0], odo[-1, 0]))
    n = int(math.floor((t_end - t0) / dt + STAMP_TOL))
    if n < 1:
        raise ValueError(f"{odo_path}: odometry and ground truth overlap for less than one step of {dt} s")
    edges = t0 + dt * np.arange(n + 1)
    cmd = integrate_hold(odo[:, 0], odo[:, 1:3], edges) / dt
    truth = interpolate_pose(gt, edges[1:])
    init = interpolate_pose(gt, np.array([t0]))[0]
    sightings, counts = _sightings(meas, barcodes, ids, t0, dt, n)
    counts.update({"steps": n, "steps_without_motion": int(np.count_nonzero(np.all(cmd == 0.0, axis=1))),
                   "odometry_rows": int(odo.shape[0]), "groundtruth_rows": int(gt.shape[0])})
    t0_abs = (base_us + round(t0 * 1e6)) / 1e6  # the dataset clock, to the microsecond
    return MrclamRun(robot=robot, dt=float(dt), t0=t0_abs, init_pose=init, landmark_ids=ids, landmark_xy=xy,
                     cmd=cmd, truth=truth, sightings=sightings, counts=counts, landmark_sd=sd)


@dataclass(frozen=True)
class MrclamFleet:
    """Several robots of an MRCLAM dataset on one clock: steps of ``dt`` from the first instant every robot has
    odometry and truth to the last such instant (:func:`load_mrclam_fleet`)."""

    dt: float
    t0: float  # the common start (s, dataset clock)
    robots: tuple[int, ...]  # subjects, ascending
    runs: dict[int, MrclamRun]  # each robot's log on the common steps, resampled as load_mrclam does
    robot_sightings: dict[int, list[np.ndarray]]  # robot -> N arrays (k, 3): sighted robot's subject, range, bearing
    counts: dict[str, int]

    @property
    def steps(self) -> int:
        return int(next(iter(self.runs.values())).steps)


def robot_subjects(barcodes: dict[int, int], landmark_ids: np.ndarray) -> tuple[int, ...]:
    """The subjects of Barcodes.dat that are not surveyed landmarks: the robots (1-5 in MRCLAM)."""
    return tuple(sorted(set(barcodes.values()) - set(landmark_ids.tolist())))


def _robot_sightings(meas: np.ndarray, barcodes: dict[int, int], fleet: tuple[int, ...], robot: int,
                     t0: float, dt: float, n: int) -> tuple[list[np.ndarray], dict[str, int]]:
    """Per step, ``robot``'s sightings of the other robots of ``fleet`` (subject, range, bearing), and counts."""
    subject = np.array([barcodes.get(b, -1) for b in meas[:, 1].astype(np.int64).tolist()], dtype=np.int64)
    mates = np.isin(subject, [r for r in fleet if r != robot])
    step = np.floor((meas[:, 0] - t0) / dt + STAMP_TOL).astype(np.int64)
    in_steps = (step >= 0) & (step < n)
    keep = mates & in_steps
    rows = np.column_stack([subject[keep].astype(float), meas[keep, 2], meas[keep, 3]])
    bounds = np.searchsorted(step[keep], np.arange(n + 1), side="left")  # step[keep] is sorted
    counts = {"robot_sightings_used": int(keep.sum()), "robot_sightings_outside_steps": int((mates & ~in_steps).sum()),
              "robot_sightings_of_itself": int((subject == robot).sum())}
    return [rows[bounds[k]:bounds[k + 1]] for k in range(n)], counts


def load_mrclam_fleet(directory: Path, robots: tuple[int, ...] | None = None, dt: float = 0.02) -> MrclamFleet:
    """Robots ``robots`` (default: every robot subject) of the MRCLAM dataset in ``directory`` on one clock of
    fixed ``dt`` steps, with their sightings of each other (barcodes of robot subjects -> robot ids).

    Each robot's commands, truth and landmark sightings are resampled exactly as :func:`load_mrclam` does,
    on the common steps (the stamps of all the robots rebased on one microsecond): a fleet of one robot is
    that robot's ``load_mrclam`` run. ``counts`` sums the robots' counts, plus the robot sightings used
    and those outside the steps."""
    directory, barcodes, (ids, xy, sd) = _open(directory, dt)
    known = robot_subjects(barcodes, ids)
    fleet = known if robots is None else tuple(sorted(set(robots)))
    if not fleet or any(r not in known for r in fleet):
        raise ValueError(f"{directory / BARCODES}: robots {list(fleet)} are not robot subjects of this dataset "
                         f"(those are {list(known)})")
    tables: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for r in fleet:
        stem = directory / f"Robot{r}"
        tables[r] = (_timed(stem.with_name(stem.name + "_Groundtruth.dat"), 4, 2),
                     _timed(stem.with_name(stem.name + "_Odometry.dat"), 3, 1),
                     _timed(stem.with_name(stem.name + "_Measurement.dat"), 4, 0, integers=(1,)))
    base_us = _rebase(tuple(a for t in tables.values() for a in t))
    t0 = float(max(max(gt[0, 0], odo[0, 0]) for gt, odo, _ in tables.values()))
    t_end = float(min(min(gt[-1, 0], odo[-1, 0]) for gt, odo, _ in tables.values()))
    n = int(math.floor((t_end - t0) / dt + STAMP_TOL))
    if n < 1:
        raise ValueError(f"{directory}: the robots' odometry and ground truth overlap for less than one step of {dt} s")
    edges = t0 + dt * np.arange(n + 1)
    t0_abs = (base_us + round(t0 * 1e6)) / 1e6
    runs: dict[int, MrclamRun] = {}
    mates: dict[int, list[np.ndarray]] = {}
    total: dict[str, int] = {}
    for r, (gt, odo, meas) in tables.items():
        cmd = integrate_hold(odo[:, 0], odo[:, 1:3], edges) / dt
        sightings, counts = _sightings(meas, barcodes, ids, t0, dt, n)
        mates[r], more = _robot_sightings(meas, barcodes, fleet, r, t0, dt, n)
        counts.update({"steps": n, "steps_without_motion": int(np.count_nonzero(np.all(cmd == 0.0, axis=1))),
                       "odometry_rows": int(odo.shape[0]), "groundtruth_rows": int(gt.shape[0]), **more})
        runs[r] = MrclamRun(robot=r, dt=float(dt), t0=t0_abs, init_pose=interpolate_pose(gt, np.array([t0]))[0],
                            landmark_ids=ids, landmark_xy=xy, cmd=cmd, truth=interpolate_pose(gt, edges[1:]),
                            sightings=sightings, counts=counts, landmark_sd=sd)
        for k, v in counts.items():
            total[k] = total.get(k, 0) + v if k != "steps" else n
    return MrclamFleet(dt=float(dt), t0=t0_abs, robots=fleet, runs=runs, robot_sightings=mates, counts=total)
