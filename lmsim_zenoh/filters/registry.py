"""The filter registry: kind name -> class. Register a new filter by adding its class here.

Everything else about a kind is derived from its class: ``lmsim filter --type KIND`` flags and
launch-file options from ``KIND.Options``, the truth keys the node subscribes to from
``needs_truth_pose`` / ``needs_truth_landmarks``, and the contract tests (tests/test_filter_contract.py)
run over every registered kind.
"""

from __future__ import annotations

from dataclasses import fields
from types import MappingProxyType

from lmsim_zenoh.filters.base import Filter
from lmsim_zenoh.filters.ekf_loc import EkfLoc
from lmsim_zenoh.filters.ekf_map import EkfMap
from lmsim_zenoh.filters.ekf_slam import EkfSlam
from lmsim_zenoh.filters.graph_slam import GraphSlam
from lmsim_zenoh.filters.naive import Naive
from lmsim_zenoh.filters.ukf_loc import UkfLoc
from lmsim_zenoh.filters.ukf_slam import UkfSlam

FILTERS: MappingProxyType[str, type[Filter]] = MappingProxyType(
    {cls.name: cls for cls in (EkfSlam, Naive, EkfLoc, EkfMap, UkfSlam, UkfLoc, GraphSlam)})


def filter_class(kind: str) -> type[Filter]:
    try:
        return FILTERS[kind]
    except KeyError:
        raise ValueError(f"unknown filter kind {kind!r}; valid kinds: {', '.join(sorted(FILTERS))}") from None


def make_filter(kind: str, init_pose, V, W, **options) -> Filter:
    """Build the filter ``kind`` with ``options`` (fields of ``kind.Options``) passed to its constructor."""
    cls = filter_class(kind)
    unknown = set(options) - {f.name for f in fields(cls.Options)}
    if unknown:
        raise ValueError(f"{kind} has no option(s) {', '.join(sorted(unknown))}")
    return cls(init_pose, V, W, **options)
