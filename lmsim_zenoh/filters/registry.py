"""The filter registry: kind name -> class. Register a new filter by adding its class here."""

from __future__ import annotations

from types import MappingProxyType

from lmsim_zenoh.filters.base import Filter
from lmsim_zenoh.filters.ekf_loc import EkfLoc
from lmsim_zenoh.filters.ekf_map import EkfMap
from lmsim_zenoh.filters.ekf_slam import EkfSlam
from lmsim_zenoh.filters.naive import Naive

FILTERS: MappingProxyType[str, type[Filter]] = MappingProxyType(
    {cls.name: cls for cls in (EkfSlam, Naive, EkfLoc, EkfMap)})


def make_filter(kind: str, init_pose, V, W, **options) -> Filter:
    """Build the filter ``kind`` with ``options`` passed to its constructor."""
    try:
        cls = FILTERS[kind]
    except KeyError:
        raise ValueError(f"unknown filter kind {kind!r}; valid kinds: {', '.join(sorted(FILTERS))}") from None
    return cls(init_pose, V, W, **options)
