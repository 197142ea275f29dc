"""The same node logics wired in one process (the inproc engine) and over Zenoh (``lmsim demo --headless``,
the bus engine) write bit-identical TUM files, for every launch file in configs/ (open and closed loop)."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import pytest
from conftest import ROOT

from lmsim_zenoh.sweeps.engines import execute
from lmsim_zenoh.sweeps.sweep import RunSpec

STEPS, SEED = 150, 5
GOALS = {"goal_demo": ((3.0, -7.0),)}  # goal mode without a goal stands still: give it one
LAUNCH_FILES = sorted(p.name for p in (ROOT / "configs").glob("*.toml"))


def spec(launch: str) -> RunSpec:
    stem = launch.removesuffix(".toml")
    return RunSpec(f"{stem}-s{SEED}", launch, None, None, SEED, STEPS, GOALS.get(stem, ()))


@pytest.fixture(scope="module")
def bus_runs():
    """Every launch file on the bus, two at a time (each is a router and 3-4 node processes)."""
    with ThreadPoolExecutor(2) as ex:
        return dict(zip(LAUNCH_FILES, ex.map(lambda lf: execute(spec(lf), "bus"), LAUNCH_FILES), strict=True))


def test_every_launch_file_is_covered():
    assert {"ekf_demo.toml", "track_demo.toml", "goal_demo.toml", "auto_demo.toml"} <= set(LAUNCH_FILES)


@pytest.mark.parametrize("launch", LAUNCH_FILES)
def test_inproc_equals_the_bus_bit_for_bit(launch, bus_runs):
    bus = bus_runs[launch]
    assert bus.ok, f"{bus.error}\n{bus.log_tail}"
    local = execute(spec(launch), "inproc")
    assert local.ok, local.error
    tums = sorted(n for n in bus.files if n.endswith(".tum"))
    assert "truth.tum" in tums and len(tums) >= 2
    assert sorted(n for n in local.files if n.endswith(".tum")) == tums
    for name in tums:
        assert len(bus.files[name].splitlines()) == STEPS, name
        assert local.files[name] == bus.files[name], f"{launch}: {name} differs"
