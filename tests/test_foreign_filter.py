"""A filter process written from schemas/ alone (docs/examples/foreign_filter.py) works end to end."""

from __future__ import annotations

import json
import re
import subprocess
import sys

from conftest import ROOT

EXAMPLE = ROOT / "docs" / "examples" / "foreign_filter.py"


def test_example_does_not_use_the_library():
    src = EXAMPLE.read_text()
    assert not re.search(r"^\s*(import|from)\s+lmsim_zenoh", src, re.M)


def test_foreign_filter_in_a_headless_demo(tmp_path):
    launch = tmp_path / "foreign.toml"
    launch.write_text(f'''
scenario = "scenarios/default.toml"
[[node]]
name = "sim"
command = "sim"
[[node]]
name = "filters"
command = "filter"
args = ["--type", "naive"]
[[node]]
name = "foreign"
exec = ["{sys.executable}", "{EXAMPLE}"]
filters = ["foreign"]
[[node]]
name = "viewer"
command = "viewer"
[[node]]
name = "trajectory"
command = "trajectory"
wait_for = ["sim", "filters", "foreign", "viewer"]
''')
    out = tmp_path / "run"
    rrd = tmp_path / "run.rrd"
    r = subprocess.run([sys.executable, "-m", "lmsim_zenoh", "demo", "--config", str(launch), "--headless", "--steps",
                        "300", "--seed", "2", "--out", str(out), "--rrd", str(rrd)], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    foreign, naive = s["filters"]["foreign"], s["filters"]["naive"]
    assert foreign["steps"] == 300
    # The same dead-reckoning model as `naive`, computed independently.
    assert abs(foreign["ate_rmse"] - naive["ate_rmse"]) < 1e-9
    assert abs(foreign["mean_nees"] - naive["mean_nees"]) < 1e-6
    assert sum(1 for _ in open(out / "foreign.tum")) == 300
    # ... and the viewer drew it like any other filter: a pose at every step, its error series.
    from test_viewer import read_rrd, temporal_steps

    by = read_rrd(rrd)
    assert set(temporal_steps(by["/world/filters/foreign/pose"]).tolist()) >= set(range(1, 301))
    assert set(temporal_steps(by["/errors/position/foreign"]).tolist()) >= set(range(1, 301))
