"""Estimators: plain-numpy filters behind one interface (:class:`Filter`), and their registry."""

from lmsim_zenoh.filters.base import Estimate, Filter, noise_covariances
from lmsim_zenoh.filters.ekf_loc import EkfLoc
from lmsim_zenoh.filters.ekf_map import EkfMap
from lmsim_zenoh.filters.ekf_slam import EkfSlam
from lmsim_zenoh.filters.naive import Naive
from lmsim_zenoh.filters.registry import FILTERS, make_filter

__all__ = ["FILTERS", "EkfLoc", "EkfMap", "EkfSlam", "Estimate", "Filter", "Naive", "make_filter",
           "noise_covariances"]
