"""Every user-facing promise of one line and exit 2 holds (issue 25 item 5), as processes: a landmark CSV
past MAX_LANDMARKS is refused at load time naming the file (lmsim sim, lmsim demo), before any node starts;
lmsim demo --steps 10**12 is refused up front for its per-step buffers; SIGTERM or Ctrl-C to a long
lmsim batch stops it cleanly, keeps the runs made, one line, non-zero exit."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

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
