"""`--env.type=curveflow_kinova`: the twin's task as a gym env (seeding, success, bad actions, LeRobot's keys)."""

import numpy as np
import pytest

from lerobot_curveflow.envs.configs import CurveFlowKinovaEnvConfig
from lerobot_curveflow.envs.kinova import KinovaTwinEnv
from lerobot_curveflow.robots.kinova_gen3 import KinovaGen3Config
from lerobot_curveflow.robots.kinova_gen3.expert import SortExpert
from lerobot_curveflow.robots.kinova_gen3.safety import rotation_from_6d, rotation_to_6d
from lerobot_curveflow.robots.kinova_gen3.schema import ACTION_KEYS, STATE_KEYS


@pytest.fixture
def env():
    e = CurveFlowKinovaEnvConfig().make_env()
    yield e
    e.close()


def _hold(obs) -> np.ndarray:
    return obs["agent_pos"][: len(ACTION_KEYS)].copy()  # the state starts with the action's pose + gripper


def test_spaces_and_keys_are_the_collectors_dataset_features(env):
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs) and info["is_success"] is False
    assert obs["agent_pos"].shape == (len(STATE_KEYS),)
    assert obs["images.front_depth"].shape == (1, 120, 160)
    assert 400 < np.median(obs["images.front_depth"][obs["images.front_depth"] > 0]) < 3000  # millimetres
    cfg = CurveFlowKinovaEnvConfig()
    assert cfg.features_map["images.front_depth"] == "observation.images.front_depth"
    assert cfg.features_map["agent_pos"] == "observation.state"
    from lerobot.envs.utils import preprocess_observation

    batch = preprocess_observation({k: v[None] for k, v in obs.items()})  # what lerobot-eval does
    assert set(batch) == {
        "observation.state",
        "observation.images.front_depth",
        "observation.environment_state",
    }
    assert tuple(batch["observation.images.front_depth"].shape) == (1, 1, 120, 160)
    with pytest.raises(ValueError, match="--env.task"):
        CurveFlowKinovaEnvConfig(task="stack")


def test_seeds_give_reproducible_layouts(env):
    a, _ = env.reset(seed=5)
    b, _ = env.reset(seed=6)
    c, _ = env.reset(seed=5)
    np.testing.assert_array_equal(a["environment_state"], c["environment_state"])
    np.testing.assert_array_equal(a["images.front_depth"], c["images.front_depth"])
    assert np.abs(a["environment_state"] - b["environment_state"]).max() > 1e-3


def test_the_expert_solves_a_layout_through_the_env(env):
    obs, _ = env.reset(seed=1)
    expert = SortExpert(period_s=env.unwrapped.robot.config.period_s)
    twin = env.unwrapped.twin
    for _ in range(300):
        s = obs["agent_pos"]
        part_pos, part_rot = twin.part_pose()
        pos, rot, grip = expert(
            ee_position=s[:3].astype(np.float64),
            ee_rotation=rotation_from_6d(s[3:9].astype(np.float64)),
            part_position=part_pos,
            part_rotation=part_rot,
            bin_position=twin.bin_position(),
        )
        obs, reward, terminated, truncated, info = env.step(np.array([*pos, *rotation_to_6d(rot), grip]))
        if terminated or truncated:
            break
    assert terminated and not truncated and info["is_success"] and reward == 1.0


def test_reward_is_the_progress_stage_and_never_goes_back():
    from lerobot_curveflow.robots.kinova_gen3.expert import TaskExpert

    e = CurveFlowKinovaEnvConfig(task="battery_slot", episode_length=400).make_env()
    try:
        obs, info = e.reset(seed=3)
        assert info["stage"] == 0
        env, twin = e.unwrapped, e.unwrapped.twin
        expert = TaskExpert(task="battery_slot", period_s=env.robot.config.period_s)
        stages, rewards, lowered = [], [], []
        start_z = float(env.privileged_state()[2])
        for _ in range(400):
            s = obs["agent_pos"].astype(np.float64)
            (obj_pos, obj_rot), (target_pos, target_yaw) = twin.object_pose(), twin.target_pose()
            pos, rot, grip = expert(
                ee_position=s[:3],
                ee_rotation=rotation_from_6d(s[3:9]),
                object_position=obj_pos,
                object_rotation=obj_rot,
                target_position=target_pos,
                target_yaw=target_yaw,
            )
            obs, reward, terminated, _, info = e.step(np.array([*pos, *rotation_to_6d(rot), grip]))
            stages.append(info["stage"])
            rewards.append(reward)
            if stages[-1] == 2 and env.privileged_state()[2] < start_z + 0.02:
                lowered.append(info["stage"])  # lowered into the slot: no longer 2 cm up
            if terminated:
                break
        assert info["is_success"] and rewards[-1] == 1.0
        assert stages.index(1) < stages.index(2) < stages.index(3)  # held and lifted, over the slot, in
        assert lowered and set(lowered) == {2}  # no longer lifted: the stage reached stays
        np.testing.assert_allclose(rewards, np.array(stages) / 3)
        obs, info = e.reset(seed=4)
        assert info["stage"] == 0 and e.step(_hold(obs))[1] == 0.0  # a new episode starts again at 0
    finally:
        e.close()


def test_bad_actions_hold_the_arm_and_are_counted(env):
    obs, _ = env.reset(seed=2)
    hold = _hold(obs)
    bad = hold.copy()
    bad[0] = np.nan
    obs, _, terminated, truncated, info = env.step(bad)
    assert info["rejected_actions"] == 1 and not terminated and not truncated
    np.testing.assert_allclose(obs["agent_pos"][:3], hold[:3], atol=2e-3)  # held where it was
    degenerate = hold.copy()
    degenerate[3:9] = 0.0  # no rotation in a zero 6-D vector
    _, _, _, _, info = env.step(degenerate)
    assert info["rejected_actions"] == 2
    with pytest.raises(ValueError, match=r"action of shape \(4,\)"):
        env.step(np.zeros(4))
    env.reset(seed=3)
    assert env.unwrapped.rejected_actions == 2  # over the env's life; per episode it starts again
    _, _, _, _, info = env.step(_hold(env.reset(seed=3)[0]))
    assert info["rejected_actions"] == 0


def test_render_is_the_depth_frame(env):
    env.reset(seed=0)
    img = env.render()
    assert img.shape == (120, 160, 3) and img.dtype == np.uint8 and img.std() > 0


def test_env_refuses_a_real_time_twin():
    from lerobot_curveflow.robots.kinova_gen3 import KinovaGen3Config

    with pytest.raises(ValueError, match="twin_realtime=False"):
        KinovaTwinEnv(robot_config=KinovaGen3Config(twin_realtime=True))


def test_gripper_levels_reach_the_robot():
    e = CurveFlowKinovaEnvConfig(gripper_levels=[0.0, 0.5, 1.0]).make_env()
    try:
        obs, _ = e.reset(seed=0)
        action = _hold(obs)
        action[-1] = 0.93
        e.step(action)
        assert e.unwrapped.robot.config.gripper_levels == [0.0, 0.5, 1.0]
        obs, *_ = e.step(action)
        assert obs["agent_pos"][len(ACTION_KEYS) - 1] == pytest.approx(1.0, abs=1e-3)  # rounded up, not 0.93
    finally:
        e.close()
    from lerobot_curveflow.robots.kinova_gen3 import KinovaGen3Config

    with pytest.raises(ValueError, match="robot_config"):
        KinovaTwinEnv(robot_config=KinovaGen3Config(twin_realtime=False), gripper_levels=[0.0, 1.0])


def test_the_camera_size_reaches_the_twin_and_the_features():
    cfg = CurveFlowKinovaEnvConfig(camera_width=80, camera_height=60)
    assert cfg.features["images.front_depth"].shape == (1, 60, 80)
    e = cfg.make_env()
    try:
        obs, _ = e.reset(seed=0)
        assert obs["images.front_depth"].shape == (1, 60, 80) and e.observation_space.contains(obs)
        cam = e.unwrapped.robot.config.camera
        # the same field of view at half the pixels: half the focal length in pixels
        assert cam.fy == pytest.approx(0.5 * KinovaGen3Config().camera.fy)
        assert 400 < np.median(obs["images.front_depth"][obs["images.front_depth"] > 0]) < 3000
    finally:
        e.close()
    with pytest.raises(ValueError, match="camera_width"):
        CurveFlowKinovaEnvConfig(camera_width=0)
    with pytest.raises(ValueError, match="camera_width"):
        KinovaTwinEnv(robot_config=KinovaGen3Config(twin_realtime=False), camera_width=80)


@pytest.mark.parametrize("task", ["battery_slot", "tool_container"])
def test_other_tasks_and_the_unseen_split(task):
    from lerobot_curveflow.robots.kinova_gen3.tasks import get_task

    train = CurveFlowKinovaEnvConfig(task=task).make_env()
    unseen = CurveFlowKinovaEnvConfig(task=task, task_split="unseen").make_env()
    try:
        assert train.unwrapped.task_description == get_task(task).description != ""
        a, _ = train.reset(seed=4)
        b, _ = unseen.reset(seed=4)
        assert a["environment_state"].shape == (8,)
        twin = train.unwrapped.twin
        np.testing.assert_allclose(a["environment_state"][4:7], twin.target_pose()[0], atol=1e-6)
        assert train.unwrapped.twin.layout.object != unseen.unwrapped.twin.layout.object  # held-out objects
    finally:
        train.close()
        unseen.close()
    with pytest.raises(ValueError, match="--env.task_split"):
        CurveFlowKinovaEnvConfig(task=task, task_split="test")


@pytest.fixture
def joint_env():
    e = CurveFlowKinovaEnvConfig(control="joint").make_env()
    yield e
    e.close()


def test_joint_control_spaces_and_features(joint_env):
    from lerobot_curveflow.robots.kinova_gen3.schema import JOINT_ACTION_KEYS, JOINT_STATE_KEYS

    obs, _ = joint_env.reset(seed=0)
    assert obs["agent_pos"].shape == (len(JOINT_STATE_KEYS),) == (8,)
    assert joint_env.action_space.shape == (len(JOINT_ACTION_KEYS),)
    state = joint_env.unwrapped.twin.read_state()
    np.testing.assert_allclose(obs["agent_pos"][:7], state.joints, atol=1e-6)
    cfg = CurveFlowKinovaEnvConfig(control="joint")
    assert cfg.features["agent_pos"].shape == (8,) and cfg.features["action"].shape == (8,)
    assert cfg.gym_kwargs["control"] == "joint"
    with pytest.raises(ValueError, match="--env.control"):
        CurveFlowKinovaEnvConfig(control="velocity")


def test_the_expert_solves_a_layout_in_joint_space(joint_env):
    """The expert's pose targets, turned into joint targets as the joint-space dataset turns them, solve the
    task through joint control: nothing the task needs is lost in joint space."""
    from lerobot_curveflow.robots.kinova_gen3.joint_space import JointSpaceFrames

    obs, _ = joint_env.reset(seed=1)
    expert = SortExpert(period_s=joint_env.unwrapped.robot.config.period_s)
    to_joints = JointSpaceFrames()
    twin = joint_env.unwrapped.twin
    for _ in range(300):
        s = twin.read_state()
        part_pos, part_rot = twin.part_pose()
        pos, rot, grip = expert(
            ee_position=s.position,
            ee_rotation=s.rotation,
            part_position=part_pos,
            part_rotation=part_rot,
            bin_position=twin.bin_position(),
        )
        full_state = np.array([*s.position, *rotation_to_6d(s.rotation), s.gripper, *s.joints])
        joint_state, joint_action = to_joints(full_state, np.array([*pos, *rotation_to_6d(rot), grip]))
        np.testing.assert_allclose(joint_state, obs["agent_pos"], atol=1e-5)
        obs, reward, terminated, truncated, info = joint_env.step(joint_action)
        if terminated or truncated:
            break
    assert terminated and not truncated and info["is_success"] and reward == 1.0


def test_a_bad_joint_action_holds_the_arm_and_is_counted(joint_env):
    env = joint_env.unwrapped
    obs, _ = joint_env.reset(seed=2)
    twin = env.twin
    start = twin.measured_pose()[0]
    pos, rot = twin.measured_pose()
    far = twin.ik.solve(q_start=obs["agent_pos"][:7], position=pos + np.array([0.0, 0.08, 0.0]), rotation=rot)
    moving = np.append(far, obs["agent_pos"][7])
    for _ in range(3):
        obs, _, _, _, info = joint_env.step(moving)
    assert info["rejected_actions"] == 0 and np.linalg.norm(twin.measured_pose()[0] - start) > 0.005
    bad = moving.copy()
    bad[2] = np.inf
    obs, _, terminated, _, info = joint_env.step(bad)
    assert info["rejected_actions"] == 1 and not terminated
    assert any("rejected" in e for e in map(str, env.robot.safety_events))  # the robot's own refusal
    held = twin.measured_pose()[0]
    twin.advance(5)  # no new command: the arm stays where the refusal stopped it, short of the target
    assert np.linalg.norm(twin.measured_pose()[0] - held) < 0.005
    assert np.linalg.norm(twin.measured_pose()[0] - (pos + [0.0, 0.08, 0.0])) > 0.03
