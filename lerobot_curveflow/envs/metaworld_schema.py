"""The Meta-World tasks' state and action: names, sizes and geometric layouts, in one place (DP3's observation).

- ``observation.state`` (9,) = DP3's ``agent_pos`` layout: the end-effector and the right and left finger pads'
  positions (world frame). The end-effector here is Meta-World's tool centre point (between the fingertips,
  where the canonical frame's origin belongs); DP3 uses the hand body, ~4.5 cm above it. Meta-World's gripper
  never turns, so the two differ by a constant offset, and either one is the pads' midpoint plus a constant:
  the state carries 6 numbers of information, as DP3's does, three ``position`` slices (they all move with the canonical frame).
- ``action`` (4,) = Meta-World's world-frame delta xyz of the mocap (a ``vector``, x 0.01 m per unit) and
  the gripper effort (positive closes).
- ``observation.environment_state`` (17,) = the simulator's privileged object poses and goal: the first and
  second object's position and quaternion (Meta-World's 14-D padded object block; zeros where a task has one
  object) and the goal position. The quaternion's order is the task's own: (x, y, z, w) where Meta-World
  converts a rotation with scipy (reach, push, pick-place, ...), (w, x, y, z) where it reads MuJoCo's
  ``xquat`` (dial-turn, hammer, assembly, ...), hence the neutral names q0-q3. For state-based reference policies only; CurveFlow does not read it.
"""

from __future__ import annotations

STATE_NAMES = (
    "hand_x", "hand_y", "hand_z",
    "finger_r_x", "finger_r_y", "finger_r_z",
    "finger_l_x", "finger_l_y", "finger_l_z",
)  # fmt: skip
STATE_LAYOUT = ("position:3", "position:3", "position:3")
ACTION_NAMES = ("dx", "dy", "dz", "gripper")
ACTION_LAYOUT = ("vector:3", "scalar:1")
ACTION_SCALE = 0.01  # metres of mocap motion per unit of the action's xyz (Meta-World's action_scale)
ENV_STATE_NAMES = (
    *(f"obj0_{c}" for c in ("x", "y", "z", "q0", "q1", "q2", "q3")),
    *(f"obj1_{c}" for c in ("x", "y", "z", "q0", "q1", "q2", "q3")),
    "goal_x", "goal_y", "goal_z",
)  # fmt: skip

STATE_DIM = len(STATE_NAMES)
ACTION_DIM = len(ACTION_NAMES)
ENV_STATE_DIM = len(ENV_STATE_NAMES)
