"""benchmarks/closed_loop.py and dora_ring.py (issue 28's yardstick): the command line, the messages, a tiny ring.

No timed assertion: the figures are the benchmark's to print, not a test's to judge.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import msgpack
import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))

from dora_ring import ROLES, SIZES, dora_available, dora_ring_stats, message, sized_next  # noqa: E402


def test_help_names_the_yardstick():
    r = subprocess.run([sys.executable, str(BENCH / "closed_loop.py"), "--help"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert "dora-rs" in r.stdout and "--repeats" in r.stdout and "--rev" in r.stdout


def test_bad_counts_are_one_line_and_exit_2():
    r = subprocess.run([sys.executable, str(BENCH / "closed_loop.py"), "--repeats", "0"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "--repeats" in r.stderr


@pytest.mark.parametrize("role", ROLES)
def test_messages_have_the_loops_sizes(role):
    # A large loop count and timestamp: the padding shrinks as the integers grow, the size stays within 2 bytes.
    for n, ts in ((0, 0), (10_000, 2**62)):
        assert abs(len(message(role, n, ts)) - SIZES[role]) <= 2


def test_each_member_decodes_and_only_the_sim_counts_a_loop():
    m0 = message("planner", 41, 7)
    for role in ROLES:
        got, nxt = sized_next(role, m0)
        assert got["n"] == 41 and got["ts"] == 7
        out = msgpack.unpackb(nxt)
        assert out["n"] == (42 if role == "sim" else 41)
        assert abs(len(nxt) - SIZES[role]) <= 2


@pytest.mark.skipif(dora_available() is not None, reason="dora-rs is not installed (pip install -e '.[bench]')")
def test_dora_ring_runs_its_loops():
    st = dora_ring_stats(loops=50)
    assert st["loops_per_s"] > 0 and st["hop_us"] > 0
