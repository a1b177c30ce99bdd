"""The Kinova's frames in joint space: forward kinematics agree with the twin, and a joint target puts the
tool where the pose target it was solved for is."""

import mujoco
import numpy as np
import pytest

from lerobot_curveflow.robots.kinova_gen3.joint_space import JointSpaceFrames
from lerobot_curveflow.robots.kinova_gen3.safety import rotation_angle, rotation_from_6d, rotation_to_6d
from lerobot_curveflow.robots.kinova_gen3.schema import ACTION_KEYS, STATE_KEYS


def _state(robot) -> np.ndarray:
    obs = robot.get_observation()
    return np.array([obs[k] for k in STATE_KEYS])


def test_forward_kinematics_is_the_twins_tool(robot):
    twin = robot.backend
    pos, rot = twin.measured_pose()
    target = pos + np.array([0.05, -0.04, 0.03])
    robot.send_action(dict(zip(ACTION_KEYS, [*target, *rotation_to_6d(rot), 1.0])))
    twin.advance(15)  # somewhere else, with the arm's own joint angles
    q = twin.read_state().joints
    fk_pos, fk_rot = twin.ik.forward(q)
    # the twin's pose is from the last physics substep's kinematics, its joints one integration step later:
    # the kinematics of the joints now, on a copy of the simulation's state
    data = mujoco.MjData(twin.model)
    data.qpos[:] = twin.data.qpos
    mujoco.mj_kinematics(twin.model, data)
    now_pos, now_rot = data.site_xpos[twin._site], data.site_xmat[twin._site].reshape(3, 3)
    assert np.linalg.norm(now_pos - pos) > 0.02
    np.testing.assert_allclose(fk_pos, now_pos, atol=1e-9)
    np.testing.assert_allclose(fk_rot, now_rot, atol=1e-9)
    # and the pose the robot reports is that of one physics step earlier: under a millimetre at the arm's speeds
    np.testing.assert_allclose(twin.measured_pose()[0], now_pos, atol=1e-3)


def test_joint_targets_put_the_tool_at_the_pose_target(robot):
    frames = JointSpaceFrames()
    state = _state(robot)
    pos, rot = state[:3], rotation_from_6d(state[3:9])
    yaw = np.radians(30.0)
    turn = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    target_pos, target_rot = pos + np.array([0.03, 0.02, -0.05]), turn @ rot
    action = np.array([*target_pos, *rotation_to_6d(target_rot), 0.25])
    joint_state, joint_action = frames(state, action)
    assert joint_state.shape == joint_action.shape == (8,)
    assert joint_state.dtype == joint_action.dtype == np.float32
    np.testing.assert_allclose(joint_state, [*state[10:17], state[9]], atol=1e-6)  # joints, gripper
    assert joint_action[7] == pytest.approx(0.25)
    fk_pos, fk_rot = frames.ik.forward(joint_action[:7].astype(np.float64))
    assert np.linalg.norm(fk_pos - target_pos) < 1e-3
    angle = np.degrees(rotation_angle(fk_rot, target_rot))
    assert angle < 0.5
    assert frames.unsolved == 0 and frames.max_residual_m < 1e-3
    unreachable = np.array([*(pos + [1.5, 0.0, 0.0]), *rotation_to_6d(target_rot), 0.25])
    frames(state, unreachable)  # kept, but counted: the arm cannot reach 1.5 m further out
    assert frames.unsolved == 1 and frames.max_residual_m > 0.1
    with pytest.raises(ValueError, match=r"\(17,\).*\(10,\)"):
        frames(state[:10], action)
