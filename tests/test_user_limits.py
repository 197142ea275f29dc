"""Every user-facing promise of one line and exit 2 holds (issue 25 item 5), as processes: a landmark CSV
past MAX_LANDMARKS is refused at load time naming the file (lmsim sim, lmsim demo), before any node starts;
lmsim demo --steps 10**12 is refused up front for its per-step buffers; SIGTERM or Ctrl-C to a long
lmsim batch stops it cleanly, keeps the runs made, one line, non-zero exit."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, wait_for

from lmsim_zenoh.core.config import MAX_LANDMARKS


def lmsim(*args: str, cwd: Path, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "lmsim_zenoh", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd, stdin=subprocess.DEVNULL)


def one_line(r: subprocess.CompletedProcess) -> str:
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert "Traceback" not in r.stderr and len(lines) == 1, r.stderr[-3000:]
    return lines[0]


@pytest.fixture(scope="module")
def big_map(tmp_path_factory) -> Path:
    """A scenario whose landmark CSV has 10^6 rows (a header, then id,x,y)."""
    tmp = tmp_path_factory.mktemp("bigmap")
    csv = tmp / "huge.csv"
    with open(csv, "w") as fh:
        fh.write("id,x,y\n")
        fh.writelines(f"{i},{i % 1000 * 0.1:.1f},{i // 1000 * 0.1:.1f}\n" for i in range(10**6))
    (tmp / "huge.toml").write_text('[world]\nkind = "csv"\ncsv = "huge.csv"\n')
    return tmp / "huge.toml"


@pytest.mark.parametrize("command", [["sim"], ["demo", "--headless", "--steps", "10"]], ids=["sim", "demo"])
def test_a_landmark_csv_past_the_limit_is_one_line_at_load_time(big_map, tmp_path, command):
    r = lmsim(*command, "--scenario", str(big_map), "--out" if command[0] == "demo" else "--seed",
              str(tmp_path / "out") if command[0] == "demo" else "0", cwd=tmp_path, timeout=30)
    line = one_line(r)
    assert r.returncode == 2 and str(big_map.parent / "huge.csv") in line, line
    assert f"more than {MAX_LANDMARKS:,} landmarks" in line, line


def test_a_csv_at_the_limit_loads(tmp_path):
    from lmsim_zenoh.core.config import check_landmark_rows

    csv = tmp_path / "ok.csv"
    csv.write_text("id,x,y\n" + "".join(f"{i},0,0\n" for i in range(MAX_LANDMARKS)))
    check_landmark_rows(csv)  # no error: a header and MAX_LANDMARKS rows


def test_demo_steps_beyond_the_buffers_limit_is_one_line(tmp_path):
    r = lmsim("demo", "--headless", "--steps", str(10**12), "--out", str(tmp_path / "out"), cwd=tmp_path,
              timeout=30)
    line = one_line(r)
    assert r.returncode == 2 and "--steps 1000000000000 needs about" in line and "per-step buffers" in line, line
    assert "give at most" in line


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_100000_run_batch_stops_cleanly_on_a_signal(tmp_path, sig):
    """lmsim batch of 100,000 seeds on the default Dask engine: the runs start at once (at most a few tasks
    are submitted ahead), and SIGTERM or Ctrl-C stops it within seconds: exit 130, the runs made are kept
    (results.csv lists them, each with its summary), one line says so, no traceback."""
    (tmp_path / "big.toml").write_text('launch = ["ekf_demo.toml"]\nseeds = "0-99999"\nsteps = 20\n')
    out = tmp_path / "out"
    err = tmp_path / "batch.err"
    with open(err, "w") as fh:
        p = subprocess.Popen([sys.executable, "-m", "lmsim_zenoh", "batch", "big.toml", "--out", str(out),
                              "--workers", "1"], cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=fh,
                             stdin=subprocess.DEVNULL, start_new_session=True,
                             env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        wait_for(lambda: len(list(out.glob("runs/*/run.json"))) >= 2 or p.poll() is not None, 120, "two runs")
        assert p.poll() is None, err.read_text()[-3000:]
        p.send_signal(sig)
        p.wait(40)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(10)
    text = err.read_text()
    assert p.returncode == 130, text[-3000:]
    assert "Traceback" not in text and "TypeError" not in text, text[-3000:]
    lines = [ln for ln in text.splitlines() if "interrupted" in ln]
    assert len(lines) == 1 and "of 100000 run(s) made" in lines[0] and "the same command makes the rest" in lines[0]
    made = int(lines[0].split("interrupted: ")[1].split()[0])
    runs = {row.split(",")[0] for row in (out / "results.csv").read_text().splitlines()[1:]}  # a row per filter
    assert made >= 2 and len(runs) == made, (made, runs)
    assert all((d / "summary.json").exists() for d in out.glob("runs/*") if (d / "run.json").exists())
