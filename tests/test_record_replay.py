"""MCAP recording and replay: the file format (without Zenoh), then lmsim record / replay / demo --mcap,
lmsim hz and lmsim echo --raw as processes over a real router."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jsonschema
import msgpack
import numpy as np
import pytest
from conftest import ROOT, schema_for, wait_for
from mcap.reader import make_reader

from lmsim_zenoh.core.options import from_table, parse_argv, to_argv
from lmsim_zenoh.runtime.node import LocalBus
from lmsim_zenoh.runtime.registry import definition
from lmsim_zenoh.tools import mcap_io as M
from lmsim_zenoh.tools.playback import Pacer, plan, replay_stream
from lmsim_zenoh.tools.rates import RateWindow
from lmsim_zenoh.wire import protocol as P

STEPS = 300


def _local_run(steps: int = 40) -> list[tuple[str, bytes]]:
    """(key, payload) of every message of a short in-process run (sim, trajectory, ekf_slam + naive)."""
    bus = LocalBus()
    out: list[tuple[str, bytes]] = []
    bus.taps.append(lambda key, msg: out.append((key, P.encode(msg))))
    for command, table in (("sim", {"seed": 5}), ("filter", {"type": "ekf_slam,naive"}),
                           ("trajectory", {"steps": steps, "seed": 5, "fast": True})):
        d = definition(command)
        bus.add_node(d, from_table(d.options_type(table), table))
    bus.run(until=lambda: any(k == "filter/state/naive" and msgpack.unpackb(v)["step"] == steps for k, v in out[-3:]))
    grid = P.Grid(2, 3, 0.5, (-1.0, -1.0), np.eye(2, 3, dtype=bool), np.ones((2, 3), bool), b"\x89PNG")
    return [(P.GRID, P.encode(grid))] + out


def check_recording(path: Path) -> dict[str, list[bytes]]:
    """The checks of a recording every test makes: each channel's schema is its key's JSON Schema (schema
    encoding jsonschema), every JSON message validates against it, and the msgpack channel of a key
    holds the same payloads. Returns the msgpack payloads per key."""
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count > 0
        for ch in summary.channels.values():
            key = ch.metadata["key"]
            schema = summary.schemas[ch.schema_id]
            assert schema.encoding == "jsonschema"
            assert json.loads(schema.data) == schema_for(key)
            assert ch.message_encoding == ("msgpack" if ch.topic.startswith("msgpack/") else "json")
        validators = {sid: jsonschema.Draft202012Validator(json.loads(s.data)) for sid, s in summary.schemas.items()}
        as_json: dict[str, list[dict]] = {}
        raw: dict[str, list[bytes]] = {}
        for schema, ch, m in reader.iter_messages(log_time_order=False):
            key = ch.metadata["key"]
            if ch.message_encoding == "json":
                d = json.loads(m.data)
                validators[schema.id].validate(d)
                as_json.setdefault(key, []).append(d)
            else:
                P.decode(key, m.data)
                raw.setdefault(key, []).append(m.data)
    assert set(as_json) == set(raw)
    for key, payloads in raw.items():
        assert [P.to_json_compatible(msgpack.unpackb(p)) for p in payloads] == as_json[key], key
    return raw


# --------------------------------------------------------------------------- the file, without Zenoh

def test_recording_has_the_schemas_and_validates(tmp_path):
    msgs = _local_run()
    path = tmp_path / "run.mcap"
    with M.McapWriter(path, flush_s=None) as w:
        for key, payload in msgs:
            assert w.write(key, payload)
    raw = check_recording(path)
    assert sum(map(len, raw.values())) == len(msgs)
    for key in {k for k, _ in msgs}:
        assert raw[key] == [p for k, p in msgs if k == key]
    assert [r.payload for r in M.read_messages(path)] == [p for _, p in msgs]  # file order = receive order
    s = M.summarize(path)
    assert s.from_index and s.messages == 2 * len(msgs)
    # publish time = sim time: t of a per-step payload, the newest t before it for one without
    meas = [r for r in M.read_messages(path) if r.key == P.MEAS]
    assert [r.publish_time for r in meas] == [round(P.decode(P.MEAS, r.payload).t * 1e9) for r in meas]


def test_json_only_recording_replays_the_same_bytes(tmp_path):
    """Without the msgpack channels the JSON re-encodes to the original bytes (bin fields from base64)."""
    msgs = _local_run()
    path = tmp_path / "json.mcap"
    with M.McapWriter(path, keep_msgpack=False, flush_s=None) as w:
        for key, payload in msgs:
            w.write(key, payload)
    assert all(enc == "json" for _, enc, _, _ in M.summarize(path).channels)
    assert [(r.key, r.payload) for r in M.read_messages(path)] == msgs


def test_malformed_payload_is_not_recorded(tmp_path):
    path = tmp_path / "bad.mcap"
    with M.McapWriter(path, flush_s=None) as w:
        for garbage in (b"\xc1", msgpack.packb({"v": 1, "step": 1}), msgpack.packb([1, 2])):
            with pytest.raises(P.DecodeError):
                w.write(P.MEAS, garbage)
        w.write("other/key", b"\x01\x02")  # a key outside the protocol: kept as bytes, no schema
    recs = list(M.read_messages(path))
    assert [(r.key, r.payload) for r in recs] == [("other/key", b"\x01\x02")]
    assert M.summarize(path).channels == (("msgpack/other/key", "msgpack", "", 1),)


def test_a_file_cut_short_reads_up_to_its_last_chunk(tmp_path):
    """What kill -9 leaves: flushed chunks read back whole, the one in progress (or cut) is dropped."""
    msgs = _local_run()
    path = tmp_path / "cut.mcap"
    w = M.McapWriter(path, chunk_size=4096, flush_s=None)
    half = len(msgs) // 2
    for key, payload in msgs[:half]:
        w.write(key, payload)
    w.flush()
    for key, payload in msgs[half:]:
        w.write(key, payload)  # partly in chunks already written, the rest still in memory
    data = path.read_bytes()  # the file as a killed recorder leaves it (no summary, no footer)
    got = [(r.key, r.payload) for r in M.read_messages(path)]
    assert half <= len(got) < len(msgs) and got == msgs[:len(got)]
    for cut in (len(data) - 1, len(data) - 100, len(data) // 2):
        (tmp_path / "cut2.mcap").write_bytes(data[:cut])
        reading = M.Reading()
        part = [(r.key, r.payload) for r in M.read_messages(tmp_path / "cut2.mcap", reading)]
        assert part == msgs[:len(part)] and reading.truncated
    assert M.summarize(tmp_path / "cut2.mcap").messages == len(list(M.iter_records(tmp_path / "cut2.mcap")))
    w.close()
    assert [(r.key, r.payload) for r in M.read_messages(path)] == msgs


def test_not_an_mcap_file(tmp_path):
    (tmp_path / "x.mcap").write_text("hello")
    with pytest.raises(M.RecordingError, match="not an MCAP file"):
        list(M.read_messages(tmp_path / "x.mcap"))


@pytest.mark.parametrize("head", [0, 3, 7])
def test_a_recording_cut_inside_its_magic_reads_as_empty_and_truncated(tmp_path, head):
    """A recorder that has just created its file (or was killed then) leaves fewer than 8 bytes: a
    reader polling the file sees an empty, truncated recording, not "not an MCAP file"."""
    (tmp_path / "x.mcap").write_bytes(M.MAGIC[:head])
    reading = M.Reading()
    assert list(M.read_messages(tmp_path / "x.mcap", reading)) == [] and reading.truncated
    assert M.summarize(tmp_path / "x.mcap").messages == 0


def test_replay_plan_start_and_latched(tmp_path):
    msgs = _local_run(40)
    path = tmp_path / "run.mcap"
    with M.McapWriter(path, flush_s=None) as w:
        for key, payload in msgs:
            w.write(key, payload)
    every = lambda key: True  # noqa: E731
    pl = plan(path, every)
    assert pl.steps == (0, 40) and pl.skipped == 0
    assert {r.key for r in pl.first_latched} == {P.GRID, P.TRUTH_INIT, P.TRUTH_LANDMARKS}
    assert pl.keys[P.MEAS].count == 40 and pl.keys[P.MEAS].history == "full" and pl.keys[P.GRID].latched
    rest = list(replay_stream(path, every))
    assert len(pl.first_latched) + len(rest) == len(msgs)
    # --start 25: latched keys still go first, per-step payloads from step 25, commands of steps >= 25
    pl = plan(path, every, start=25)
    assert {r.key for r in pl.first_latched} == {P.GRID, P.TRUTH_INIT, P.TRUTH_LANDMARKS}
    rest = list(replay_stream(path, every, start=25))
    meas = [P.decode(P.MEAS, r.payload).step for r in rest if r.key == P.MEAS]
    assert meas == list(range(25, 41)) and pl.steps == (25, 40)
    cmds = [P.decode(P.CMD, r.payload).step for r in rest if r.key == P.CMD]
    assert min(cmds) >= 25
    assert pl.skipped == len(msgs) - len(pl.first_latched) - len(rest)
    only = plan(path, lambda k: k.startswith("sim/"))
    assert not any(k.startswith("filter/") for k in only.keys)


def test_pacer():
    p = Pacer(2.0)
    assert p.due(100.0, 0) == 100.0
    assert p.due(100.0, 1_000_000_000) == pytest.approx(100.5)  # 1 s of sim time at rate 2
    assert p.due(100.0, 500_000_000) == pytest.approx(100.5)  # never before the previous payload
    assert Pacer(float("inf")).due(7.0, 10**12) == 7.0


def test_rate_window():
    w = RateWindow(window=4)
    assert w.summary() is None
    for t in (0.0, 0.1, 0.2, 0.35, 0.4, 0.5):
        w.add(t)
    s = w.summary()  # the last 4 intervals: 0.1, 0.15, 0.05, 0.1
    assert s.window == 4 and s.rate == pytest.approx(10.0) and s.min == pytest.approx(0.05)
    assert s.max == pytest.approx(0.15) and s.std == pytest.approx(np.std([0.1, 0.15, 0.05, 0.1]))
    assert not w.fresh()
    w.add(0.6)
    assert w.fresh()


def test_word_options():
    from lmsim_zenoh.nodes.record import RecordOptions
    from lmsim_zenoh.nodes.replay import ReplayOptions

    o = parse_argv(RecordOptions, ["out.mcap", "sim/meas", "filter/state/*"])
    assert o.out == "out.mcap" and o.keys == ("sim/meas", "filter/state/*")
    assert parse_argv(RecordOptions, to_argv(o)) == o
    r = parse_argv(ReplayOptions, ["in.mcap", "--keys", "sim/**", "plan/goal", "--fast"])
    assert r.keys == ("sim/**", "plan/goal") and r.fast
    assert parse_argv(ReplayOptions, to_argv(r)) == r
    assert from_table(ReplayOptions, {"input": "x.mcap", "keys": ["sim/meas"]}).keys == ("sim/meas",)


# --------------------------------------------------------------------------- processes over Zenoh

def lmsim(*args: str, timeout: float = 60, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "lmsim_zenoh", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd)


def _tops(path: Path) -> dict[str, int]:
    """The highest step per key in a recording being written (up to its last flushed chunk)."""
    tops: dict[str, int] = {}
    for r in M.read_messages(path):
        step = msgpack.unpackb(r.payload).get("step")
        if isinstance(step, int):
            tops[r.key] = max(tops.get(r.key, -1), step)
    return tops


def _states(path: Path) -> dict[str, dict[int, bytes]]:
    out: dict[str, dict[int, bytes]] = {}
    for r in M.read_messages(path):
        if r.key.startswith(P.FILTER_STATE + "/"):
            out.setdefault(r.key, {})[P.decode(r.key, r.payload).step] = r.payload
    return out


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """A headless run of every filter kind, recorded with lmsim demo --mcap."""
    tmp = tmp_path_factory.mktemp("recording")
    r = lmsim("demo", "--headless", "--steps", str(STEPS), "--seed", "4", "--out", str(tmp / "out"),
              "--mcap", str(tmp / "run.mcap"), "--config", "filters_demo.toml", timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    return tmp / "run.mcap"


def test_headless_run_replays_bit_identical_into_fresh_filters(procs, router, tmp_path, recording):
    """Record a headless run, replay it into a fresh filter started before the replay and into one
    started after the replay began (it gets the latched keys from the cache, the steps so far from the
    history): every state equals the live run's, bit for bit."""
    live = recording
    raw = check_recording(live)
    live_states = _states(live)
    kinds = sorted(k.rsplit("/", 1)[1] for k in live_states)  # filters_demo.toml: every kind, named as its kind
    assert {"ekf_slam", "ekf_loc", "ekf_map", "naive"} <= set(kinds)
    assert all(sorted(s) == list(range(STEPS + 1)) for s in live_states.values())
    assert len(raw[P.MEAS]) == STEPS and len(raw[P.TRUTH_INIT]) == 1

    common = ["--connect", router]
    rec_path = tmp_path / "replayed.mcap"
    rec = procs.start("record", str(rec_path), "filter/state/*", *common, "--flush", "0.2")
    wait_for(lambda: "recording filter/state/*" in procs.log(rec), 20, "the recorder")
    f1 = procs.start("filter", "--type", ",".join(kinds), *common)
    wait_for(lambda: "waiting for sim/truth/init" in procs.log(f1), 20, "the filter")
    # 15 s of sim time at 5x: the late filter starts while the replay goes on
    rp = procs.start("replay", str(live), "--rate", "5", "--keys", "sim/**", "--linger", "60", *common)
    wait_for(lambda: "replaying" in procs.log(rp), 30, "the replay to begin")
    late = procs.start("filter", "--type", "ekf_slam,naive", "--name", "late_slam,late_naive", *common)
    names = (*kinds, "late_slam", "late_naive")
    wait_for(lambda: rec_path.exists() and all(_tops(rec_path).get(f"filter/state/{n}", -1) >= STEPS
                                               for n in names), 60, "every filter to reach the last step")
    assert procs.stop(rec) == 0
    got = _states(rec_path)
    for n in kinds:
        assert got[f"filter/state/{n}"] == live_states[f"filter/state/{n}"], n  # the same bytes, every step
    for n, like in (("late_slam", "ekf_slam"), ("late_naive", "naive")):
        mine = {s: {**msgpack.unpackb(p), "filter": like} for s, p in got[f"filter/state/{n}"].items()}
        assert mine == {s: msgpack.unpackb(p) for s, p in live_states[f"filter/state/{like}"].items()}, n
    assert "lost" not in procs.log(late).lower()
    procs.stop(rp)


def test_replay_rate_and_start(procs, router, recording):
    """--rate 20 plays the 15 s of sim time in about 0.75 s; --start 250 publishes the latched keys and
    steps 250-300 only."""
    rec = procs.start("record", str(recording.parent / "rate.mcap"), "sim/**", "--connect", router, "--live")
    wait_for(lambda: "recording sim/**" in procs.log(rec), 20, "the recorder")
    r = lmsim("replay", str(recording), "--rate", "20", "--start", "250", "--keys", "sim/**", "--linger", "0",
              "--connect", router)
    assert r.returncode == 0, r.stderr
    line = next(ln for ln in r.stderr.splitlines() if "replayed" in ln and "payloads in" in ln)
    wall = float(line.split("payloads in ")[1].split(" s")[0])
    assert 0.9 * 50 * 0.05 / 20 <= wall < 10, line  # 50 steps of 0.05 s at 20x: 0.125 s, at least
    tops = {}
    wait_for(lambda: (tops.update(_tops(recording.parent / "rate.mcap")) or tops.get(P.MEAS, 0) >= STEPS), 20,
             "the replayed steps")
    assert procs.stop(rec) == 0
    got = list(M.read_messages(recording.parent / "rate.mcap"))
    assert {r.key for r in got} >= {P.TRUTH_INIT, P.TRUTH_LANDMARKS, P.MEAS}
    assert [P.decode(P.MEAS, r.payload).step for r in got if r.key == P.MEAS] == list(range(250, STEPS + 1))


def test_record_late_start_survives_kill_9_and_closes_on_signals(procs, router, tmp_path):
    common = ["--connect", router]
    procs.start("sim", *common, "--seed", "2")
    traj = procs.start("trajectory", *common, "--steps", "100000", "--seed", "2")  # real time: 20 steps/s
    probe = tmp_path / "probe.mcap"
    first = procs.start("record", str(probe), "sim/truth/pose", *common, "--live")
    wait_for(lambda: probe.exists() and _tops(probe).get(P.TRUTH_POSE, 0) >= 5, 30, "the sim to run")
    procs.stop(first)
    # started late: the latched keys come from their publisher's cache, the steps so far from the history
    killed = tmp_path / "killed.mcap"
    rec = procs.start("record", str(killed), *common, "--flush", "0.2")
    wait_for(lambda: killed.exists() and _tops(killed).get(P.TRUTH_POSE, 0) >= 40, 30, "40 steps recorded")
    os.kill(rec.pid, signal.SIGKILL)
    rec.wait(10)
    assert not M.summarize(killed).from_index  # no summary section: the file was never finished
    reading = M.Reading()
    recs = list(M.read_messages(killed, reading))
    keys = {r.key for r in recs}
    assert {P.TRUTH_INIT, P.TRUTH_LANDMARKS, P.MEAS, P.TRUTH_POSE, P.CMD} <= keys
    for r in recs:
        P.decode(r.key, r.payload)
    poses = [P.decode(P.TRUTH_POSE, r.payload).step for r in recs if r.key == P.TRUTH_POSE]
    assert poses[:5] == [1, 2, 3, 4, 5] and poses == sorted(poses)  # from step 1, out of the history
    assert M.summarize(killed).messages == 2 * len(recs)
    for sig in (signal.SIGINT, signal.SIGTERM):
        path = tmp_path / f"{sig.name}.mcap"
        rec = procs.start("record", str(path), "sim/**", *common)
        wait_for(lambda p=path: p.exists() and P.MEAS in _tops(p), 30, "steps recorded")
        os.kill(rec.pid, sig)
        assert rec.wait(10) == 0, procs.log(rec)
        with open(path, "rb") as fh:
            s = make_reader(fh).get_summary()
        assert s is not None and s.statistics.message_count > 0
        check_recording(path)
    procs.stop(traj)


def test_hz_of_a_real_time_run(procs, router):
    common = ["--connect", router]
    procs.start("sim", *common)
    traj = procs.start("trajectory", *common, "--steps", "100000")  # 1/dt = 20 commands per second
    r = lmsim("hz", "sim/meas", "-n", "4", "--period", "1.5", *common, timeout=60)
    assert r.returncode == 0, r.stderr
    rates = [float(ln.split("average rate:")[1]) for ln in r.stdout.splitlines() if "average rate:" in ln]
    assert rates and 16 < rates[-1] < 24, r.stdout
    assert "min:" in r.stdout and "std dev:" in r.stdout
    procs.stop(traj)


def test_echo_raw_prints_the_msgpack_bytes(procs, router, zsession):
    procs.start("sim", "--connect", router)
    r = lmsim("echo", "sim/truth/init", "--raw", "-n", "1", "--connect", router)
    assert r.returncode == 0, r.stderr
    line = json.loads(r.stdout.splitlines()[0])
    payload = bytes.fromhex(line.pop("msgpack"))
    assert line.pop("key") == P.TRUTH_INIT
    assert line == P.to_json_compatible(P.decode(P.TRUTH_INIT, payload).to_wire())
    # a malformed payload is printed too, with its bytes and the reason
    echo = procs.start("echo", "sim/meas", "--raw", "-n", "1", "--connect", router)
    pub = zsession.declare_publisher("sim/meas")  # the garbage is put until the echo has printed one
    deadline = time.monotonic() + 20
    while echo.poll() is None and time.monotonic() < deadline:
        pub.put(b"\xc1garbage")
        time.sleep(0.2)
    assert echo.wait(10) == 0
    out = json.loads(procs.log(echo).splitlines()[-1])
    assert out["msgpack"] == b"\xc1garbage".hex() and "malformed payload" in out["error"]
    pub.undeclare()


@pytest.mark.parametrize("argv,needle", [
    (["replay", "missing.mcap"], "no such file"),
    (["replay", "README.md"], "not an MCAP file"),
    (["replay", "x.mcap", "--rate", "0"], "--rate"),
    (["replay", "x.mcap", "--keys", "a/**/*$x"], "bad key"),
    (["record", "/nonexistent-dir/x.mcap"], "no such directory"),
    (["record", "x.mcap", "sim/**/*$x"], "bad key"),
    (["record"], "required: OUT.mcap"),
    (["hz"], "required: key"),
    (["hz", "sim/meas", "--window", "0"], "--window"),
])
def test_user_mistakes_give_one_line_and_exit_2(argv, needle, tmp_path):
    if argv[:2] == ["replay", "x.mcap"]:
        shutil.copy(ROOT / "README.md", tmp_path / "x.mcap")
    r = lmsim(*argv, cwd=ROOT if "README.md" in argv else tmp_path, timeout=30)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], r.stderr
