"""Launch files: a node's args read as the CLI reads the same words, its table over them, the run's overrides
and run-wide values (lmsim_zenoh/launch/launchfile.py)."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

from lmsim_zenoh.cli import build_parser
from lmsim_zenoh.core import options as O
from lmsim_zenoh.core.config import ConfigError
from lmsim_zenoh.launch.launchfile import (
    RunRequest,
    apply_overrides,
    launch_options,
    load_launch,
    node_options,
    run_values,
)


def _cli(*argv: str):
    """The options ``lmsim <argv>`` runs with."""
    args = build_parser(list(argv)).parse_args(list(argv))
    return O.from_namespace(args.options_type, args)


def _launch(tmp_path: Path, node: str) -> Path:
    f = tmp_path / "l.toml"
    f.write_text(f'[[node]]\nname = "f"\ncommand = "filter"\n{node}\n')
    return f


def test_launch_file_args_and_the_cli_take_the_same_words(tmp_path):
    cli = _cli("filter", "--type=ukf_slam", "--alpha", "0.5")
    forms = ['args = ["--type=ukf_slam", "--alpha", "0.5"]',  # was: "--alpha is not an option of None"
             'args = ["--type", "ukf_slam", "--alpha", "0.5"]',
             'options = { type = "ukf_slam", alpha = 0.5 }',
             'args = ["--type=ukf_slam"]\noptions = { alpha = 0.5 }']
    got = [load_launch(_launch(tmp_path, form)).nodes[0].options for form in forms]
    assert all(o == cli for o in got), got
    assert cli.alpha == 0.5 and cli.kinds() == ["ukf_slam"]
    assert _cli("filter", "--type", "ukf_slam", "--alpha=0.5") == cli


def test_launch_file_args_are_rejected_where_the_cli_rejects_them(tmp_path):
    why = re.escape("--alpha is not an option of ekf_slam (it is one of ukf_slam")  # not of the default kind
    with pytest.raises(O.OptionError, match=why):
        _cli("filter", "--alpha", "0.5")
    with pytest.raises(ConfigError, match=why):
        load_launch(_launch(tmp_path, 'args = ["--alpha", "0.5"]'))
    with pytest.raises(ConfigError, match=why):  # the args are read on their own, as the CLI reads them
        load_launch(_launch(tmp_path, 'args = ["--alpha", "0.5"]\noptions = { type = "ukf_slam" }'))
    # the table over the args decides the kinds together with them
    with pytest.raises(ConfigError, match=re.escape("--alpha is not an option of naive")):
        load_launch(_launch(tmp_path, 'args = ["--type=ukf_slam", "--alpha", "0.5"]\noptions = { type = "naive" }'))


def test_set_may_change_the_kind_as_the_launch_file_would(tmp_path):
    launch = load_launch(_launch(tmp_path, 'args = ["--type=ekf_slam", "--gate", "5"]'))
    (n,) = apply_overrides(launch, ("f.type=ukf_slam", "f.alpha=0.25")).nodes
    assert n.options == _cli("filter", "--type", "ukf_slam", "--gate", "5", "--alpha", "0.25")
    assert n.set_options == {"type", "gate", "alpha"}
    with pytest.raises(O.OptionError, match=re.escape("--gate is not an option of naive")):
        apply_overrides(launch, ("f.type=naive",))


def test_the_options_a_launch_file_gives_are_kept_from_the_run_wide_values(tmp_path):
    f = tmp_path / "l.toml"
    f.write_text('[[node]]\nname = "t"\ncommand = "trajectory"\nargs = ["--no-fast", "--seed=0"]\n'
                 '[[node]]\nname = "u"\ncommand = "trajectory"\n')
    t, u = load_launch(f).nodes
    assert t.set_options == {"fast", "seed"}  # by the flags the node declares, --no-fast included
    values = run_values(RunRequest(f.name, headless=True, seed=7), load_launch(f), 300, None)
    assert (node_options(t, values).fast, node_options(t, values).seed, node_options(t, values).steps) == (
        False, 0, 300)
    assert (node_options(u, values).fast, node_options(u, values).seed) == (True, 7)


def test_the_run_wide_values_are_the_declared_ones_and_a_run_tag_must_be_one():
    values = run_values(RunRequest(), load_launch("ekf_demo.toml"), 10, Path("/tmp/x/sim.journal"))
    assert set(values) == set(O.RUN_VALUES)
    with pytest.raises(TypeError, match="run='stpes' is not a run-wide value"):
        O.opt(0, "x", run="stpes")

    @dataclasses.dataclass(frozen=True)
    class ByHand:  # a field made without opt(): specs() checks its tag
        n: int = dataclasses.field(default=0, metadata={"help": "x", "run": "sead"})

    with pytest.raises(TypeError, match="ByHand.n: run='sead'"):
        O.specs(ByHand)


def test_launch_options_for_a_tool_or_an_unknown_command_is_an_error():
    with pytest.raises(O.OptionError, match="unknown command 'nosuch'"):
        launch_options("nosuch", [], {})
    with pytest.raises(O.OptionError, match="'demo' is not a node a launch file can start"):
        launch_options("demo", [], {})
