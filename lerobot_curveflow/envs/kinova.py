"""``--env.type=curveflow_kinova``: the Kinova Gen3 twin and its task as a gym env, for ``lerobot-eval``.

The env drives the robot adapter that ``lerobot-rollout`` drives (``KinovaGen3`` on the synchronous twin:
one 50 ms control period per step, the safety layer and the watchdog on every action) and observes what the
robot gives, in the form LeRobot's dataset reader gives the recorded frames:

- ``agent_pos`` (17,) -> ``observation.state`` (the robot's ``STATE_KEYS``);
- ``images.<cam>_depth`` (1, H, W) float32 millimetres -> ``observation.images.<cam>_depth`` (a checkpoint
  trained on the collector's or a ``lerobot-record`` dataset turns it into points in its own preprocessor;
  H x W is ``camera_height`` x ``camera_width``, by default the robot camera's 120 x 160, and must be the
  size the checkpoint's demonstrations were collected at, which its preprocessor checks);
- ``environment_state`` (8,): the object's position and yaw, the target fixture's (bin, peg, slot, box)
  position and yaw, privileged, for state-based reference policies only.

Action (10,): the absolute tool pose target and gripper (``ACTION_KEYS``).

``control="joint"`` makes it the arm of a joint-space user (an SO-100's kind of data): ``agent_pos`` (8,) =
joint angles (7, rad) and gripper opening, action (8,) = joint-angle targets and gripper
(``JOINT_STATE_KEYS``, ``JOINT_ACTION_KEYS``). A joint target becomes the tool pose it puts the TCP at
(forward kinematics of the twin's arm), which goes through the same safety layer and servo as a pose
action: the tool goes where the target puts it up to the safety layer's clamps (workspace, step and speed
limits) and the servo's tracking, and the 7-DoF arm's redundancy is resolved by the servo's IK, so the
joints reached may differ from the targets by a motion along the null space.

``task`` is one of the twin's tasks (``robots/kinova_gen3/tasks``) and ``task_split`` its objects (``train``
or ``unseen``). Success: the task's simulator test (``info["is_success"]``), which ends the episode.
``reset(seed=s)`` lays the scene out as the collector's seed ``s`` does, so evaluation seeds that were not
collected are held-out layouts.

Reward: the episode's progress so far, ``stage / 3`` (``info["stage"]``, never decreasing within an episode):
1 the object held by the fingers and ``LIFT_M`` above where it stood, 2 also within ``OVER_TARGET_M``
(horizontally) of the target fixture's centre, where the experts carry it, 3 success. ``lerobot-eval``'s
``avg_max_reward`` is then the mean progress, which tells a policy that grasps and carries apart from one that
never grasps when both succeed 0% (its ``avg_sum_reward``, the stage summed over steps, means nothing).
The stages are progress, not partial success: the thresholds are the same for every task.

Bad input never ends an evaluation: an action with NaN/inf or a degenerate rotation is refused by the robot,
which holds the arm (counted in ``info["rejected_actions"]``); a failed camera read gives a frame without a
view, on which the policy holds (``info["camera_failures"]``; both count the episode so far).
"""

from __future__ import annotations

import logging
import math
import tempfile
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from lerobot_curveflow.robots.kinova_gen3.schema import ENV_STATE_DIM

logger = logging.getLogger(__name__)

MAX_EPISODE_STEPS = 300  # 15 s at 20 Hz
LIFT_M = 0.02  # progress stage 1: the object this far above its start height
OVER_TARGET_M = 0.01  # stage 2: lifted, its centre this close to the target's (horizontal distance)
STAGES = 3
CONTROLS = ("pose", "joint")


class KinovaTwinEnv(gym.Env):
    """The Kinova twin's task through the robot adapter (module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        *,
        task: str = "sort",
        task_split: str = "train",
        render_mode: str | None = "rgb_array",
        settle_periods: int = 10,
        robot_config: Any = None,
        control: str = "pose",
        gripper_levels: list[float] | None = None,
        camera_width: int | None = None,
        camera_height: int | None = None,
    ):
        from lerobot_curveflow.robots.kinova_gen3 import KinovaGen3, KinovaGen3Config
        from lerobot_curveflow.robots.kinova_gen3.config_kinova_gen3 import KinovaGen3CameraConfig
        from lerobot_curveflow.robots.kinova_gen3.schema import (
            ACTION_KEYS,
            JOINT_ACTION_KEYS,
            JOINT_STATE_KEYS,
            STATE_KEYS,
        )
        from lerobot_curveflow.robots.kinova_gen3.tasks import TASK_NAMES, get_task

        if task not in TASK_NAMES:
            raise ValueError(f"--env.task must be one of {list(TASK_NAMES)}, got '{task}'")
        if control not in CONTROLS:
            raise ValueError(f"--env.control must be one of {list(CONTROLS)}, got '{control}'")
        self.control = control
        self.task = task
        self.task_description = get_task(task).description  # the collector's dataset task string
        self.render_mode = render_mode
        self.settle_periods = int(settle_periods)
        beside = [
            name
            for name, v in [
                ("gripper_levels", gripper_levels),
                ("camera_width", camera_width),
                ("camera_height", camera_height),
            ]
            if v is not None
        ]
        if robot_config is not None and beside:
            raise ValueError(
                f"{', '.join(beside)} given beside robot_config: set them on it instead "
                "(robot_config.gripper_levels, robot_config.camera.width / .height)"
            )
        default_cam = KinovaGen3CameraConfig()
        width = default_cam.width if camera_width is None else int(camera_width)
        height = default_cam.height if camera_height is None else int(camera_height)
        if width < 1 or height < 1:
            raise ValueError(f"the camera needs at least 1 x 1 pixels, got {width} x {height}")
        config = robot_config or KinovaGen3Config(
            twin_realtime=False,
            calibration_dir=Path(tempfile.gettempdir()) / "kinova_gen3_calib",
            write_camera_file=False,
            task=task,
            task_split=task_split,
            gripper_levels=gripper_levels,
            camera=KinovaGen3CameraConfig(width=width, height=height),
        )
        if config.task != task:
            raise ValueError(f"robot_config.task={config.task!r} differs from task={task!r}")
        if config.backend != "twin" or config.twin_realtime:
            raise ValueError("KinovaTwinEnv needs the twin backend with twin_realtime=False")
        self.robot = KinovaGen3(config)
        self.robot.connect()
        self.twin = self.robot.backend
        cam = config.camera
        joint = control == "joint"
        self._state_keys = tuple(JOINT_STATE_KEYS if joint else STATE_KEYS)
        self._action_keys = tuple(JOINT_ACTION_KEYS if joint else ACTION_KEYS)
        self._pose_keys = tuple(ACTION_KEYS)
        self.depth_obs_key = f"images.{cam.name}_depth"
        self._depth_raw_key = f"{cam.name}_depth"
        self._depth_to_mm = float(cam.depth_scale) * 1000.0
        self.observation_space = gym.spaces.Dict(
            {
                "agent_pos": gym.spaces.Box(-np.inf, np.inf, (len(self._state_keys),), np.float32),
                self.depth_obs_key: gym.spaces.Box(0.0, np.inf, (1, cam.height, cam.width), np.float32),
                "environment_state": gym.spaces.Box(-np.inf, np.inf, (ENV_STATE_DIM,), np.float32),
            }
        )
        self.action_space = gym.spaces.Box(-np.inf, np.inf, (len(self._action_keys),), np.float32)
        self.rejected_actions = 0
        self._episode_rejected = 0
        self._camera_failures_at_reset = 0
        self._last_depth: np.ndarray | None = None
        self._start_z = 0.0
        self._stage = 0

    # --- observation ---
    def _observe(self) -> dict[str, np.ndarray]:
        obs = self.robot.get_observation()
        depth = np.asarray(obs[self._depth_raw_key], dtype=np.float32)[..., 0] * self._depth_to_mm  # (H, W)
        self._last_depth = depth
        return {
            "agent_pos": np.array([obs[k] for k in self._state_keys], dtype=np.float32),
            self.depth_obs_key: depth[None],
            "environment_state": self.privileged_state(),
        }

    def privileged_state(self) -> np.ndarray:
        """(8,): object position (3,) and yaw (rad), target fixture position (3,) and yaw: the simulator's,
        not the camera's (``ENV_STATE_KEYS``; what the collector stores as ``observation.environment_state``)."""
        return self.twin.privileged_state()

    def _update_stage(self, state: np.ndarray, *, success: bool) -> int:
        """The episode's progress stage so far (module docstring), from the observation's privileged state
        (8,) and the fingers' contact."""
        lifted = state[2] - self._start_z >= LIFT_M and self.twin.object_held()
        over = lifted and float(np.hypot(*(state[:2] - state[4:6]))) <= OVER_TARGET_M
        self._stage = max(self._stage, STAGES if success else 2 if over else 1 if lifted else 0)
        return self._stage

    def _info(self, *, success: bool) -> dict[str, Any]:
        return {
            "is_success": bool(success),
            "stage": self._stage,
            "rejected_actions": self._episode_rejected,
            "camera_failures": self.robot.camera_failures - self._camera_failures_at_reset,
        }

    # --- gym API ---
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.robot.reset_twin(seed=seed)
        self._episode_rejected = 0
        self._camera_failures_at_reset = self.robot.camera_failures
        obs = self._observe()
        self._start_z = float(obs["environment_state"][2])
        self._stage = 0
        return obs, self._info(success=False)

    def step(self, action):
        from lerobot_curveflow.robots.kinova_gen3.safety import UnsafeActionError

        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (len(self._action_keys),):
            raise ValueError(
                f"KinovaTwinEnv: action of shape {action.shape}, expected ({len(self._action_keys)},) "
                f"({list(self._action_keys)})"
            )
        try:
            self.robot.send_action(self._pose_action(action))
        except UnsafeActionError as e:  # the robot holds the arm; this period passes without a command
            self.rejected_actions += 1
            self._episode_rejected += 1
            if self._episode_rejected == 1:
                bad = [k for k, v in zip(self._action_keys, action) if not math.isfinite(v)]
                named = f" (non-finite {bad})" if bad and self.control == "joint" else ""
                logger.warning("curveflow_kinova: action refused (%s)%s; the arm holds", e, named)
            self.robot.advance_twin(1)
        success = self.twin.is_success()
        if success and self.settle_periods:  # judged again once the part has come to rest
            self.robot.advance_twin(self.settle_periods)
            success = self.twin.is_success()
        obs = self._observe()
        stage = self._update_stage(obs["environment_state"], success=success)
        return obs, stage / STAGES, bool(success), False, self._info(success=success)

    def _pose_action(self, action: np.ndarray) -> dict[str, float]:
        """The robot's pose action for the env's action (10,) or, in joint control, (8,): the pose that
        forward kinematics gives. A non-finite joint target gives a NaN pose, which the robot refuses and
        holds the arm for, as it does a NaN pose action (its safety events record it)."""
        if self.control == "pose":
            return dict(zip(self._action_keys, action.tolist()))
        from lerobot_curveflow.robots.kinova_gen3.safety import rotation_to_6d

        n = len(self._action_keys) - 1  # the joints; the last value is the gripper
        if not np.isfinite(action[:n]).all():
            return dict.fromkeys(self._pose_keys[:-1], math.nan) | {self._pose_keys[-1]: float(action[n])}
        pos, rot = self.twin.ik.forward(action[:n])
        return dict(zip(self._pose_keys, [*pos, *rotation_to_6d(rot), float(action[n])]))

    def render(self) -> np.ndarray | None:
        """The last depth frame as a grey image (H, W, 3) uint8 (near = light), for lerobot-eval's videos."""
        if self.render_mode != "rgb_array" or self._last_depth is None:
            return None
        depth = self._last_depth
        valid = depth > 0
        if not valid.any():
            return np.zeros((*depth.shape, 3), dtype=np.uint8)
        near, far = float(depth[valid].min()), float(depth[valid].max())
        grey = np.where(valid, 255.0 * (far - depth) / max(far - near, 1e-6), 0.0)
        return np.repeat(grey.astype(np.uint8)[..., None], 3, axis=-1)

    def close(self):
        if self.robot.is_connected:
            self.robot.disconnect()
        if self.rejected_actions:
            logger.warning(
                "curveflow_kinova: %d action(s) refused over the env's life", self.rejected_actions
            )


def make_kinova_env(*, max_episode_steps: int = MAX_EPISODE_STEPS, **kwargs) -> gym.Env:
    """One ``TimeLimit``-wrapped ``KinovaTwinEnv``."""
    return gym.wrappers.TimeLimit(KinovaTwinEnv(**kwargs), max_episode_steps=max_episode_steps)
