"""The Kinova's frames in joint space: what a joint-space arm (an SO-100, a Koch) would have recorded.

A frame of the collector's pose dataset, state (17,) = [tool position (3), rotation 6-D (6), gripper (1),
joints (7)] and action (10,) = [tool pose target (9), gripper (1)] (``schema.py``), becomes

- state (8,) = joints (7, rad), gripper opening (1): ``JOINT_STATE_KEYS``;
- action (8,) = the joint angles that put the tool at the pose target (the twin's IK, started from the
  frame's joints, as the servo starts from the measured ones), gripper command (1): ``JOINT_ACTION_KEYS``.

``--env.control=joint`` plays such actions back through forward kinematics of the same arm
(``envs/kinova.py``), so a joint target puts the tool at the pose it was solved for (up to the IK's residual,
checked per frame, and the safety layer's clamps on the robot).
"""

from __future__ import annotations

import numpy as np

from .safety import rotation_angle, rotation_from_6d
from .schema import ACTION_KEYS, GRIPPER_KEY, JOINT_KEYS, STATE_KEYS

# A joint target whose forward kinematics misses the pose target by more than this is counted (an
# unreachable or limit-bound target): the frame is kept, as the arm would have been sent it.
MAX_RESIDUAL_M = 1e-3
MAX_RESIDUAL_DEG = 0.5


class JointSpaceFrames:
    """Turns (state (17,), action (10,)) pairs into joint-space ones (module docstring).

    ``unsolved``: how many frames' joint targets missed their pose target by more than ``MAX_RESIDUAL_M``
    or ``MAX_RESIDUAL_DEG``; ``max_residual_m`` / ``max_residual_deg``: the largest misses seen.
    """

    def __init__(self):
        from .twin import READY_JOINTS_DEG, InverseKinematics

        self.ik = InverseKinematics(posture=np.radians(READY_JOINTS_DEG))
        self._joints = [STATE_KEYS.index(k) for k in JOINT_KEYS]
        self._gripper = STATE_KEYS.index(GRIPPER_KEY)
        self._action_gripper = ACTION_KEYS.index(GRIPPER_KEY)
        self.unsolved = 0
        self.max_residual_m = 0.0
        self.max_residual_deg = 0.0

    def __call__(self, state: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(state (17,), action (10,)) -> (state (8,), action (8,)), float32."""
        state = np.asarray(state, dtype=np.float64)
        action = np.asarray(action, dtype=np.float64)
        if state.shape != (len(STATE_KEYS),) or action.shape != (len(ACTION_KEYS),):
            raise ValueError(
                f"expected the Kinova collector's state ({len(STATE_KEYS)},) and action ({len(ACTION_KEYS)},), "
                f"got {state.shape} and {action.shape}"
            )
        q = state[self._joints]
        rotation = rotation_from_6d(action[3:9])
        target = self.ik.solve(q_start=q, position=action[:3], rotation=rotation)
        pos, rot = self.ik.forward(target)
        miss_m = float(np.linalg.norm(pos - action[:3]))
        miss_deg = float(np.degrees(rotation_angle(rot, rotation)))
        self.max_residual_m = max(self.max_residual_m, miss_m)
        self.max_residual_deg = max(self.max_residual_deg, miss_deg)
        self.unsolved += miss_m > MAX_RESIDUAL_M or miss_deg > MAX_RESIDUAL_DEG
        joint_state = np.append(q, state[self._gripper])
        joint_action = np.append(target, action[self._action_gripper])
        return joint_state.astype(np.float32), joint_action.astype(np.float32)


__all__ = ["JointSpaceFrames"]
