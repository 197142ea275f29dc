"""Another installed package adds a command and a filter kind through entry points (lmsim.nodes, lmsim.filters).

The throwaway package is written here, with the dist-info directory an installer would write beside it, and put
on PYTHONPATH: importlib.metadata finds its entry points as those of any installed distribution.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT

HELLO = '''"""``lmsim hello``: a plug-in command."""
from dataclasses import dataclass

from lmsim_zenoh.core.options import opt
from lmsim_zenoh.runtime.node import Tool


@dataclass(frozen=True)
class HelloOptions:
    who: str = opt("world", "whom to greet")


def run(o, bc):
    print(f"hello {o.who}")
    return 0


TOOL = Tool(command="hello", summary="greet from a plug-in", options=HelloOptions, run=run)
'''

KINDS = '''from lmsim_zenoh.filters import Naive


class PluginNaive(Naive):
    """Dead reckoning under another name: a filter kind of another package."""

    name = "plugin_naive"


class Misnamed(Naive):
    name = "not_the_entry_name"
'''

ENTRY_POINTS = """[lmsim.nodes]
hello = lmsim_plugin_demo.hello
sim = lmsim_plugin_demo.hello

[lmsim.filters]
plugin_naive = lmsim_plugin_demo.kinds:PluginNaive
misnamed = lmsim_plugin_demo.kinds:Misnamed
broken = lmsim_plugin_demo.missing:Nothing
ekf_slam = lmsim_plugin_demo.kinds:PluginNaive
"""


@pytest.fixture(scope="module")
def plugin(tmp_path_factory) -> dict[str, str]:
    site = tmp_path_factory.mktemp("site")
    pkg = site / "lmsim_plugin_demo"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "hello.py").write_text(HELLO)
    (pkg / "kinds.py").write_text(KINDS)
    info = site / "lmsim_plugin_demo-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: lmsim-plugin-demo\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(ENTRY_POINTS)
    path = os.pathsep.join(p for p in (str(site), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONPATH": path}


def _lmsim(env: dict[str, str], *args: str, cwd: Path = ROOT, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "lmsim_zenoh", *args], capture_output=True, text=True, env=env,
                          cwd=cwd, timeout=timeout, stdin=subprocess.DEVNULL)


def test_a_plugin_command_is_listed_and_runs(plugin):
    r = _lmsim(plugin, "--help")
    assert r.returncode == 0 and "hello" in r.stdout and "greet from a plug-in" in r.stdout, r.stdout + r.stderr
    r = _lmsim(plugin, "hello", "--who", "tester")
    assert (r.returncode, r.stdout.strip()) == (0, "hello tester"), r.stderr
    # A plug-in cannot take a built-in command's name: said once, and `lmsim sim` is still the simulator.
    assert r.stderr.count("ignoring the lmsim.nodes entry point 'sim'") == 1, r.stderr
    r = _lmsim(plugin, "sim", "--help")
    assert r.returncode == 0 and "the simulator" in r.stdout, r.stdout


def test_a_plugin_filter_kind_runs_in_a_demo_and_bad_entries_are_left_out(plugin, tmp_path):
    r = _lmsim(plugin, "filter", "--type", "plugin_naive", "--help")
    assert r.returncode == 0, r.stderr
    out = tmp_path / "out"
    r = _lmsim(plugin, "demo", "--headless", "--steps", "60", "--seed", "3", "--out", str(out),
               "--set", "filters.type=plugin_naive,naive", "trajectory.follow=naive", cwd=tmp_path, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    # Dead reckoning under two names: the same estimate, line for line.
    assert (out / "plugin_naive.tum").read_text() == (out / "naive.tum").read_text()
    assert json.loads((out / "summary.json").read_text())["filters"]["plugin_naive"]["steps"] == 60
    for name in ("misnamed", "broken", "ekf_slam"):  # each left out with a warning, the built-ins unharmed
        assert f"entry point {name!r}" in r.stderr, r.stderr[-3000:]
    r = _lmsim(plugin, "filter", "--type", "misnamed")
    assert r.returncode == 2 and "unknown filter type 'misnamed'" in r.stderr, r.stderr


def test_without_the_plugin_neither_exists():
    r = _lmsim(dict(os.environ), "hello")
    assert r.returncode == 2, r.stdout + r.stderr
