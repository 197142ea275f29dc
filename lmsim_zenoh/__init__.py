"""lmsim-zenoh: a ROS-free, distributed 2D landmark-SLAM simulator.

The core (world, motion, sensing, filters, planning) is plain numpy and never
imports Zenoh; the processes in ``nodes/`` wire it to the bus.
"""

__version__ = "0.1.0"
