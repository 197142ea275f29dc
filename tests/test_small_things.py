"""The small things of a user's first hour: plain help texts, batch without Zenoh flags, one spelling for an
.rrd file, --hide-ids on demo, the closest config for a typo, and summary.png's error plots."""

from __future__ import annotations

import contextlib
import io
import subprocess
import sys

import numpy as np
import pytest

from lmsim_zenoh.cli import build_parser, plain
from lmsim_zenoh.core.config import ConfigError, resolve_path
from lmsim_zenoh.launch.headless import plan_run
from lmsim_zenoh.launch.launchfile import RunRequest
from lmsim_zenoh.runtime import registry
from lmsim_zenoh.tools import report
from lmsim_zenoh.tools.report import KNOWN_FILTERS, LEGEND_W, _log_axis, filter_rgb


def _help(command: str) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        build_parser([command, "--help"]).parse_args([command, "--help"])
    return out.getvalue()


@pytest.mark.parametrize("command", list(registry.commands()))
def test_help_texts_have_no_rst_markup(command):
    text = _help(command)
    assert "``" not in text and ":mod:" not in text and ":func:" not in text, text


def test_a_command_imports_only_its_own_node_module_and_the_list_has_every_command():
    # Each node process would otherwise import every command's module (and OpenCV, MCAP) at its start.
    code = ("import sys; from lmsim_zenoh.cli import build_parser; build_parser({argv!r}); "
            "print(' '.join(sorted(m for m in sys.modules if m.startswith('lmsim_zenoh.nodes.'))))")
    for argv, modules in ((["router", "--listen", "tcp/127.0.0.1:1"], "lmsim_zenoh.nodes.router"),
                          (["echo", "--help"], "lmsim_zenoh.nodes.echo")):
        r = subprocess.run([sys.executable, "-c", code.format(argv=argv)], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and r.stdout.split() == modules.split(), (argv, r.stdout, r.stderr)
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        build_parser(["--help", "sim"]).parse_args(["--help", "sim"])
    for command in registry.commands():  # the top-level help lists every command with its summary
        assert plain(registry.definition(command).summary).split()[0] in out.getvalue(), command


def test_batch_does_not_list_zenoh_flags_it_does_not_use():
    text = _help("batch")
    assert "--connect" not in text and "--namespace" not in text and "Zenoh network" not in text
    r = subprocess.run([sys.executable, "-m", "lmsim_zenoh", "batch", "sweeps/smoke.toml", "--connect", "tcp/x:1"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "unrecognized arguments: --connect" in r.stderr, r.stderr


def test_viewer_takes_rrd_as_demo_does_and_save_still():
    p = build_parser(["viewer"])
    assert p.parse_args(["viewer", "--rrd", "a.rrd"]).save == "a.rrd"
    assert p.parse_args(["viewer", "--save", "a.rrd"]).save == "a.rrd"  # the old spelling
    assert build_parser(["demo"]).parse_args(["demo", "--rrd", "a.rrd"]).rrd == "a.rrd"


def test_demo_hide_ids_reaches_the_sim(tmp_path):
    args = build_parser(["demo"]).parse_args(["demo", "--hide-ids"])
    assert args.hide_ids is True
    plan = plan_run(RunRequest("ekf_demo.toml", True, 10, hide_ids=True), tmp_path)
    assert next(s for s in plan.specs if s.command == "sim").options.hide_ids is True
    plan = plan_run(RunRequest("ekf_demo.toml", True, 10), tmp_path)
    assert next(s for s in plan.specs if s.command == "sim").options.hide_ids is None  # the scenario's


def test_a_missing_config_names_the_closest_and_lmsim_configs():
    with pytest.raises(ConfigError, match=r"ekf_dem\.toml; did you mean ekf_demo\.toml\? \(`lmsim configs`"):
        resolve_path("ekf_dem.toml")
    with pytest.raises(ConfigError, match=r"did you mean scenarios/building\.toml"):
        resolve_path("scenarios/buildng.toml")
    with pytest.raises(ConfigError, match=r"`lmsim configs` lists the built-in ones"):
        resolve_path("zzzzzz.toml")


def test_filter_colours_are_by_name_and_distinct_for_the_builtin_kinds():
    assert len({filter_rgb(n) for n in KNOWN_FILTERS}) == len(KNOWN_FILTERS)
    assert filter_rgb("my_filter") == filter_rgb("my_filter")


def test_the_nees_axis_holds_every_peak():
    vals = np.array([0.02, 0.5, 3.0, 7.0, 1234.0])
    lo, hi = _log_axis(vals, 3.0)
    assert lo <= 0.3 and hi >= 1234.0 and hi <= 10_000


def test_error_plots_legend_beside_the_lines_and_colours_as_results_png():
    from lmsim_zenoh.sweeps.plot import render_results
    from lmsim_zenoh.sweeps.results import Row
    from lmsim_zenoh.sweeps.sweep import RunSpec

    class Track:  # the part of a filter's record render_errors reads
        def __init__(self, k: int) -> None:
            st = np.arange(1, 301, dtype=float)
            rows = np.column_stack([0.1 + 0.01 * k + 0 * st, 0 * st, 3.0 + k + np.where(st == 150, 500.0, 0.0)])
            self.errors = type("E", (), {"series": lambda _s, st=st, rows=rows: (st, rows)})()

    class Rec:
        import threading
        _lock = threading.Lock()
        filters = {n: Track(k) for k, n in enumerate(KNOWN_FILTERS)}

    img = report.render_errors(Rec())
    margin = img[:, img.shape[1] - LEGEND_W:]
    spec = RunSpec("r", "ekf_demo.toml", None, None, 0, 10)
    rows = [Row(spec, n, {"ate_rmse": 0.1 + k / 10, "mean_nees": 3.0}, {"status": "ok"})
            for k, n in enumerate(KNOWN_FILTERS)]
    results = render_results(rows)
    for n in KNOWN_FILTERS:
        bgr = np.array(report._bgr(filter_rgb(n)), np.uint8)
        assert (margin == bgr).all(axis=2).any(), n  # its name in the legend margin
        assert (results == bgr).all(axis=2).any(), n  # the same colour in results.png
