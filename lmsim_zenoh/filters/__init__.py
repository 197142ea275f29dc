"""Estimators: plain-numpy filters behind one interface (:class:`Filter`), and their registry."""

from lmsim_zenoh.filters.base import Estimate, Filter, noise_covariances
from lmsim_zenoh.filters.ekf_loc import EkfLoc
from lmsim_zenoh.filters.ekf_map import EkfMap
from lmsim_zenoh.filters.ekf_slam import EkfSlam
from lmsim_zenoh.filters.graph_slam import GraphSlam
from lmsim_zenoh.filters.naive import Naive
from lmsim_zenoh.filters.registry import FILTERS, make_filter
from lmsim_zenoh.filters.ukf_loc import UkfLoc
from lmsim_zenoh.filters.ukf_slam import UkfSlam

__all__ = ["FILTERS", "EkfLoc", "EkfMap", "EkfSlam", "Estimate", "Filter", "GraphSlam", "Naive", "UkfLoc", "UkfSlam",
           "make_filter", "noise_covariances"]
