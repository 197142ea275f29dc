"""A run in Foxglove's well-known schemas, for its 3D panel (``lmsim record --foxglove``, ``demo --mcap F --foxglove``).

Pure, no Zenoh: :class:`FoxgloveScene` turns decoded protocol messages into messages of Foxglove's own
protobuf classes (the ``foxglove-schemas-protobuf`` package, the ``[foxglove]`` extra), which
:class:`~lmsim_zenoh.tools.mcap_io.McapWriter` writes beside the key channels (message encoding
``protobuf``, the schema's ``FileDescriptorSet`` as schema data, as Foxglove reads them):

* ``foxglove/tf`` (foxglove.FrameTransform): ``world`` -> ``vehicle``, the true pose, every step;
* ``foxglove/truth/landmarks`` (foxglove.SceneUpdate): the true landmarks with their ids, once;
* ``foxglove/truth/path`` (foxglove.PosesInFrame): the true trajectory, every EVERY-th step;
* ``foxglove/filters/<f>/path`` (foxglove.PosesInFrame): a filter's trajectory, every EVERY-th step;
* ``foxglove/filters/<f>/estimate`` (foxglove.SceneUpdate): its pose (arrow) and n-sigma ellipse, estimated
  landmarks and their ellipses, every EVERY-th step.

Everything is in the frame ``world`` (x east, y north, z up; the map at z = 0). Timestamps (and the
messages' log times) are the run's step times: the recording's start plus the sim time ``t``, so the scene
plays at the run's own pace. A path message holds the poses of every EVERY-th step so far (at most
MAX_PATH_POSES: past that, every other one is dropped and the stride doubles).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.descriptor import FileDescriptor
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from google.protobuf.message import Message

from lmsim_zenoh.tools.report import PALETTE, ellipse_strips
from lmsim_zenoh.wire import protocol as P

FRAME = "world"
VEHICLE_FRAME = "vehicle"
TOPIC_PREFIX = "foxglove/"
TF_TOPIC = "foxglove/tf"
EVERY = 10  # paths and estimates on the steps that are multiples of this (the viewer's --every default)
MAX_PATH_POSES = 2000
N_SIGMA = 2.0
ELLIPSE_POINTS = 17  # per outline (a LINE_LOOP: the last point joins the first)
MAX_ELLIPSES = 5_000  # landmark ellipses per message at most
LANDMARK_COLOR = (250, 250, 250)
SCHEMAS = {c.DESCRIPTOR.full_name: c for c in (FrameTransform, PosesInFrame, SceneUpdate)}


def descriptor_set(cls: type[Message]) -> bytes:
    """The schema data Foxglove wants for a protobuf channel: the message's file and every file it imports."""
    fds = FileDescriptorSet()
    seen: set[str] = set()

    def add(fd: FileDescriptor) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        fd.CopyToProto(fds.file.add())

    add(cls.DESCRIPTOR.file)
    return fds.SerializeToString()


def _rgba(c: tuple[int, ...], out: Any, a: float = 1.0) -> None:
    out.r, out.g, out.b, out.a = c[0] / 255.0, c[1] / 255.0, c[2] / 255.0, a


def _pose(out: Any, x: float, y: float, yaw: float = 0.0) -> None:
    out.position.x, out.position.y, out.position.z = float(x), float(y), 0.0
    out.orientation.z, out.orientation.w = math.sin(yaw / 2.0), math.cos(yaw / 2.0)


@dataclass
class _Path:
    """A trajectory's poses of every ``stride``-th step so far (MAX_PATH_POSES at most), as the one message that
    grows with it (each path message is this one, restamped: no rebuilding of thousands of poses per step)."""

    stride: int
    msg: PosesInFrame = field(default_factory=lambda: PosesInFrame(frame_id=FRAME))
    last_step: int = -1

    def add(self, step: int, pose: np.ndarray) -> None:
        if step % self.stride or step <= self.last_step:
            return
        self.last_step = step
        _pose(self.msg.poses.add(), pose[0], pose[1], pose[2])
        if len(self.msg.poses) > MAX_PATH_POSES:
            kept = PosesInFrame(frame_id=FRAME)
            kept.poses.extend(self.msg.poses[::2])
            self.msg = kept
            self.stride *= 2


@dataclass(frozen=True)
class FoxMessage:
    """One message to write or send; a path's message is reused by the next one: serialize it before the next
    :meth:`FoxgloveScene.convert`."""

    topic: str
    message: Message
    stamp_ns: int  # the step's time: the recording's start plus the sim time


class FoxgloveScene:
    """Protocol messages in, Foxglove messages out (see the module docstring). One per recording."""

    def __init__(self, epoch_ns: int, every: int = EVERY, n_sigma: float = N_SIGMA) -> None:
        self.epoch_ns = epoch_ns
        self.every = every
        self.n_sigma = n_sigma
        self._truth = _Path(every)
        self._paths: dict[str, _Path] = {}
        self._colors: dict[str, tuple[int, int, int]] = {}

    def convert(self, rel_key: str, msg: Any) -> Iterator[FoxMessage]:
        if rel_key == P.TRUTH_POSE:
            yield from self._on_truth(msg)
        elif rel_key == P.TRUTH_LANDMARKS:
            yield self._landmarks(msg)
        elif rel_key.startswith(P.FILTER_STATE + "/") and isinstance(msg, P.FilterState):
            yield from self._on_state(msg)

    def _stamp(self, t: float) -> int:
        return self.epoch_ns + round(t * 1e9)

    def _on_truth(self, m: P.TruthPose) -> Iterator[FoxMessage]:
        ns = self._stamp(m.t)
        tf = FrameTransform(parent_frame_id=FRAME, child_frame_id=VEHICLE_FRAME)
        tf.timestamp.FromNanoseconds(ns)
        tf.translation.x, tf.translation.y = float(m.pose[0]), float(m.pose[1])
        tf.rotation.z, tf.rotation.w = math.sin(m.pose[2] / 2.0), math.cos(m.pose[2] / 2.0)
        yield FoxMessage(TF_TOPIC, tf, ns)
        if m.step % self.every == 0:
            self._truth.add(m.step, m.pose)
            yield FoxMessage("foxglove/truth/path", self._path_msg(self._truth, ns), ns)

    def _landmarks(self, m: P.TruthLandmarks) -> FoxMessage:
        upd = SceneUpdate()
        e = upd.entities.add(frame_id=FRAME, id="truth/landmarks")
        for i, (x, y) in zip(m.ids, np.asarray(m.xy, float).reshape(-1, 2), strict=True):
            s = e.spheres.add()
            _pose(s.pose, x, y)
            s.size.x = s.size.y = s.size.z = 0.25
            _rgba(LANDMARK_COLOR, s.color)
            t = e.texts.add(billboard=True, font_size=14.0, scale_invariant=True, text=str(int(i)))
            _pose(t.pose, x + 0.2, y + 0.2)
            _rgba(LANDMARK_COLOR, t.color)
        ns = self.epoch_ns
        e.timestamp.FromNanoseconds(ns)
        return FoxMessage("foxglove/truth/landmarks", upd, ns)

    def _on_state(self, m: P.FilterState) -> Iterator[FoxMessage]:
        if m.step % self.every:
            return
        if m.filter not in self._colors:
            self._colors[m.filter] = PALETTE[len(self._colors) % len(PALETTE)]
            self._paths[m.filter] = _Path(self.every)
        ns, path = self._stamp(m.t), self._paths[m.filter]
        path.add(m.step, m.pose)
        yield FoxMessage(f"foxglove/filters/{m.filter}/path", self._path_msg(path, ns), ns)
        yield FoxMessage(f"foxglove/filters/{m.filter}/estimate", self._estimate(m, ns), ns)

    def _path_msg(self, path: _Path, ns: int) -> PosesInFrame:
        path.msg.timestamp.FromNanoseconds(ns)
        return path.msg

    def _estimate(self, m: P.FilterState, ns: int) -> SceneUpdate:
        color = self._colors[m.filter]
        upd = SceneUpdate()
        e = upd.entities.add(frame_id=FRAME, id=f"{m.filter}/estimate")
        e.timestamp.FromNanoseconds(ns)
        a = e.arrows.add(shaft_length=0.4, shaft_diameter=0.06, head_length=0.2, head_diameter=0.15)
        _pose(a.pose, m.pose[0], m.pose[1], m.pose[2])
        _rgba(color, a.color)
        lms = np.asarray(m.landmarks, float).reshape(-1, 2)
        for x, y in lms:
            s = e.spheres.add()
            _pose(s.pose, x, y)
            s.size.x = s.size.y = s.size.z = 0.18
            _rgba(color, s.color)
        k = min(len(lms), MAX_ELLIPSES)
        rings = [ellipse_strips(m.pose[None, :2], m.pose_cov[None, :2, :2], self.n_sigma, ELLIPSE_POINTS)[0],
                 *ellipse_strips(lms[:k], m.landmark_cov[:k], self.n_sigma, ELLIPSE_POINTS)]
        for j, ring in enumerate(rings):
            ln = e.lines.add(type=1, thickness=0.04 if j == 0 else 0.025)  # LINE_LOOP
            _pose(ln.pose, 0.0, 0.0)
            _rgba(color, ln.color, 0.9)
            for x, y in ring[:-1]:  # the outline's last point is its first
                ln.points.add(x=float(x), y=float(y), z=0.0)
        return upd
