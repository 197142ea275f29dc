"""The filter registry: kind name -> class. Register a built-in filter by adding its class to BUILTIN here;
another installed package adds one through an entry point (group ``lmsim.filters``)::

    [project.entry-points."lmsim.filters"]
    my_kind = "my_pkg.my_filter:MyFilter"   # a Filter class whose ``name`` is the entry's name

Everything else about a kind is derived from its class: ``lmsim filter --type KIND`` flags and
launch-file options from ``KIND.Options``, the truth keys the node subscribes to from
``needs_truth_pose`` / ``needs_truth_landmarks``, and the contract tests (tests/test_filter_contract.py)
run over every registered kind.
"""

from __future__ import annotations

import logging
from dataclasses import fields
from importlib.metadata import entry_points
from types import MappingProxyType

from lmsim_zenoh.filters.base import Filter
from lmsim_zenoh.filters.ekf_loc import EkfLoc
from lmsim_zenoh.filters.ekf_map import EkfMap
from lmsim_zenoh.filters.ekf_slam import EkfSlam
from lmsim_zenoh.filters.graph_slam import GraphSlam
from lmsim_zenoh.filters.naive import Naive
from lmsim_zenoh.filters.ukf_loc import UkfLoc
from lmsim_zenoh.filters.ukf_slam import UkfSlam

GROUP = "lmsim.filters"
BUILTIN: tuple[type[Filter], ...] = (EkfSlam, Naive, EkfLoc, EkfMap, UkfSlam, UkfLoc, GraphSlam)


def _plugins(builtin: set[str]) -> dict[str, type[Filter]]:
    """Filter classes of other installed packages, by kind name; a broken or misnamed one is left out (logged)."""
    log = logging.getLogger("lmsim.filters")
    out: dict[str, type[Filter]] = {}
    for ep in entry_points(group=GROUP):
        where = ep.dist.name if ep.dist else ep.value
        if ep.name in builtin:
            log.warning("ignoring the %s entry point %r of %s: a built-in kind has that name", GROUP, ep.name, where)
            continue
        try:
            cls = ep.load()
        except Exception as e:  # a broken plug-in must not take the built-in filters down with it
            log.warning("ignoring the %s entry point %r of %s: %s", GROUP, ep.name, where, e)
            continue
        if not (isinstance(cls, type) and issubclass(cls, Filter) and cls.name == ep.name):
            log.warning("ignoring the %s entry point %r of %s: not a Filter class named %r", GROUP, ep.name, where,
                        ep.name)
            continue
        out[ep.name] = cls
    return out


FILTERS: MappingProxyType[str, type[Filter]] = MappingProxyType(
    {**{cls.name: cls for cls in BUILTIN}, **_plugins({cls.name for cls in BUILTIN})})


def filter_class(kind: str) -> type[Filter]:
    try:
        return FILTERS[kind]
    except KeyError:
        raise ValueError(f"unknown filter kind {kind!r}; valid kinds: {', '.join(sorted(FILTERS))}") from None


def make_filter(kind: str, init_pose, V, W, **options) -> Filter:
    """Build the filter ``kind`` with ``options`` (fields of ``kind.Options``; the others keep the defaults
    ``kind.Options`` gives them) passed to its constructor as keywords."""
    cls = filter_class(kind)
    unknown = set(options) - {f.name for f in fields(cls.Options)}
    if unknown:
        raise ValueError(f"{kind} has no option(s) {', '.join(sorted(unknown))}")
    return cls(init_pose, V, W, **options)
