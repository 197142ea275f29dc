"""The filter node's options: a kind's options join the node's own, and may not replace them."""

from __future__ import annotations

import dataclasses

import pytest

from lmsim_zenoh.core.config import DEFAULT_NOISE, NOISE_PROFILES, SIGMA_MAX, NoiseProfile
from lmsim_zenoh.core.options import OptionError, from_table, opt
from lmsim_zenoh.filters import FILTERS
from lmsim_zenoh.filters.naive import Naive
from lmsim_zenoh.launch.launchfile import launch_options
from lmsim_zenoh.nodes import filter as filter_node
from lmsim_zenoh.wire import protocol as P


def _kind(kind: str, /, **options: tuple[type, object]) -> type:
    """A throwaway filter kind (dead reckoning) whose Options declare ``options``: name -> (type, default)."""
    fields = [(k, tp, opt(default, f"{k} of {kind}")) for k, (tp, default) in options.items()]
    return type(f"Kind_{kind}", (Naive,), {"name": kind, "Options": dataclasses.make_dataclass(
        "Options", fields, frozen=True)})


@pytest.fixture
def with_kinds(monkeypatch):
    """Register kinds for one test (in the mapping nodes/filter.py reads)."""
    def add(*kinds: type) -> None:
        monkeypatch.setattr(filter_node, "FILTERS", {**FILTERS, **{k.name: k for k in kinds}})
    yield add
    filter_node._options_with.cache_clear()


@pytest.mark.parametrize("option,tp,default", [
    ("noise", float, 2.5),  # a float noise used to end in KeyError: 2.5 when the model was built
    ("name", str, "x"), ("type", str, "x"), ("steps", int, 3), ("sigma_fwd", float, 0.1),
    ("check", bool, False),  # not an option but a method of the node's options: as bad
])
def test_a_kind_option_that_would_replace_the_nodes_is_an_error_naming_kind_and_option(with_kinds, option, tp,
                                                                                         default):
    with_kinds(_kind("clash", **{option: (tp, default)}))
    with pytest.raises(TypeError, match=f"filter kind 'clash' declares option '{option}', which is the filter "
                                        "node's own"):
        filter_node.options_for(["--type", "clash"])
    with pytest.raises(TypeError, match="'clash'"):  # the launch-file table builds the same type
        filter_node.options_for({"type": "naive,clash"})


def test_two_kinds_that_declare_one_option_differently_are_an_error(with_kinds):
    with_kinds(_kind("intgate", gate=(int, 3)), _kind("floatgate", gate=(float | None, None)))
    with pytest.raises(TypeError, match="filter kinds 'ekf_loc' and 'intgate' declare option 'gate' differently"):
        filter_node.options_for(["--type", "ekf_loc,intgate"])
    cls = filter_node.options_for(["--type", "ekf_loc,floatgate"])  # float and float | None: one --gate
    assert from_table(cls, {"type": "ekf_loc,floatgate", "gate": 4.0}).gate == 4.0


def test_a_kind_option_of_its_own_name_joins_the_nodes(with_kinds):
    with_kinds(_kind("own", spread=(float, 1.0), loud=(bool, False)))
    cls = filter_node.options_for(["--type=own"])
    o = from_table(cls, {"type": "own", "spread": 2.5, "loud": True})
    assert o.kind_options("own", P.TruthInit([0, 0, 0], 0.05)) == {"spread": 2.5, "loud": True}


def test_the_sigma_range_and_default_profile_are_the_configs():
    cls = filter_node.options_for([])
    assert from_table(cls, {"sigma_fwd": SIGMA_MAX}).sigma_fwd == SIGMA_MAX
    with pytest.raises(OptionError, match=r"--sigma-fwd must be in \(0, 1000\]"):
        from_table(cls, {"sigma_fwd": SIGMA_MAX * 1.5})
    with pytest.raises(ValueError, match=r"sigma_fwd must be in \(0, 1000\]"):
        NoiseProfile(sigma_fwd=SIGMA_MAX * 1.5).check()
    assert cls().noise_model(P.TruthInit([0, 0, 0], 0.05)) == NOISE_PROFILES[DEFAULT_NOISE]


@pytest.mark.parametrize("words,line", [
    (["--type", "ukf_slam", "--alpha", "-1"], "ukf_slam: alpha must be > 0"),
    (["--type", "ekf_slam,naive", "--gate", "-2"], "ekf_slam: gate must be > 0"),
    (["--type", "graph_slam", "--relinearize-skip", "0"], "graph_slam: odom_floor > 0"),
])
def test_a_bad_kind_option_is_one_line_and_exit_2_before_the_node_starts(words, line):
    """Each kind is built once from the options given, at the command line: not first when sim/truth/init comes
    (where it was an exception that stopped the node with exit 1)."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "lmsim_zenoh", "filter", *words], capture_output=True, text=True,
                       timeout=60, stdin=subprocess.DEVNULL)
    assert r.returncode == 2 and line in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    with pytest.raises(OptionError, match=line.split(":")[0]):
        launch_options("filter", words, {})
