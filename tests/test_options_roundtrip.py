"""Every declared options class round-trips: options -> argv -> the CLI's options, and launch table -> options
-> argv -> options, for every value its declaration (and its ``check()``) admits.

Over the registry: every command's options (a NodeDef's or a Tool's), every filter kind's ``Options`` and
the filter node's options for combinations of kinds. Values come from each Spec: its type, its choices,
whether it may be None. Strings are any text an argv can carry but the word ``--`` (argparse drops it).
"""

from __future__ import annotations

import itertools
from typing import Any

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from lmsim_zenoh.cli import build_parser
from lmsim_zenoh.core import options as O
from lmsim_zenoh.filters import FILTERS
from lmsim_zenoh.launch.launchfile import launch_options
from lmsim_zenoh.runtime import registry
from lmsim_zenoh.runtime.node import NodeDef, Tool

COMMANDS = [c for c in registry.commands() if isinstance(registry.definition(c), NodeDef | Tool)]
# filter_too_much: a command with many checked options (the filter node builds its kinds with them; the dataset
# node) rejects most random draws; the examples that pass are what the round trip is about
SETTINGS = settings(max_examples=40, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])

TEXT = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), max_size=8).filter(
    lambda w: w != "--")
FLOATS = st.floats(allow_nan=False)


def _values(s: O.Spec) -> st.SearchStrategy[Any]:
    """Values of one option: its default, then anything of its type (mostly what checks like)."""
    if s.choices is not None:
        base = st.sampled_from(s.choices)
    elif s.type is bool:
        base = st.booleans()
    elif s.type is int:
        base = st.integers(0, 10**6) | st.integers()
    elif s.type is float:
        base = st.floats(0, 1e3, exclude_min=True) | FLOATS
    elif s.type is str:
        base = TEXT | st.from_regex(r"[a-z][a-z0-9_]{0,6}", fullmatch=True)
    elif s.type is tuple:
        base = st.lists(st.tuples(FLOATS, FLOATS), max_size=3).map(tuple)
    else:
        base = st.lists(TEXT, min_size=1, max_size=3).map(tuple)
    return st.just(s.default) | (st.none() | base if s.optional else base)


def _options(draw, cls: type, **fixed: Any) -> Any:
    """A valid instance of ``cls`` (examples its ``check()`` rejects are discarded)."""
    values = {s.name: fixed[s.name] if s.name in fixed else draw(_values(s)) for s in O.specs(cls)}
    try:
        return O._checked(cls(**values))
    except O.OptionError:
        assume(False)


@st.composite
def command_options(draw, command: str) -> Any:
    d = registry.definition(command)
    if command != "filter":
        return _options(draw, d.options_type([]))
    kinds = draw(st.lists(st.sampled_from(list(FILTERS)), min_size=1, max_size=3, unique=True))
    type_ = draw(st.sampled_from([",", ", "])).join(kinds)
    return _options(draw, d.options_type(["--type", type_]), type=type_)


_PARSERS: dict[tuple[str, type], Any] = {}


def _cli(command: str, argv: list[str]) -> Any:
    """The options ``lmsim <command> <argv>`` runs with (its parser built once per options type)."""
    cls = registry.definition(command).options_type(argv)  # what build_parser does with the words
    key = (command, cls)
    if key not in _PARSERS:
        _PARSERS[key] = build_parser([command, *argv])
    try:
        args = _PARSERS[key].parse_args([command, *argv])
    except SystemExit:
        pytest.fail(f"lmsim {command} rejects its own to_argv: {argv!r}")
    assert args.options_type is cls
    return O.from_namespace(cls, args)


def _toml(v: Any) -> Any:
    """A value as tomllib gives it (lists, not tuples)."""
    return [_toml(x) for x in v] if isinstance(v, tuple) else v


@pytest.mark.parametrize("command", COMMANDS)
def test_options_to_argv_to_options(command):
    @SETTINGS
    @given(command_options(command))
    def check(o):
        argv = O.to_argv(o)
        assert _cli(command, argv) == o, argv
        d = registry.definition(command)
        assert O.parse_argv(d.options_type(argv), argv) == o  # a launch file's args, lmsim compose's words
        if isinstance(d, NodeDef):
            assert launch_options(command, argv, {}) == o

    check()


@pytest.mark.parametrize("command", COMMANDS)
def test_launch_table_to_options_to_argv_to_options(command):
    @SETTINGS
    @given(command_options(command))
    def check(o):
        table = {k: _toml(v) for k, v in O.to_table(o).items()}
        d = registry.definition(command)
        loaded = launch_options(command, [], table) if isinstance(d, NodeDef) else O.from_table(
            d.options_type(table), table)
        assert loaded == o, table
        assert _cli(command, O.to_argv(loaded)) == loaded

    check()


@pytest.mark.parametrize("kind", list(FILTERS))
def test_a_filter_kinds_options_round_trip(kind):
    cls = FILTERS[kind].Options

    @SETTINGS
    @given(st.data())
    def check(data):
        o = _options(data.draw, cls)
        assert O.parse_argv(cls, O.to_argv(o)) == o
        assert O.from_table(cls, {k: _toml(v) for k, v in O.to_table(o).items()}) == o

    check()


def test_every_combination_of_up_to_three_kinds_builds_one_options_type():
    d = registry.definition("filter")
    for r in (1, 2, 3):
        for kinds in itertools.combinations(FILTERS, r):
            words = d.options_type(["--type", ",".join(kinds)])
            assert d.options_type({"type": ",".join(kinds)}) is words
            assert d.options_type([f"--type={','.join(kinds)}"]) is words


def test_a_bool_is_a_switch_both_ways_and_an_optional_positional_may_be_left_out():
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class Opts:
        name: str | None = O.opt(None, "a name", positional=True)
        loud: bool = O.opt(True, "speak up")  # was store_true: could not be turned off, and --no-loud exit 2
        no_colour: bool = O.opt(False, "plain text")

    assert O.parse_argv(Opts, ["--no-loud"]) == Opts(loud=False)
    assert O.parse_argv(Opts, ["--loud", "--no-colour", "--colour"]) == Opts()
    assert O.to_argv(Opts(loud=False, no_colour=True)) == ["--no-loud", "--no-colour"]  # no "None" for the name
    assert O.to_argv(Opts(name="-x")) == ["--", "-x"]
    assert O.from_table(Opts, {"loud": False}) == O.parse_argv(Opts, O.to_argv(Opts(loud=False)))


@pytest.mark.parametrize("fields,why", [
    ([("seed", int | None, O.opt(3, "x"))], "an optional (| None) option's default must be None"),
    ([("goal", O.PAIRS, O.opt(((1.0, 2.0),), "x"))], "a repeatable option's default must be ()"),
    ([("a", str | None, O.opt(None, "x", positional=True)), ("b", str, O.opt("", "x", positional=True))],
     "no positional may follow one that may be left out"),
])
def test_a_declaration_whose_values_could_not_come_back_is_rejected(fields, why):
    import dataclasses
    import re

    with pytest.raises(TypeError, match="Bad.*" + re.escape(why)):
        O.specs(dataclasses.make_dataclass("Bad", fields, frozen=True))
