"""``lmsim filter``: runs one or more filters on the same ``sim/meas`` stream.

The step ordering and recovery are the runtime's (:mod:`lmsim_zenoh.runtime.filter_runner`). Each
filter publishes ``filter/state/<name>``; a filter that
smooths (graph_slam) also publishes its smoothed trajectory on ``filter/smoothed/<name>`` once it
has processed the run's last step (``--steps``, which ``lmsim demo`` gives every node).

The options of each kind (``lmsim filter --type KIND --help``) come from the
kind's ``Options`` declaration; an option no selected kind has is an error.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import types
import typing
from dataclasses import dataclass, replace
from typing import Any

from lmsim_zenoh.core.config import DEFAULT_NOISE, NOISE_PROFILES, SIGMA_MAX, NoiseProfile
from lmsim_zenoh.core.options import OptionError, comma_list, opt
from lmsim_zenoh.filters import FILTERS, Filter, make_filter, noise_covariances
from lmsim_zenoh.runtime.filter_runner import FilterLogic
from lmsim_zenoh.runtime.node import NodeDef, Port, check_robot, robot_option
from lmsim_zenoh.wire import protocol as P

DEFAULT_KIND = "ekf_slam"
SIGMAS = tuple(f.name for f in dataclasses.fields(NoiseProfile))


@dataclass(frozen=True)
class FilterOptions:
    """The filter node's own options; the selected kinds' options are added to these (see ``options_for``)."""

    type: str = opt(DEFAULT_KIND, f"filter kind(s), comma-separated, e.g. ekf_slam,naive (kinds: {', '.join(FILTERS)})")
    name: str | None = opt(None, "state key name(s), comma-separated, one per --type (default: the kind): "
                           "publishes filter/state/<name>")
    noise: str | None = opt(None, "the filter's noise model V, W from a profile (default: the sim's, from "
                            "sim/truth/init)", choices=tuple(NOISE_PROFILES))
    sigma_fwd: float | None = opt(None, "std dev of the forward motion noise in the model (m/step)")
    sigma_ang: float | None = opt(None, "std dev of the turn noise in the model (rad/step)")
    sigma_range: float | None = opt(None, "std dev of the range noise in the model (m)")
    sigma_bearing: float | None = opt(None, "std dev of the bearing noise in the model (rad)")
    steps: int | None = opt(None, "the run's last step: after it, filters that smooth (graph_slam) publish "
                            "filter/smoothed/<name>", run="steps")
    robot: int = opt(0, "the fleet robot this filter follows: its keys robot/<id>/... (0: today's keys, robot 0)")

    def kinds(self) -> list[str]:
        return comma_list(self.type)

    def specs(self) -> list[tuple[str, str]]:
        """(kind, name) per filter."""
        kinds = self.kinds()
        names = [n.strip() for n in self.name.split(",")] if self.name else kinds
        return list(zip(kinds, names, strict=True))

    def check(self) -> None:
        kinds = self.kinds()
        for k in kinds:
            if k not in FILTERS:
                raise ValueError(f"unknown filter type {k!r} (choose from {', '.join(FILTERS)})")
        names = [n.strip() for n in self.name.split(",")] if self.name else kinds
        if not kinds or len(names) != len(kinds):
            raise ValueError("--name needs one name per --type")
        if len(set(names)) != len(names):
            raise ValueError("filter names must be unique; give --name")
        for n in names:
            if not P.valid_name(n):
                raise ValueError(f"bad filter name {n!r}: use {P.NAME_CHARS}")
        if self.steps is not None and self.steps < 1:
            raise ValueError("--steps must be >= 1")
        check_robot(self.robot)
        for s in SIGMAS:
            v = getattr(self, s)
            if v is not None and not 0 < v <= SIGMA_MAX:
                raise ValueError(f"--{s.replace('_', '-')} must be in (0, {SIGMA_MAX:g}], got {v}")
        self._check_kind_options(kinds)

    def _check_kind_options(self, kinds: list[str]) -> None:
        """Each kind built once with the options given, so that a bad value is a usage error now (one line,
        exit 2) rather than an exception when sim/truth/init arrives. The noise here is only a stand-in: the
        run's comes with sim/truth/init."""
        V, W = noise_covariances(NOISE_PROFILES[DEFAULT_NOISE])
        for k in kinds:
            given = {f.name: getattr(self, f.name) for f in dataclasses.fields(FILTERS[k].Options)
                     if getattr(self, f.name, None) is not None}
            try:
                FILTERS[k]((0.0, 0.0, 0.0), V, W, **given)
            except (ValueError, TypeError) as e:
                raise ValueError(f"{k}: {e}") from None

    def noise_model(self, init: P.TruthInit) -> NoiseProfile:
        """The filter's sigmas: a profile, else the sim's (sim/truth/init), else the default profile (a
        scenario's that names none); each --sigma-* overrides."""
        base = NOISE_PROFILES[self.noise] if self.noise else (init.noise or NOISE_PROFILES[DEFAULT_NOISE])
        return replace(base, **{s: getattr(self, s) for s in SIGMAS if getattr(self, s) is not None})

    def kind_options(self, kind: str, init: P.TruthInit) -> dict[str, Any]:
        """The constructor options given for ``kind`` (a kind with an association option associates by
        nearest neighbour when the sim hides ids, unless told otherwise)."""
        names = [f.name for f in dataclasses.fields(FILTERS[kind].Options)]
        out = {n: getattr(self, n) for n in names if getattr(self, n, None) is not None}
        if "association" in names and "association" not in out and init.hide_ids:
            out["association"] = "nearest"
        return out


NODE_OPTIONS = frozenset(f.name for f in dataclasses.fields(FilterOptions))


def _kind_fields(kind: str) -> list[tuple[str, Any, dataclasses.Field]]:
    cls = FILTERS[kind].Options
    hints = typing.get_type_hints(cls)
    return [(f.name, hints[f.name], f) for f in dataclasses.fields(cls)]


def _base(hint: Any) -> Any:
    """``X`` of an option type ``X | None`` (else the type itself)."""
    if typing.get_origin(hint) in (types.UnionType, typing.Union):
        return next(a for a in typing.get_args(hint) if a is not type(None))
    return hint


@functools.lru_cache(maxsize=64)
def _options_with(kinds: tuple[str, ...]) -> type:
    """FilterOptions plus every option of ``kinds`` (each ``None`` by default: the kind's own default).

    Raises TypeError for a kind's option that would replace one of the node's (``noise``, ``steps``,
    ``sigma_*``, a method), or one that two kinds declare with different types or choices."""
    owners: dict[str, list[str]] = {}
    decl: dict[str, tuple[Any, dataclasses.Field]] = {}
    for k in kinds:
        for name, hint, f in _kind_fields(k):
            if hasattr(FilterOptions, name):
                raise TypeError(f"filter kind {k!r} declares option {name!r}, which is the filter node's own "
                                f"{'option' if name in NODE_OPTIONS else 'attribute'}: rename it")
            if name in decl and (_base(decl[name][0]), decl[name][1].metadata.get("choices")) != (
                    _base(hint), f.metadata.get("choices")):
                raise TypeError(f"filter kinds {owners[name][0]!r} and {k!r} declare option {name!r} differently "
                                "(type or choices): they share one --flag, so declare it alike or rename one")
            owners.setdefault(name, []).append(k)
            decl.setdefault(name, (hint, f))
    if not decl:
        return FilterOptions
    extra = []
    for name, (hint, f) in decl.items():
        base = _base(hint)
        default = f.default if f.default is not dataclasses.MISSING else None
        extra.append((name, base | None, opt(None, f"{f.metadata.get('help', '')} ({', '.join(owners[name])}; "
                                                   f"default {default})", choices=f.metadata.get("choices"))))
    return dataclasses.make_dataclass(f"FilterOptions_{'_'.join(kinds)}", extra, bases=(FilterOptions,),
                                      frozen=True)


def options_for(given: list[str] | dict[str, Any]) -> type:
    """The options type for the kinds named by ``--type`` in ``given`` (argv or a launch-file table).

    An option of some registered kind that none of these kinds has is an error, not ignored.
    """
    if isinstance(given, dict):
        type_ = given.get("type", DEFAULT_KIND)
        names = set(given)
    else:
        pre = argparse.ArgumentParser(add_help=False)
        pre.add_argument("--type", default=DEFAULT_KIND)
        type_ = pre.parse_known_args(given)[0].type
        names = {t[2:].split("=")[0].replace("-", "_") for t in given if t.startswith("--")}
    kinds = tuple(k.strip() for k in str(type_).split(",") if k.strip() in FILTERS)
    cls = _options_with(kinds)
    have = {f.name for f in dataclasses.fields(cls)}
    for n in sorted(names - have):
        owners = [k for k in FILTERS if n in {f.name for f in dataclasses.fields(FILTERS[k].Options)}]
        if owners:
            raise OptionError(f"--{n.replace('_', '-')} is not an option of {', '.join(kinds) or type_} "
                              f"(it is one of {', '.join(owners)})")
    return cls


def build_filters(o: FilterOptions, init: P.TruthInit) -> list[tuple[str, Filter]]:
    """The filters of ``o`` for the run ``init`` announces, each with its noise model and kind options."""
    V, W = noise_covariances(o.noise_model(init))
    return [(name, make_filter(kind, init.pose, V, W, **o.kind_options(kind, init))) for kind, name in o.specs()]


def _make(o: FilterOptions) -> FilterLogic:
    return FilterLogic(functools.partial(build_filters, o), o.steps)


def _inputs(o: FilterOptions) -> tuple[Port, ...]:
    ports = [Port(P.TRUTH_INIT), Port(P.TRUTH_LANDMARKS), Port(P.MEAS)]
    if any(FILTERS[k].needs_truth_pose for k in o.kinds()):
        ports.append(Port(P.TRUTH_POSE))
    return tuple(ports)


NODE = NodeDef(
    command="filter", summary=f"run one or more filters ({', '.join(FILTERS)})", options=FilterOptions,
    inputs=_inputs,
    outputs=lambda o: (*(Port(f"{P.FILTER_STATE}/{name}") for _, name in o.specs()),
                       *(Port(f"{P.FILTER_SMOOTHED}/{name}") for kind, name in o.specs() if FILTERS[kind].smooths)),
    make=_make,
    name=lambda o: "filter-" + "-".join(n for _, n in o.specs()),
    options_for=options_for, robot=robot_option)
