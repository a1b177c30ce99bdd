"""A covered camera during a rollout on the twin: the policy holds the arm, then the run stops clearly.

The loop is LeRobot's own inference path as `lerobot-rollout` runs it (SyncInferenceEngine: dataset frame
-> preprocessor -> select_action -> postprocessor), on the synchronous twin, with a small untrained
CurveFlow whose preprocessor is built from this robot's camera like a trained checkpoint's.
"""

import pytest
import torch
from lerobot.rollout.inference.sync import SyncInferenceEngine
from lerobot.utils.constants import OBS_STR
from lerobot.utils.feature_utils import build_dataset_frame, combine_feature_dicts, hw_to_dataset_features

from lerobot_curveflow.pointcloud.processor import EmptyViewError
from lerobot_curveflow.robots.kinova_gen3.schema import (
    ACTION_KEYS,
)
from lerobot_curveflow.validation import NonFiniteError

MAX_EMPTY = 4


def _engine(robot, tmp_path, tiny_depth_policy, **fixture):
    cam = robot.config.camera
    policy, pre, post = tiny_depth_policy(robot, tmp_path, max_empty_frames=MAX_EMPTY, **fixture)
    obs_hw = {k: v for k, v in robot.observation_features.items() if k != cam.name}  # depth + state
    features = combine_feature_dicts(
        hw_to_dataset_features(robot.action_features, "action"), hw_to_dataset_features(obs_hw, OBS_STR)
    )
    engine = SyncInferenceEngine(
        policy=policy,
        preprocessor=pre,
        postprocessor=post,
        dataset_features=features,
        ordered_action_keys=list(ACTION_KEYS),
        task="",
        device="cpu",
        robot_type=robot.name,
    )
    engine.reset()
    return engine, features


def _tick(robot, engine, features):
    """One control period as lerobot-rollout runs it: observe, infer, send; returns (policy action, sent)."""
    obs = robot.get_observation()
    action = engine.get_action(build_dataset_frame(features, obs, prefix=OBS_STR))
    sent = robot.send_action({k: float(action[i]) for i, k in enumerate(ACTION_KEYS)})
    return action, sent


POSE_KEYS = ACTION_KEYS[:-1]  # tool position and rotation6d; the last key is the gripper


def _pose(robot):
    obs = robot.get_observation()
    return torch.tensor([obs[k] for k in POSE_KEYS])


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_a_covered_camera_holds_the_arm_then_stops_the_rollout(
    make_twin_robot, tmp_path, caplog, tiny_depth_policy
):
    torch.manual_seed(0)
    robot = make_twin_robot()
    engine, features = _engine(robot, tmp_path, tiny_depth_policy)
    for _ in range(3):  # a few real frames
        last, _ = _tick(robot, engine, features)
    robot.backend.blind_camera()
    start = _pose(robot)
    with caplog.at_level("WARNING"):
        for _ in range(MAX_EMPTY - 1):  # held: where the arm is, the gripper as last commanded
            pose = _pose(robot)
            action, sent = _tick(robot, engine, features)
            torch.testing.assert_close(action[:-1], pose, atol=1e-4, rtol=0)
            assert action[-1] == last[-1]
        assert (
            sum("no point inside the crop box" in r.message for r in caplog.records) == 1
        )  # once per streak
        with pytest.raises(EmptyViewError, match=rf"^{MAX_EMPTY} consecutive unusable live frame"):
            _tick(robot, engine, features)
    assert (_pose(robot)[:3] - start[:3]).norm() < 0.01  # the arm stayed (it was moving before)


def test_the_view_returning_ends_the_hold_and_the_policy_acts_again(
    make_twin_robot, tmp_path, tiny_depth_policy
):
    torch.manual_seed(0)
    robot = make_twin_robot()
    engine, features = _engine(robot, tmp_path, tiny_depth_policy)
    _tick(robot, engine, features)
    robot.backend.blind_camera()
    for _ in range(MAX_EMPTY - 1):
        _tick(robot, engine, features)
    robot.backend.blind_camera(False)
    actions = []
    for _ in range(2 * MAX_EMPTY):  # streaks restart: no stop however long the run
        pose = _pose(robot)
        actions.append((_tick(robot, engine, features)[0], pose))
        robot.backend.blind_camera(not robot.backend.camera_blind)
    for i, (action, pose) in enumerate(actions):
        held = torch.allclose(action[:-1], pose, atol=1e-4)
        assert held == (i % 2 == 1)  # seen frames get the policy's action, blind ones the hold


@pytest.mark.parametrize("self_filter", [None, {"robot": "kinova_gen3", "margin": 0.01}])
def test_a_non_finite_state_frame_holds_the_arm_and_the_rollout_goes_on(
    make_twin_robot, tmp_path, monkeypatch, caplog, tiny_depth_policy, self_filter
):
    """A glitch in the robot's feedback (one NaN joint, then an inf position) is one bad frame each, not
    the end of the rollout: the policy holds at the last finite pose, then acts again. With the self filter
    the NaN joint also empties the frame's cloud (it cannot place the arm): the same hold."""
    torch.manual_seed(0)
    robot = make_twin_robot()
    engine, features = _engine(robot, tmp_path, tiny_depth_policy, self_filter=self_filter)
    real = robot.get_observation
    glitch = {"key": None}
    seen = []

    def observe():
        obs = real()
        if glitch["key"] is not None:
            obs[glitch["key"]] = float("nan") if "joint" in glitch["key"] else float("inf")
        seen.append(torch.tensor([obs[k] for k in POSE_KEYS]))
        return obs

    monkeypatch.setattr(robot, "get_observation", observe)
    for _ in range(3):
        last, _ = _tick(robot, engine, features)
    with caplog.at_level("WARNING"):
        for key in ("joint_4.pos", "ee.y.pos"):
            glitch["key"] = key
            action, _ = _tick(robot, engine, features)
            assert torch.isfinite(action).all()
            # held at the last finite pose the policy saw (the frame before), the gripper as last commanded
            torch.testing.assert_close(action[:-1], seen[-2], atol=1e-4, rtol=0)
            assert action[-1] == last[-1]
            glitch["key"] = None
            last, _ = _tick(robot, engine, features)  # and acting again, from the next frame on
            assert not torch.allclose(last[:-1], seen[-1], atol=1e-4)
    warned = [r.message for r in caplog.records if "non-finite 'observation.state'" in r.message]
    assert len(warned) == 2, warned  # the policy's hold, once per bad streak
    engine.reset()  # a new episode whose first frame has no finite state: nothing to hold at, it says so
    glitch["key"] = "joint_4.pos"
    with pytest.raises(NonFiniteError, match=r"^'observation.state' contains 1 NaN .*no finite state"):
        _tick(robot, engine, features)


def test_camera_read_failures(make_twin_robot, tmp_path, monkeypatch, tiny_depth_policy):
    torch.manual_seed(0)
    robot = make_twin_robot()

    def timeout(**_):
        raise TimeoutError("RealSense frame did not arrive")

    working = robot.backend.read_camera
    monkeypatch.setattr(robot.backend, "read_camera", timeout)
    with pytest.raises(TimeoutError):  # no frame since connect(): misconfigured, not a dropped frame
        robot.get_observation()
    monkeypatch.setattr(robot.backend, "read_camera", working)
    engine, features = _engine(robot, tmp_path, tiny_depth_policy)
    _tick(robot, engine, features)
    monkeypatch.setattr(robot.backend, "read_camera", timeout)
    before = torch.tensor(robot.backend.read_state().position, dtype=torch.float32)
    action, _ = _tick(robot, engine, features)  # a blank frame: the policy holds where the arm is
    assert robot.camera_failures == 1 and robot.is_connected
    torch.testing.assert_close(action[:3], before, atol=1e-4, rtol=0)
    strict = make_twin_robot(camera_failure="error")  # what the collector uses
    strict.get_observation()
    monkeypatch.setattr(strict.backend, "read_camera", timeout)
    with pytest.raises(TimeoutError):
        strict.get_observation()
