"""The Kinova Gen3's state and action: feature keys, sizes and geometric layouts, in one place.

The robot (``kinova_gen3.py``: observation and action features), the twin collector (``collect.py``:
dataset features, and the layouts written to ``meta/curveflow_pointcloud.json``, from where the policy
takes them) and the tests import these.

- ``observation.state`` (17,) = tool centre point position (3, base frame), tool rotation as the first two
  columns of its matrix (6), gripper opening (1), joint angles (7).
- ``action`` (10,) = the absolute tool pose target and the gripper: the state's first 10 values.

Joint space (``--env.control=joint``; ``joint_space.py`` and ``examples/rewrite_with_lerobot.py
--joint-space`` turn the collector's frames into these): the arm as a joint-space user's, e.g. an SO-100's,
with no pose in its state:

- ``observation.state`` (8,) = joint angles (7, rad), gripper opening (1);
- ``action`` (8,) = joint-angle targets (7, rad), gripper command (1); both all scalars.

``observation.environment_state`` (8,) = the simulator's object position (3, base frame) and yaw (rad), the
target fixture's (bin, peg, slot, container) position (3) and yaw: privileged, known only in the twin, for
state-based reference policies (the env's ``environment_state`` and the collector's datasets).
"""

from __future__ import annotations

EE_POSITION_KEYS = ("ee.x.pos", "ee.y.pos", "ee.z.pos")
EE_ROTATION_KEYS = tuple(f"ee.r6_{i}.pos" for i in range(6))
GRIPPER_KEY = "gripper.pos"
JOINT_KEYS = tuple(f"joint_{i + 1}.pos" for i in range(7))
ACTION_KEYS = (*EE_POSITION_KEYS, *EE_ROTATION_KEYS, GRIPPER_KEY)
STATE_KEYS = (*ACTION_KEYS, *JOINT_KEYS)
ACTION_LAYOUT = ("position:3", "rotation6d:6", "scalar:1")
STATE_LAYOUT = ("position:3", "rotation6d:6", "scalar:1", "scalar:7")

JOINT_STATE_KEYS = (*JOINT_KEYS, GRIPPER_KEY)
JOINT_ACTION_KEYS = JOINT_STATE_KEYS

ENV_STATE_KEYS = (
    "object.x", "object.y", "object.z", "object.yaw", "target.x", "target.y", "target.z", "target.yaw",
)  # fmt: skip

STATE_DIM = len(STATE_KEYS)
ACTION_DIM = len(ACTION_KEYS)
ENV_STATE_DIM = len(ENV_STATE_KEYS)
