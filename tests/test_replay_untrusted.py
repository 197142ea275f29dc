"""A recording is untrusted input (issue 25 item 4): lmsim replay of crafted MCAP files, each written here
with the mcap library, run as a process over a real router with a raw subscriber on ``**``. Each ends
with one clear line and its exit status, publishes nothing outside the selection, never prints a
traceback, and stays below a stated peak RSS (read from the child's rusage)."""

from __future__ import annotations

import functools
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import pytest
import zstandard
from conftest import ROOT, wait_for
from mcap.data_stream import RecordBuilder
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message
from mcap.writer import CompressionType, Writer

from lmsim_zenoh.tools import mcap_io as M

PEAK_RSS_MB = 300  # a replay of any of these files stays below this (a clean replay takes about 80 MB)
STEPS = 200


def _hwm_mb(pid: int) -> float | None:
    """The process's own peak RSS (VmHWM of its address space since its exec), or None once it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError):
        return None
    return None


def replay(path: Path, *args: str, tmp: Path) -> tuple[int, str, float]:
    """(exit status, stderr, peak RSS in MB) of ``lmsim replay path args``.

    The peak is sampled from /proc every 5 ms while the child runs, not taken from wait4's ``ru_maxrss``: on
    Linux that starts from the parent's RSS at the fork (kept across exec), which in a whole-suite pytest
    process is over 500 MB whatever the child does."""
    err = tmp / f"{path.stem}.err"
    peak = 0.0
    with open(err, "w") as fh:
        p = subprocess.Popen([sys.executable, "-m", "lmsim_zenoh", "replay", str(path), "--fast", "--linger", "0",
                              *args], stdout=subprocess.DEVNULL, stderr=fh, stdin=subprocess.DEVNULL, cwd=ROOT)
        try:
            while p.poll() is None:
                peak = max(peak, _hwm_mb(p.pid) or 0.0)
                time.sleep(0.005)
        finally:
            if p.poll() is None:
                p.kill()
            p.wait(30)
    print(f"{path.name} {' '.join(args[:2])}: exit {p.returncode}, peak RSS {peak:.0f} MB")
    return p.returncode, err.read_text(), peak


def lines(stderr: str) -> list[str]:
    assert "Traceback" not in stderr, stderr
    return [ln for ln in stderr.splitlines() if ln.strip()]


def one_error(stderr: str) -> str:
    errs = [ln for ln in lines(stderr) if " ERROR " in ln or ": error:" in ln]
    assert len(errs) == 1, stderr
    return errs[0]


def meas(step: int) -> bytes:
    return msgpack.packb({"v": 1, "step": step, "t": step * 0.05, "cmd": [0.1, 0.0], "ids": [], "ranges": [],
                          "bearings": []})


def writer(path: Path, chunk_size: int = 4096) -> tuple[Writer, object]:
    fh = open(path, "wb")
    w = Writer(fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
    w.start(profile="", library="test")
    return w, fh


def add_meas(w: Writer, steps: int = STEPS) -> None:
    ch = w.register_channel("msgpack/sim/meas", "msgpack", 0, {"key": "sim/meas", "latched": "false",
                                                                 "history": "full"})
    for i in range(1, steps + 1):
        w.add_message(ch, log_time=i, publish_time=round(i * 0.05e9), data=meas(i), sequence=i)


def finish(w: Writer, fh) -> None:
    w.finish()
    fh.close()


@pytest.fixture
def heard(zsession):
    """Every key a raw subscriber on ``**`` receives a put on."""
    keys: list[str] = []
    lock = threading.Lock()

    def on(s) -> None:
        with lock:
            keys.append(str(s.key_expr))

    sub = zsession.declare_subscriber("**", on)
    yield keys
    sub.undeclare()


def test_a_channel_named_wildcard_is_never_published(tmp_path, router, heard):
    path = tmp_path / "star.mcap"
    w, fh = writer(path)
    add_meas(w)
    for key, d in (("**", {"v": 1, "x": 1.0, "y": 2.0}), ("plan/goal", {"v": 1, "x": 1.0, "y": 2.0}),
                   ("sim/cmd", {"v": 1, "fwd": 0.1, "ang": 0.0})):  # the last two: not selected by --keys sim/meas
        ch = w.register_channel("msgpack/" + key, "msgpack", 0, {"key": key})
        w.add_message(ch, log_time=STEPS + 1, publish_time=STEPS, data=msgpack.packb(d))
    finish(w, fh)
    code, err, rss = replay(path, "--keys", "sim/meas", "--connect", router, tmp=tmp_path)
    assert code == 0, err
    wait_for(lambda: heard.count("sim/meas") >= STEPS, 20, "the replayed steps")
    assert set(heard) == {"sim/meas"}, set(heard)
    assert rss < PEAK_RSS_MB
    # without --keys: every protocol key is replayed, the '**' channel is left out, and the exit says so
    code, err, _ = replay(path, "--connect", router, tmp=tmp_path)
    line = one_error(err)
    assert code == 1 and "left out 1 payloads" in line and "'**' (a wildcard)" in line, err
    # --any-key adds keys outside the protocol, never a wildcard
    code, err, _ = replay(path, "--any-key", "--connect", router, tmp=tmp_path)
    line = one_error(err)
    assert code == 1 and "'**' (a wildcard)" in line and "--any-key replays" not in line, err
    assert "**" not in heard


@functools.cache
def inflating_chunk() -> bytes:
    """zstd data of about 40 KB that inflates to a 1.2 GB message record on channel 1."""
    big = 1200 << 20
    inner = RecordBuilder()
    Message(channel_id=1, sequence=0, log_time=0, publish_time=0, data=b"").write(inner)
    msg = bytearray(inner.end())
    msg[1:9] = (22 + big).to_bytes(8, "little")  # the record's length: its 22 bytes of fields + big of data
    zc = zstandard.ZstdCompressor(level=3).compressobj()
    parts = [zc.compress(bytes(msg))]
    zeros = bytes(16 << 20)
    parts += [zc.compress(zeros) for _ in range(big // len(zeros))]
    parts.append(zc.flush())
    data = b"".join(parts)
    assert len(data) < 100_000
    return data


@pytest.mark.parametrize("stated", [1200 << 20, 1024], ids=["states-1.2GB", "lies-1KB"])
def test_a_chunk_that_inflates_is_not_decompressed(tmp_path, router, stated):
    """A 1.2 GB chunk compressed to about 40 KB: refused by its stated size, or, when it states 1 KB,
    decompressed only to 1 KB + 1 byte."""
    b = RecordBuilder()
    Header(profile="", library="test").write(b)
    Channel(id=1, schema_id=0, topic="msgpack/sim/meas", message_encoding="msgpack",
            metadata={"key": "sim/meas"}).write(b)
    data = inflating_chunk()
    Chunk(compression="zstd", data=data, message_start_time=0, message_end_time=0, uncompressed_crc=0,
          uncompressed_size=stated).write(b)
    DataEnd(data_section_crc=0).write(b)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(b)
    path = tmp_path / "inflate.mcap"
    path.write_bytes(M.MAGIC + b.end() + M.MAGIC)
    code, err, rss = replay(path, "--connect", router, tmp=tmp_path)
    line = one_error(err)
    assert code == 1, err
    assert ("states 1,200 MiB uncompressed, over the limit of 64 MiB" if stated > 1024
            else "inflates to more than its stated 1,024 bytes") in line, line
    assert rss < PEAK_RSS_MB, rss


def _junk_json(path: Path) -> None:
    w, fh = writer(path)
    add_meas(w, 10)
    sid = w.register_schema("lmsim.sim_cmd", "jsonschema", b"{not json")
    ch = w.register_channel("sim/cmd", "json", sid, {"key": "sim/cmd", "latched": "maybe", "history": "{"})
    w.add_message(ch, log_time=11, publish_time=11, data=b'{"v": 1')
    w.add_metadata("lmsim", {"namespace": "{junk"})
    finish(w, fh)


def _bad_key(key: str):
    def make(path: Path) -> None:
        w, fh = writer(path)
        add_meas(w, 10)
        ch = w.register_channel("msgpack/" + key, "msgpack", 0, {"key": key})
        w.add_message(ch, log_time=11, publish_time=11, data=meas(11))
        finish(w, fh)
    return make


def _absurd_time(path: Path) -> None:
    w, fh = writer(path)
    ch = w.register_channel("msgpack/sim/meas", "msgpack", 0, {"key": "sim/meas"})
    w.add_message(ch, log_time=1, publish_time=50_000_000, data=meas(1))
    w.add_message(ch, log_time=2, publish_time=2**64 - 1, data=meas(2))
    w.add_message(ch, log_time=3, publish_time=150_000_000, data=meas(3))
    finish(w, fh)


def _many_channels(path: Path) -> None:
    w, fh = writer(path, chunk_size=1 << 20)
    add_meas(w, 10)
    for i in range(10_000):
        ch = w.register_channel(f"msgpack/x/k{i}", "msgpack", 0, {"key": f"x/k{i}"})
        w.add_message(ch, log_time=11, publish_time=11, data=b"\x80")
    finish(w, fh)


def _malformed_meas(path: Path) -> None:
    """A sim/meas payload its decoder refuses, among good ones: every subscriber would drop it as malformed."""
    w, fh = writer(path)
    ch = w.register_channel("msgpack/sim/meas", "msgpack", 0, {"key": "sim/meas", "latched": "false",
                                                                 "history": "full"})
    for i in range(1, 11):
        data = msgpack.packb({"v": 1, "step": i, "t": "soon"}) if i == 5 else meas(i)
        w.add_message(ch, log_time=i, publish_time=round(i * 0.05e9), data=data, sequence=i)
    finish(w, fh)


@pytest.mark.parametrize("make,needle", [
    (_junk_json, "a JSON message on sim/cmd is not valid JSON"),
    (_bad_key(""), "'' (empty or unprintable)"),
    (_bad_key("sim//meas"), "'sim//meas' (an empty chunk)"),
    (_bad_key("sim/$*"), "'sim/$*' (a wildcard)"),
    (_absurd_time, "has publish time 18446744073709551615 ns"),
    (_many_channels, f"more than {M.MAX_CHANNELS} channels"),
    (_malformed_meas, "left out 1 payloads on keys it does not replay: 'sim/meas' (malformed payload)"),
], ids=["junk-json", "empty-key", "empty-chunk", "wildcard", "time-2^64-1", "10000-channels", "malformed-payload"])
def test_a_malformed_file_gives_one_line_and_exit_1(tmp_path, router, heard, make, needle):
    path = tmp_path / "bad.mcap"
    make(path)
    code, err, rss = replay(path, "--connect", router, tmp=tmp_path)
    line = one_error(err)
    assert code == 1 and needle in line and "replayed only" in line, err
    assert rss < PEAK_RSS_MB, rss
    assert all(k == "sim/meas" for k in heard), set(heard)


def test_a_truncated_file_says_how_much_it_replayed(tmp_path, router):
    path = tmp_path / "whole.mcap"
    w, fh = writer(path)
    add_meas(w, 2000)
    finish(w, fh)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 10])
    code, err, rss = replay(path, "--connect", router, tmp=tmp_path)
    assert code == 0 and not [ln for ln in lines(err) if " ERROR " in ln], err
    code, err, rss = replay(cut, "--connect", router, tmp=tmp_path)
    line = one_error(err)
    assert code == 1 and "replayed only" in line and "could not be read past that" in line, err
    n = int(line.split("replayed only ")[1].split()[0])
    assert 0 < n < 2000 and f"(up to step {n})" in line, line
    assert rss < PEAK_RSS_MB, rss


def test_the_reader_caps_without_zenoh(tmp_path):
    """The same caps, on the reading functions alone (no process): what stops, and why."""
    path = tmp_path / "many.mcap"
    _many_channels(path)
    reading = M.Reading()
    assert sum(1 for _ in M.read_messages(path, reading)) == 10 + M.MAX_CHANNELS - 1  # sim/meas has one
    assert reading.truncated and reading.error == f"more than {M.MAX_CHANNELS} channels"
    assert len(reading.channels) == M.MAX_CHANNELS


def test_the_writer_records_a_bounded_number_of_keys(tmp_path, caplog):
    """10^5 distinct foreign keys: the protocol's keys are always recorded, at most MAX_OTHER_KEYS filter
    keys and as many foreign ones; one warning, then a count; the file stays readable and small."""
    w = M.McapWriter(tmp_path / "flood.mcap", flush_s=None)
    with caplog.at_level("WARNING", "lmsim.mcap"):
        for i in range(100_000):
            w.write(f"forged/k{i}", b"\x80")
        for i in range(M.MAX_OTHER_KEYS + 5):  # the filters have a budget of their own
            assert w.write(f"filter/state/f{i}", b"\x80", msg=object()) == (i < M.MAX_OTHER_KEYS)
        assert w.write("sim/meas", meas(1), msg=object())  # a protocol key, after the flood
        w.close()
    assert len([r for r in caplog.records if "leaving out" in r.getMessage()]) == 1
    assert w.left_out.total() == 100_000 - M.MAX_OTHER_KEYS + 5
    assert w.left_out_status().startswith(f"left out {100_000 - M.MAX_OTHER_KEYS + 5} payloads on more than")
    s = M.summarize(tmp_path / "flood.mcap")
    assert len(s.channels) <= 2 * M.MAX_OTHER_KEYS + M.MAX_OTHER_KEYS + 2
    assert any(topic == "msgpack/sim/meas" for topic, *_ in s.channels)


def test_lmsim_record_says_what_it_left_out(procs, router, zsession, tmp_path):
    """A flood of distinct keys on a running lmsim record: one warning, then the count in its last line."""
    out = tmp_path / "rec.mcap"
    rec = procs.start("record", str(out), "--connect", router, "--live")
    wait_for(lambda: "recording **" in procs.log(rec), 20, "the recorder")
    n = M.MAX_OTHER_KEYS + 500
    for i in range(n):
        zsession.put(f"forged/k{i}", b"\x80")
    wait_for(lambda: "leaving out" in procs.log(rec), 20, "the recorder's warning")
    wait_for(lambda: len({r.key for r in M.read_messages(out)}) == M.MAX_OTHER_KEYS, 20, "the keys recorded")
    assert procs.stop(rec) == 0
    log = procs.log(rec)
    assert log.count("leaving out") == 1 and "Traceback" not in log, log
    last = [ln for ln in log.splitlines() if "wrote" in ln][-1]
    assert f"left out 500 payloads on 500 keys past the bound of {M.MAX_OTHER_KEYS}" in last, last
