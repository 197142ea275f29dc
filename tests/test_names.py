"""Names are names, never paths (issue 25): a filter name off the wire is checked by the one name rule, a
filter/state/<name> key must carry that name, the recorder writes only inside --out and only the filters the
run plan expects, and untrusted keys reach a log line only escaped and bounded.

The flood is measured where the issue measured it: a headless ``lmsim demo`` on the bus, with a raw Zenoh
session putting well-formed forged states of the run's own id while it runs."""

from __future__ import annotations

import json
import os
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import msgpack
import numpy as np
import pytest
from conftest import free_port, raw_session, wait_for, wait_port

from lmsim_zenoh.wire import protocol as P

STEPS, SEED = 3000, 5
EVIL = "evil\n\x1b[31mERROR lmsim.demo: forged-line\x1b]0;pwned\x07"  # a newline, an ANSI colour, an OSC title
N_FLOOD = 500  # distinct valid-looking names
# Names the name rule refuses: paths, dots only, a log-line forgery, too long, other characters, not a string.
BAD_NAMES = ["/tmp/lmsim-forged/abs", "../../escape", "..", ".", "a/b", EVIL, "", "x" * (P.MAX_NAME + 1), "a b", "ü",
             "*", "a\u202eb", 7, None]
GOOD_NAMES = ["ekf_slam", "naive", "a.b", "x" * P.MAX_NAME, "-", "_.", "truth"]  # "truth": a name; reserved later


def state_payload(name: str, run: str | None, step: int = 1) -> bytes:
    """A well-formed filter/state payload (msgpack, the right fields and run id) of filter ``name``."""
    d = {"v": 1, "step": step, "t": step * 0.05, "filter": name, "pose": [0.0, 0.0, 0.0],
         "pose_cov": [0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.01], "ids": [], "landmarks": [], "landmark_cov": []}
    return msgpack.packb({**d, "run": run} if run else d)


def smoothed_payload(name: str, run: str | None, step: int = 2) -> bytes:
    d = {"v": 1, "step": step, "t": step * 0.05, "filter": name, "first_step": 1, "poses": [[0.0, 0.0, 0.0]] * step}
    return msgpack.packb({**d, "run": run} if run else d)


def forgeries(tmp: Path, run: str, n_valid: int = N_FLOOD) -> list[tuple[str, bytes]]:
    """(key, payload) of every forged name: paths (absolute, up the tree), the outputs' own names, a
    log-line forgery, a key that is not the payload's name, and ``n_valid`` valid-looking names."""
    out: list[tuple[str, bytes]] = []
    for key, name in ((f"{P.FILTER_STATE}/abs", str(tmp / "outside" / "abs")), (f"{P.FILTER_STATE}/up", "../../escape"),
                      (f"{P.FILTER_STATE}/truth", "truth"), (f"{P.FILTER_STATE}/summary", "summary"),
                      (f"{P.FILTER_STATE}/naive_smoothed", "naive_smoothed"), (f"{P.FILTER_STATE}/{EVIL}", EVIL),
                      (f"{P.FILTER_STATE}/naive", "truth")):  # a real filter's key, another name
        out.append((key, state_payload(name, run)))
    for key, name in ((f"{P.FILTER_SMOOTHED}/truth", "truth"), (f"{P.FILTER_SMOOTHED}/up", "../../escape")):
        out.append((key, smoothed_payload(name, run)))
    out += [(f"{P.FILTER_STATE}/forged{i:04d}", state_payload(f"forged{i:04d}", run)) for i in range(n_valid)]
    return out


def outside_targets(tmp: Path, out: Path) -> list[Path]:
    """Where the forged names would have written on the base code."""
    return [tmp / "outside" / "abs.tum", (out / "../../escape.tum").resolve(), (out / "../../escape_smoothed.tum")
            .resolve()]


# --------------------------------------------------------------------------- a headless demo on the bus

@dataclass
class Watch:
    """The demo's peak resident memory (kB) and open files, read from /proc while it runs."""

    pid: int
    rss_kb: int = 0
    fds: int = 0
    samples: int = 0
    _stop: threading.Event = field(default_factory=threading.Event)

    def __post_init__(self) -> None:
        self._t = threading.Thread(target=self._loop, daemon=True)
        self._t.start()

    def read(self) -> tuple[int, int] | None:
        try:
            status = Path(f"/proc/{self.pid}/status").read_text()
            fds = len(os.listdir(f"/proc/{self.pid}/fd"))
        except (FileNotFoundError, ProcessLookupError):
            return None
        rss = [int(line.split()[1]) for line in status.splitlines() if line.startswith("VmRSS:")]
        return (rss[0], fds) if rss else None  # None: a zombie, the demo has ended

    def _loop(self) -> None:
        while not self._stop.wait(0.02):
            got = self.read()
            if got is None:
                return
            self.rss_kb, self.fds = max(self.rss_kb, got[0]), max(self.fds, got[1])
            self.samples += 1

    def stop(self) -> None:
        self._stop.set()
        self._t.join(5)


@dataclass
class DemoRun:
    rc: int
    out: Path
    log: str
    watch: Watch
    flood_top: int | None = None  # the truth's step when the last forgery was put (None: no flood)
    flood_s: float = 0.0


def run_demo(procs, tmp: Path, name: str, flood: bool, n_valid: int = N_FLOOD, steps: int = STEPS,
             extra: tuple[str, ...] = ()) -> DemoRun:
    """A headless demo (default launch file) on its own loopback port; with ``flood``, a raw session puts
    the forgeries once the run steps, with the run's id read from sim/truth/init."""
    import zenoh
    from test_nodes import Capture

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    out = tmp / "runs" / name
    p = procs.start("demo", "--headless", "--steps", str(steps), "--seed", str(SEED), "--out", str(out),
                    "--listen", ep, *extra, name=f"demo-{name}")
    watch = Watch(p.pid)
    top, took = None, 0.0
    if flood:
        wait_port(port, 30)
        s = raw_session(ep)
        try:
            cap = Capture(s, f"{P.TRUTH_POSE}")
            wait_for(lambda: cap.by_key(P.TRUTH_INIT), 60, "sim/truth/init")
            run = P.decode(P.TRUTH_INIT, cap.by_key(P.TRUTH_INIT)[-1]).run
            wait_for(lambda: cap.by_key(P.TRUTH_POSE), 60, "the run to step")  # during the run, not before it
            t0 = time.monotonic()
            for key, payload in forgeries(tmp, run, n_valid):
                s.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
            took = time.monotonic() - t0
            top = max(cap.steps(P.TRUTH_POSE), default=0)
            assert p.poll() is None, "the demo ended before the flood did: not a test of a running demo"
            rc = p.wait(180)
            cap.close()
        finally:
            s.close()
    else:
        rc = p.wait(180)
    watch.stop()
    return DemoRun(rc, out, procs.log(p), watch, top, took)


@pytest.fixture(scope="module")
def clean_and_forged(tmp_path_factory):
    """The clean run and the flooded run of the same seed (one after the other: two shared cores)."""
    from conftest import Procs

    tmp = tmp_path_factory.mktemp("names")
    (tmp / "outside").mkdir()
    procs = Procs(tmp)
    try:
        clean = run_demo(procs, tmp, "clean", flood=False)
        forged = run_demo(procs, tmp, "forged", flood=True)
    finally:
        procs.close()
    return tmp, clean, forged


def test_a_forged_name_flood_changes_nothing_of_the_run(clean_and_forged):
    tmp, clean, forged = clean_and_forged
    assert clean.rc == 0, clean.log[-3000:]
    assert forged.rc == 0, forged.log[-3000:]
    assert forged.flood_top is not None and forged.flood_top < STEPS, forged.flood_top  # put while it ran
    # Nothing outside --out, nothing more in it, and the real filters' files are the clean run's bit for bit.
    for target in outside_targets(tmp, forged.out):
        assert not target.exists(), target
    assert not any((tmp / "outside").iterdir())
    assert sorted(os.listdir(forged.out)) == sorted(os.listdir(clean.out))
    for f in ("truth.tum", "ekf_slam.tum", "naive.tum"):
        assert (forged.out / f).read_bytes() == (clean.out / f).read_bytes(), f
    s = json.loads((forged.out / "summary.json").read_text())
    assert set(s["filters"]) == {"ekf_slam", "naive"}
    ignored = s["ignored_states"]
    assert ignored["unexpected_filter"] == N_FLOOD, ignored
    assert ignored["reserved_name"] == 4, ignored  # truth, summary, naive_smoothed; the smoothed "truth"
    assert ignored["malformed"] >= 4, ignored  # the paths, the escapes, a key that is not its name
    assert json.loads((clean.out / "summary.json").read_text())["ignored_states"] == {}


def test_a_forged_name_never_reaches_the_log_raw(clean_and_forged):
    _, _, forged = clean_and_forged
    log = forged.log
    assert "\x1b" not in log and "\x07" not in log
    for line in log.splitlines():
        if "forged-line" in line:  # only ever as the escaped text of the one key it came in
            assert "\\n" in line.split("forged-line")[0], line
    # One warning per ignored name up to a bound, then one line for the rest; never 500 lines.
    from lmsim_zenoh.tools.scoring import NAMED_IGNORED

    named = [ln for ln in log.splitlines() if "ignoring filter '" in ln]
    assert len(named) == NAMED_IGNORED, named
    assert sum("ignoring further filter names" in ln for ln in log.splitlines()) == 1


def test_a_forged_name_flood_costs_the_demo_no_memory_or_files(clean_and_forged):
    _, clean, forged = clean_and_forged
    print(f"clean: peak RSS {clean.watch.rss_kb / 1024:.0f} MB, {clean.watch.fds} fds; forged ({N_FLOOD} names, "
          f"put in {forged.flood_s:.2f} s): peak RSS {forged.watch.rss_kb / 1024:.0f} MB, {forged.watch.fds} fds")
    assert clean.watch.samples > 5 and forged.watch.samples > 5
    assert forged.watch.fds <= clean.watch.fds + 8
    assert forged.watch.rss_kb <= clean.watch.rss_kb + 24 * 1024


# --------------------------------------------------------------------------- the decoder (no Zenoh)

@pytest.mark.parametrize("name", BAD_NAMES, ids=repr)
def test_a_filter_name_off_the_rule_is_a_decode_error(name):
    for key, payload in ((P.FILTER_STATE, state_payload(name, None)),
                         (P.FILTER_SMOOTHED, smoothed_payload(name, None))):
        with pytest.raises(P.DecodeError, match="'filter' must be") as e:
            P.decode(f"{key}/x", payload)
        assert P.printable(str(e.value)) == str(e.value) and "escape" not in str(e.value)  # never quotes it


@pytest.mark.parametrize("name", GOOD_NAMES)
def test_a_filter_name_by_the_rule_decodes_on_its_own_key(name):
    assert P.decode(f"{P.FILTER_STATE}/{name}", state_payload(name, None)).filter == name
    assert P.decode(f"{P.FILTER_SMOOTHED}/{name}", smoothed_payload(name, None)).filter == name


def test_a_payload_whose_key_ends_in_another_name_is_a_decode_error():
    for key, payload in ((P.FILTER_STATE, state_payload("truth", None)),
                         (P.FILTER_SMOOTHED, smoothed_payload("a", None))):
        for k in (f"{key}/naive", key, f"{key}/", f"{key}/truth/x"):
            with pytest.raises(P.DecodeError, match="last chunk"):
                P.decode(k, payload)


def test_the_schemas_state_the_name_rule():
    import jsonschema
    from conftest import schema_for

    for key, payload in ((P.FILTER_STATE, state_payload), (P.FILTER_SMOOTHED, smoothed_payload)):
        schema = schema_for(f"{key}/x")
        for name in BAD_NAMES + GOOD_NAMES:
            d = msgpack.unpackb(payload(name, None))
            ok = jsonschema.Draft202012Validator(schema).is_valid(d)
            assert ok == P.valid_name(name), (key, name)


def test_printable_escapes_every_control_and_bounds_the_length():
    for raw, shown in (("a\nb", "a\\nb"), ("\r", "\\r"), ("\t", "\\t"), ("\x1b[31m", "\\x1b[31m"),
                       ("\x1b]0;t\x07", "\\x1b]0;t\\x07"), ("\x9b2J", "\\x9b2J"), ("\u202e", "\\u202e"),
                       ("\u2028", "\\u2028"), ("\x00", "\\x00"), ("plain text/with:all (printable)", None)):
        assert P.printable(raw) == (shown or raw)
    cut = P.printable("x" * 1000, 50)
    assert cut.startswith("x" * 50) and cut.endswith("(+950 chars)") and len(cut) < 70
    assert P.printable(EVIL).isprintable() and len(P.printable("\x1b" * 10_000)) < 1000


def test_a_log_record_is_one_printable_line_whoever_formatted_it():
    import io
    import logging

    from lmsim_zenoh.cli import ONE_LINE

    buf = io.StringIO()
    h = logging.StreamHandler(buf)
    h.addFilter(ONE_LINE)
    lg = logging.getLogger("test.names.oneline")
    lg.addHandler(h)
    lg.propagate = False
    lg.setLevel(logging.INFO)
    try:
        lg.warning("dropped malformed payload on %s: %s", f"{P.FILTER_STATE}/{EVIL}", "why")  # as the bus logs it
        lg.warning(f"formatted first: {EVIL}")
        lg.info("plain %d", 3)
    finally:
        lg.removeHandler(h)
    lines = buf.getvalue().splitlines()
    assert len(lines) == 3 and all(ln.isprintable() for ln in lines), lines
    assert lines[0] == "dropped malformed payload on filter/state/evil\\n\\x1b[31mERROR lmsim.demo: forged-line" \
        "\\x1b]0;pwned\\x07: why" and lines[2] == "plain 3"


# --------------------------------------------------------------------------- the recorder (no Zenoh)

def _feed(rec, steps: int, forged: list[tuple[str, object]] = (), every: int = 7) -> None:
    """A small run's truth and the states of ekf_slam, with the ``forged`` (key, message) pairs in between."""
    rec.on_message(P.TRUTH_INIT, P.TruthInit(np.zeros(3), 0.05, run="ab"))
    for k in range(1, steps + 1):
        pose = np.array([0.1 * k, 0.01 * k, 0.001 * k])
        rec.on_message(P.TRUTH_POSE, P.TruthPose(k, 0.05 * k, pose, run="ab"))
        rec.on_message(f"{P.FILTER_STATE}/ekf_slam", P.FilterState(
            k, 0.05 * k, "ekf_slam", pose + 0.01, np.eye(3) * 0.1, np.zeros(0, int), np.zeros((0, 2)),
            np.zeros((0, 2, 2)), run="ab"))
        if k % every == 0:
            for key, msg in forged:
                rec.on_message(key, msg)


def _state(name, step: int = 3):
    return P.FilterState(step, 0.15, name, np.zeros(3), np.eye(3), np.zeros(0, int), np.zeros((0, 2)),
                         np.zeros((0, 2, 2)), run="ab")


def _smoothed(name):
    return P.FilterSmoothed(2, 0.1, name, 1, np.zeros((2, 3)), run="ab")


def _forged_messages(tmp: Path) -> list[tuple[str, object]]:
    """What reaches a recorder fed without the bus's decoder: any name, any key."""
    names = [str(tmp / "outside" / "abs"), "../../escape", "truth", "summary", "ekf_slam_smoothed", "Truth", EVIL,
             "naive"] + [f"forged{i:03d}" for i in range(40)]
    out: list[tuple[str, object]] = [(f"{P.FILTER_STATE}/{n}", _state(n)) for n in names]
    out += [(f"{P.FILTER_STATE}/ekf_slam", _state("truth")),  # the key of a real filter, another name
            (f"{P.FILTER_SMOOTHED}/truth", _smoothed("truth")), (f"{P.FILTER_SMOOTHED}/up", _smoothed("../../up")),
            (f"{P.FILTER_SMOOTHED}/naive", _smoothed("naive"))]
    return out


def test_the_recorder_takes_only_the_run_plans_filters_and_writes_only_inside_out(tmp_path, caplog):
    from lmsim_zenoh.tools.scoring import NAMED_IGNORED, Recorder

    (tmp_path / "outside").mkdir()
    clean, out = tmp_path / "a" / "clean", tmp_path / "a" / "forged"
    for d, forged in ((clean, []), (out, _forged_messages(tmp_path))):
        rec = Recorder(d, 60, filters=("ekf_slam",))
        _feed(rec, 60, forged)
        s = rec.write(d, 60, 1)
    assert sorted(os.listdir(out)) == ["ekf_slam.tum", "summary.json", "truth.tum"]
    assert not any((tmp_path / "outside").iterdir()) and sorted(os.listdir(tmp_path)) == ["a", "outside"]
    assert sorted(os.listdir(tmp_path / "a")) == ["clean", "forged"]
    for f in ("truth.tum", "ekf_slam.tum"):
        assert (out / f).read_bytes() == (clean / f).read_bytes()
    assert set(s["filters"]) == {"ekf_slam"} and s["filters"]["ekf_slam"]["steps"] == 60
    rounds = 60 // 7
    want = {"invalid_name": 3 * rounds, "reserved_name": 4 * rounds + rounds,  # + the smoothed "truth"
            "unexpected_filter": 41 * rounds + rounds, "key_mismatch": 2 * rounds}  # + the smoothed "naive"
    assert s["ignored_states"] == want, s["ignored_states"]
    assert json.loads((out / "summary.json").read_text())["ignored_states"] == s["ignored_states"]
    assert len(s["ignored_filters"]) == NAMED_IGNORED + 1 and s["ignored_filters"][-1] == "..."
    assert all(n.isprintable() for n in s["ignored_filters"])
    warned = [r.getMessage() for r in caplog.records if r.name == "lmsim.recorder"]
    assert len(warned) == NAMED_IGNORED + 1 and all(m.isprintable() for m in warned), warned
    assert len(rec.filters) == 1 and not rec.smoothed


def test_a_recorder_without_a_plan_takes_at_most_max_filters(tmp_path):
    from lmsim_zenoh.tools.scoring import MAX_FILTERS, Recorder

    rec = Recorder(tmp_path, 20)
    forged = [(f"{P.FILTER_STATE}/f{i}", _state(f"f{i}")) for i in range(MAX_FILTERS + 9)]
    _feed(rec, 20, forged + [(f"{P.FILTER_STATE}/truth", _state("truth"))], every=20)
    assert len(rec.filters) == MAX_FILTERS and rec.ignored == {"too_many_filters": 10, "reserved_name": 1}
    rec.write(tmp_path, 20, 1)
    assert len(os.listdir(tmp_path)) == MAX_FILTERS + 2  # truth.tum and summary.json


def test_a_recorder_refuses_an_expected_filter_of_a_reserved_or_bad_name(tmp_path):
    from lmsim_zenoh.tools.scoring import Recorder

    for bad in ("truth", "SUMMARY", "ekf_slam_smoothed", "../x", EVIL):
        with pytest.raises(ValueError, match="cannot be recorded") as e:
            Recorder(tmp_path, 10, filters=("ekf_slam", bad))
        assert "\x1b" not in str(e.value)
        with pytest.raises(ValueError, match="cannot be recorded"):
            Recorder(tmp_path, 10, expect_smoothed=(bad,))


def test_an_output_path_must_resolve_inside_the_output_directory(tmp_path):
    from lmsim_zenoh.tools.scoring import Recorder, output_path

    out = tmp_path / "out"
    out.mkdir()
    assert output_path(out, "truth.tum") == out.resolve() / "truth.tum"
    for bad in ("../x.tum", "/tmp/x.tum", "a/b.tum", ".", ".."):
        with pytest.raises(ValueError, match="outside"):
            output_path(out, bad)
    # A link planted in the output directory is not followed out of it: not for a filter, not for the truth.
    (tmp_path / "elsewhere").mkdir()
    (out / "ekf_slam.tum").symlink_to(tmp_path / "elsewhere" / "ekf_slam.tum")
    rec = Recorder(out, 10, filters=("ekf_slam",))
    _feed(rec, 10)
    assert rec.ignored == {"outside_out": 10} and not rec.filters
    rec.write(out, 10, 1)
    (out / "truth.tum").unlink()
    (out / "truth.tum").symlink_to(tmp_path / "elsewhere" / "truth.tum")
    with pytest.raises(ValueError, match="outside"):  # the run's own output: refused loudly
        _feed(Recorder(out, 10, filters=("ekf_slam",)), 10)
    with pytest.raises(ValueError, match="outside"):
        Recorder().write(out, 10, 1)
    assert not any((tmp_path / "elsewhere").iterdir())


# --------------------------------------------------------------------------- the in-process engine and the plan

def test_a_launch_file_naming_a_filter_like_an_output_is_a_config_error(tmp_path):
    from lmsim_zenoh.core.config import ConfigError
    from lmsim_zenoh.launch.headless import plan_run
    from lmsim_zenoh.launch.launchfile import RunRequest

    for names in ("truth,naive", "ekf_slam,summary", "ekf_slam,naive_smoothed", "Truth,naive"):
        with pytest.raises(ConfigError, match="cannot be recorded"):
            plan_run(RunRequest(steps=10, overrides=(f"filters.name={names}",)), tmp_path)
    launch = tmp_path / "twice.toml"
    launch.write_text('scenario = "scenarios/default.toml"\n' + "".join(
        f'[[node]]\nname = "{n}"\ncommand = "filter"\nargs = ["--type", "naive"]\n' for n in ("a", "b")))
    with pytest.raises(ConfigError, match="two filters named naive"):
        plan_run(RunRequest(config=str(launch), steps=10), tmp_path)


def test_run_inproc_records_only_the_plans_filters(tmp_path):
    """In one process the states come from the plan's own node logics, whose names the plan checked; a filter
    the plan does not list (as a foreign one would be) is counted, not recorded, and the run still ends."""
    from lmsim_zenoh.launch.headless import plan_run, run_inproc
    from lmsim_zenoh.launch.launchfile import RunRequest

    full = plan_run(RunRequest(steps=80, seed=SEED), tmp_path / "full")
    assert full.filters == ("ekf_slam", "naive")
    s_full = run_inproc(full, png=False)
    narrow = replace(full, out_dir=tmp_path / "narrow", filters=("ekf_slam",))
    s = run_inproc(narrow, png=False)
    assert set(s["filters"]) == {"ekf_slam"} and set(s["ignored_states"]) == {"unexpected_filter"}
    assert 80 <= s["ignored_states"]["unexpected_filter"] <= 81  # naive's states 0..80 (the run stops at ekf_slam's)
    assert s_full["ignored_states"] == {}
    assert sorted(os.listdir(narrow.out_dir)) == ["ekf_slam.tum", "summary.json", "truth.tum"]
    for f in ("truth.tum", "ekf_slam.tum"):
        assert (narrow.out_dir / f).read_bytes() == (full.out_dir / f).read_bytes()


# --------------------------------------------------------------------------- the viewer (no Zenoh)

def test_the_viewer_draws_at_most_max_tracks_filters_and_only_states_on_their_own_key(tmp_path):
    from test_viewer import saved, saved_viewer

    from lmsim_zenoh.tools.rerun_log import MAX_TRACKS

    path = tmp_path / "v.rrd"
    rec, v = saved_viewer(path)
    v.push(P.TRUTH_POSE, P.TruthPose(3, 0.15, np.zeros(3)))
    for i in range(MAX_TRACKS + 20):
        v.push(f"{P.FILTER_STATE}/f{i:03d}", _state(f"f{i:03d}"))
    v.push(f"{P.FILTER_STATE}/f000", _state("other"))
    v.drain()
    assert len(v.tracks) == MAX_TRACKS and v.untracked == 20 and "other" not in v.tracks
    by = saved(rec, path, v)
    assert not any("f040" in e for e in by) and any("f000" in e for e in by)


# --------------------------------------------------------------------------- the tools that print keys

def test_nodes_and_echo_print_a_forged_key_escaped(procs, router, zsession):
    """A liveliness token and a key with a newline and escapes: ``lmsim nodes`` lists it on one escaped line,
    ``lmsim echo`` says its payload is malformed on one escaped line."""
    import subprocess
    import sys

    token = zsession.liveliness().declare_token(f"{P.NODES}/{EVIL}/host/1")
    try:
        r = subprocess.run([sys.executable, "-m", "lmsim_zenoh", "nodes", "--connect", router], capture_output=True,
                           text=True, timeout=30)
    finally:
        token.undeclare()
    assert r.returncode == 0, r.stderr
    assert "\x1b" not in r.stdout + r.stderr and "\x07" not in r.stdout
    forged = [ln for ln in r.stdout.splitlines() if "forged-line" in ln]
    assert len(forged) == 1 and forged[0].startswith("evil\\n\\x1b[31mERROR"), r.stdout

    echo = procs.start("echo", f"{P.FILTER_STATE}/*", "--connect", router, name="echo")
    key = f"{P.FILTER_STATE}/{EVIL}"

    def said() -> bool:  # put until echo, once subscribed, has said it
        zsession.put(key, state_payload("../../escape", None))
        return "malformed payload" in procs.log(echo)

    wait_for(said, 20, "echo to report the malformed payload")
    procs.stop(echo)
    log = procs.log(echo)
    assert "\x1b" not in log and "\x07" not in log
    bad = [ln for ln in log.splitlines() if "malformed payload" in ln]
    assert bad and all(ln.startswith("filter/state/evil\\n\\x1b[31mERROR lmsim.demo: forged-line") for ln in bad), bad
