"""The Fetch tasks' state and action: names, sizes and geometric layouts, in one place.

The env (``envs/fetch.py``: observation and action spaces), its LeRobot EnvConfig (``envs/configs.py``) and
the collector (``data/collect.py``: dataset features, and the layouts written to
``meta/curveflow_pointcloud.json``, from where the policy takes them) all import these.

- ``observation.state`` (8,) = gripper position (3, world), goal position (3, world), finger joints (2).
  The goal is a ``position`` slice so that it moves with the canonical frame.
- ``action`` (4,) = world-frame delta xyz (a ``vector``, x 0.05 m per unit) and the gripper command.
- ``observation.environment_state`` (6,) = the block's position and Euler angles (privileged; for
  state-based reference policies, absent in Reach; CurveFlow does not read it).
"""

from __future__ import annotations

STATE_NAMES = ("grip_x", "grip_y", "grip_z", "goal_x", "goal_y", "goal_z", "finger_r", "finger_l")
STATE_LAYOUT = ("position:3", "position:3", "scalar:2")
ACTION_NAMES = ("dx", "dy", "dz", "gripper")
ACTION_LAYOUT = ("vector:3", "scalar:1")
ACTION_SCALE = 0.05  # metres of mocap motion per unit of the action's xyz (gymnasium-robotics Fetch)
ENV_STATE_NAMES = ("object_x", "object_y", "object_z", "object_rx", "object_ry", "object_rz")

STATE_DIM = len(STATE_NAMES)
ACTION_DIM = len(ACTION_NAMES)
ENV_STATE_DIM = len(ENV_STATE_NAMES)
