"""Path planning: occupancy grids, exact grid search, pure pursuit and the goal planner core."""

from lmsim_zenoh.planning.astar import astar, astar_reference, path_length
from lmsim_zenoh.planning.goal_planner import MODES, Planner, PlannerParams
from lmsim_zenoh.planning.occupancy import OccupancyGrid
from lmsim_zenoh.planning.pursuit import GAINS, Gains, PurePursuit

__all__ = ["GAINS", "MODES", "Gains", "OccupancyGrid", "Planner", "PlannerParams", "PurePursuit",
           "astar", "astar_reference", "path_length"]
