"""Foxglove-ready recordings: the foxglove/... channels of `demo --mcap F --foxglove` read back with the `mcap`
reader and decoded with Foxglove's own protobuf classes, and with the classes their schema data describes."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pytest
from conftest import free_port, wait_for

pytest.importorskip("foxglove_schemas_protobuf")
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf import descriptor_pool, message_factory
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from mcap.reader import make_reader

STEPS = 500
CLASSES = {"foxglove.FrameTransform": FrameTransform, "foxglove.PosesInFrame": PosesInFrame,
           "foxglove.SceneUpdate": SceneUpdate}


def lmsim(*args: str, cwd: Path, env: dict | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "lmsim_zenoh", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd, env=env)


def class_from_schema(name: str, data: bytes):
    """The message class a reader builds from the channel's schema data alone (what Foxglove does)."""
    pool = descriptor_pool.DescriptorPool()
    fds = FileDescriptorSet.FromString(data)
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("fox")
    mcap = tmp / "run.mcap"
    p = lmsim("demo", "--headless", "--steps", str(STEPS), "--seed", "3", "--out", str(tmp / "out"),
              "--mcap", str(mcap), "--foxglove", cwd=tmp)
    assert p.returncode == 0, p.stderr[-3000:]
    return mcap


def read(path: Path) -> tuple[dict, dict[str, list], dict[str, list]]:
    """(channels by topic, decoded Foxglove messages by topic with their log and publish times, JSON messages by
    topic)."""
    fox: dict[str, list] = defaultdict(list)
    js: dict[str, list] = defaultdict(list)
    channels = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        built = {}
        for schema, ch, m in reader.iter_messages(log_time_order=False):
            channels[ch.topic] = (ch, schema)
            if ch.message_encoding == "protobuf":
                assert schema.encoding == "protobuf"
                own = CLASSES[schema.name].FromString(m.data)
                cls = built.setdefault(schema.name, class_from_schema(schema.name, schema.data))
                assert cls.FromString(m.data).SerializeToString() == own.SerializeToString()
                fox[ch.topic].append((m.log_time, m.publish_time, own))
            elif ch.message_encoding == "json":
                js[ch.topic].append(json.loads(m.data))
    return channels, fox, js


def test_foxglove_channels_decode_with_foxgloves_schemas(recording: Path) -> None:
    channels, fox, js = read(recording)
    schemas = {t: s.name for t, (c, s) in channels.items() if c.message_encoding == "protobuf"}
    assert schemas == {
        "foxglove/tf": "foxglove.FrameTransform",
        "foxglove/truth/landmarks": "foxglove.SceneUpdate",
        "foxglove/truth/path": "foxglove.PosesInFrame",
        **{f"foxglove/filters/{f}/{what}": s for f in ("ekf_slam", "naive")
           for what, s in (("path", "foxglove.PosesInFrame"), ("estimate", "foxglove.SceneUpdate"))}}
    truth = {m["step"]: m for m in js["sim/truth/pose"]}
    states = {f: {m["step"]: m for m in js[f"filter/state/{f}"]} for f in ("ekf_slam", "naive")}
    counts = Counter({t: len(v) for t, v in fox.items()})
    assert counts["foxglove/tf"] == len(truth) == STEPS
    assert counts["foxglove/truth/landmarks"] == 1
    assert counts["foxglove/truth/path"] == STEPS // 10  # every 10th step
    for f in ("ekf_slam", "naive"):  # the states of steps 0, 10, ..., 500
        assert counts[f"foxglove/filters/{f}/path"] == counts[f"foxglove/filters/{f}/estimate"] == STEPS // 10 + 1
    # The vehicle frame is the true pose of each step, stamped with the step's time.
    t0 = fox["foxglove/tf"][0][0] - round(truth[1]["t"] * 1e9)  # the recording's start
    for (log_ns, _, tf), step in zip(fox["foxglove/tf"], sorted(truth), strict=True):
        x, y, yaw = truth[step]["pose"]
        assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "vehicle")
        assert (tf.translation.x, tf.translation.y) == (x, y)
        assert np.isclose(2 * np.arctan2(tf.rotation.z, tf.rotation.w), yaw)
        assert tf.timestamp.ToNanoseconds() == log_ns == t0 + round(truth[step]["t"] * 1e9)
    # The true landmarks, with their ids.
    (_, _, upd), = fox["foxglove/truth/landmarks"]
    lm = js["sim/truth/landmarks"][0]
    (e,) = upd.entities
    assert [(s.pose.position.x, s.pose.position.y) for s in e.spheres] == [tuple(p) for p in lm["xy"]]
    assert [t.text for t in e.texts] == [str(i) for i in lm["ids"]]
    # Each filter's estimate: arrow at its pose, a sphere per landmark, its ellipse and one per landmark.
    for f in ("ekf_slam", "naive"):
        by_t = {round(m["t"] * 1e9): m for m in states[f].values()}
        for log_ns, pub_ns, upd in fox[f"foxglove/filters/{f}/estimate"]:
            (e,) = upd.entities
            s = by_t[pub_ns]  # publish time: the sim time, as on every channel
            assert log_ns == t0 + pub_ns == e.timestamp.ToNanoseconds()
            assert s["step"] % 10 == 0 and e.id == f"{f}/estimate" and e.frame_id == "world"
            assert (e.arrows[0].pose.position.x, e.arrows[0].pose.position.y) == tuple(s["pose"][:2])
            assert len(e.spheres) == len(s["ids"]) and len(e.lines) == 1 + len(s["ids"])
        last = fox[f"foxglove/filters/{f}/path"][-1][2]
        assert len(last.poses) == STEPS // 10 + 1 and last.frame_id == "world"
        assert (last.poses[-1].position.x, last.poses[-1].position.y) == tuple(states[f][STEPS]["pose"][:2])
    assert len(states["ekf_slam"][STEPS]["ids"]) > 0  # the SLAM filter has landmarks to draw


def test_replay_reads_past_the_foxglove_channels(recording: Path) -> None:
    from lmsim_zenoh.tools.mcap_io import Reading, read_messages

    reading = Reading()
    keys = Counter(m.key for m in read_messages(recording, reading))
    assert not reading.truncated, reading.error
    assert not any(k.startswith("foxglove/") for k in keys), keys
    assert keys["sim/truth/pose"] == STEPS


def test_foxglove_without_its_extra_or_without_mcap_is_one_line_exit_2(tmp_path: Path) -> None:
    # A package of that name that cannot be imported stands in for a missing extra.
    fake = tmp_path / "site" / "foxglove_schemas_protobuf"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError('No module named foxglove_schemas_protobuf')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(fake.parent), os.environ.get("PYTHONPATH", "")])}
    for args in (("record", str(tmp_path / "x.mcap"), "--foxglove", "--connect", "tcp/127.0.0.1:1"),
                 ("demo", "--headless", "--steps", "10", "--mcap", str(tmp_path / "y.mcap"), "--foxglove"),
                 ("foxglove", "--connect", "tcp/127.0.0.1:1")):
        p = lmsim(*args, cwd=tmp_path, env=env, timeout=60)
        lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
        assert p.returncode == 2 and len(lines) == 1 and "[foxglove]" in lines[0], (args, p.stderr)
    assert not (tmp_path / "x.mcap").exists() and not (tmp_path / "y.mcap").exists()
    p = lmsim("demo", "--headless", "--steps", "10", "--foxglove", cwd=tmp_path, timeout=60)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2 and len(lines) == 1 and "--mcap" in lines[0], p.stderr


def test_the_live_bridge_answers_a_websocket_client(procs, router: str) -> None:
    """`lmsim foxglove` on Foxglove's WebSocket protocol: a client gets the server info, the channels'
    advertisements with their schemas, and, subscribed, the vehicle's frame of each published true pose."""
    pytest.importorskip("foxglove")
    ws_client = pytest.importorskip("websockets.sync.client")
    from lmsim_zenoh.runtime.bus import Bus, BusConfig
    from lmsim_zenoh.wire import protocol as P

    port = free_port()
    bridge = procs.start("foxglove", "--port", str(port), "--connect", router, name="foxglove")
    wait_for(lambda: "Foxglove WebSocket server on ws://127.0.0.1:" in procs.log(bridge), 30, "the bridge to listen")
    with Bus(BusConfig(connect=(router,), mode="client"), "test") as bus, \
            ws_client.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                              open_timeout=10) as ws:
        info = json.loads(ws.recv(timeout=10))
        assert info["op"] == "serverInfo", info
        pose = bus.publisher(P.TRUTH_POSE)
        pose.wait_matched(10.0)
        channels: dict[str, dict] = {}
        got: list[FrameTransform] = []
        step = 0
        deadline = 60.0
        end = time.monotonic() + deadline
        while not got and time.monotonic() < end:
            step += 1
            pose.put(P.TruthPose(step, step * 0.05, np.array([0.1 * step, 2.0, 0.5])))
            try:
                frame = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                m = json.loads(frame)
                if m["op"] == "advertise":
                    for ch in m["channels"]:
                        channels[ch["topic"]] = ch
                    if "foxglove/tf" in channels:
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": 7, "channelId": channels["foxglove/tf"]["id"]}]}))
            elif frame[0] == 1:  # a message: opcode, subscription id, log time, payload
                sub, _ = struct.unpack_from("<IQ", frame, 1)
                assert sub == 7
                got.append(FrameTransform.FromString(frame[13:]))
        tf_channel = channels["foxglove/tf"]
        assert (tf_channel["encoding"], tf_channel["schemaName"]) == ("protobuf", "foxglove.FrameTransform")
        assert got, f"no message on foxglove/tf in {deadline:.0f} s; channels {sorted(channels)}"
        tf = got[0]
        assert (tf.parent_frame_id, tf.child_frame_id, tf.translation.y) == ("world", "vehicle", 2.0)
        assert np.isclose(2 * np.arctan2(tf.rotation.z, tf.rotation.w), 0.5)
    assert procs.stop(bridge) == 0, procs.log(bridge)


def test_a_long_runs_path_messages_stay_bounded() -> None:
    from lmsim_zenoh.tools.foxglove_mcap import MAX_PATH_POSES, FoxgloveScene
    from lmsim_zenoh.wire import protocol as P

    scene = FoxgloveScene(epoch_ns=1_000, every=10)
    sizes = []
    for k in range(1, 50_001):
        for fm in scene.convert(P.TRUTH_POSE, P.TruthPose(k, k * 0.05, np.array([0.01 * k, 0.0, 0.0]))):
            if fm.topic == "foxglove/truth/path":
                sizes.append(len(fm.message.poses))
                last = PosesInFrame.FromString(fm.message.SerializeToString())
    assert len(sizes) == 5_000 and max(sizes) <= MAX_PATH_POSES
    # Every other pose dropped when the path passes the bound: still from the start to (near) the end.
    xs = [p.position.x for p in last.poses]
    assert xs[0] == pytest.approx(0.1) and xs[-1] >= 0.01 * (50_000 - 40) and np.all(np.diff(xs) > 0)
