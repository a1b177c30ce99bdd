"""Batch keys of the CurveFlow policy.

State and action use LeRobot's own constants; the point cloud is this package's one addition.
"""

from lerobot.utils.constants import ACTION, OBS_STATE

# (B, [m,] N, 3) point cloud in the robot base frame (given by the env / dataset, or made from depth
# images by the ``curveflow_depth_to_points`` preprocessor step).
OBS_POINTS = "observation.points"

__all__ = ["ACTION", "OBS_POINTS", "OBS_STATE"]
