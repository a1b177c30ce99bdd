"""`--env.type=curveflow_fetch`, `curveflow_metaworld` and `curveflow_kinova`: the envs as LeRobot EnvConfigs.

The envs output `agent_pos` -> `observation.state` (Fetch (8,), Meta-World (9,)), `points` ->
`observation.points` (N, 3) and `environment_state` -> `observation.environment_state` (privileged object
poses: Fetch (6,) where there is a block, Meta-World (17,))
directly (computed with the same DepthToPointsStep code the policy preprocessor runs on depth datasets);
the preprocessor's `curveflow_depth_to_points` step passes points through unchanged. The Kinova env outputs
the robot's depth image instead (`images.front_depth` -> `observation.images.front_depth`, millimetres),
which the checkpoint's own preprocessor turns into points, as on the robot.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig

from .fetch import MAX_EPISODE_STEPS, SECTORS, TASKS
from .fetch_schema import ACTION_DIM, ENV_STATE_DIM, STATE_DIM

ENV_TYPE = "curveflow_fetch"
# The point-cloud envs' observation keys -> the policy's batch keys (LeRobot's `features_map`).
FEATURES_MAP = {
    "action": "action",
    "agent_pos": "observation.state",
    "points": "observation.points",
    "environment_state": "observation.environment_state",
}


@EnvConfig.register_subclass(ENV_TYPE)
@dataclass
class CurveFlowFetchEnvConfig(EnvConfig):
    """Fetch Push / PickAndPlace / Reach with point clouds; variants as options (see envs/fetch.py)."""

    task: str | None = "push"
    fps: int = 25
    episode_length: int = MAX_EPISODE_STEPS
    num_points: int = 512
    image_size: int = 128
    camera: str = "external_camera_0"
    camera_orbit_deg: float = 0.0
    sector: str = "all"
    noise_std: float = 0.0
    drop_fraction: float = 0.0
    blackout: bool = False
    perturb_every: int = 2
    perturb_phase: int = 1
    render_mode: str = "rgb_array"
    render_size: int = 256
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=lambda: dict(FEATURES_MAP))

    def __post_init__(self):
        if self.task not in TASKS:
            raise ValueError(f"--env.task must be one of {sorted(TASKS)}, got '{self.task}'")
        if self.sector not in SECTORS:
            raise ValueError(f"--env.sector must be one of {sorted(SECTORS)}, got '{self.sector}'")
        self.features = {
            "action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
            "points": PolicyFeature(type=FeatureType.STATE, shape=(self.num_points, 3)),
        }
        if self.task != "reach":  # the block's pose (privileged; for state-based reference policies)
            self.features["environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(ENV_STATE_DIM,))

    @property
    def gym_kwargs(self) -> dict:
        return {
            "task": self.task,
            "num_points": self.num_points,
            "image_size": self.image_size,
            "camera": self.camera,
            "camera_orbit_deg": self.camera_orbit_deg,
            "sector": self.sector,
            "noise_std": self.noise_std,
            "drop_fraction": self.drop_fraction,
            "blackout": self.blackout,
            "perturb_every": self.perturb_every,
            "perturb_phase": self.perturb_phase,
            "render_mode": self.render_mode,
            "render_size": self.render_size,
            "max_episode_steps": self.episode_length,
        }

    def make_env(self) -> gym.Env:
        """One TimeLimit-wrapped FetchPointCloudEnv with this config."""
        from .fetch import make_fetch_env

        return make_fetch_env(**self.gym_kwargs)

    def create_envs(
        self, n_envs: int, use_async_envs: bool = False
    ) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        return _vector_envs(ENV_TYPE, self.make_env, n_envs, use_async_envs)


METAWORLD_ENV_TYPE = "curveflow_metaworld"


@EnvConfig.register_subclass(METAWORLD_ENV_TYPE)
@dataclass
class CurveFlowMetaWorldEnvConfig(EnvConfig):
    """Any of the 50 Meta-World v3 tasks with DP3's point-cloud observation (see envs/metaworld.py).

    ``--env.task=pick-place`` (``pick-place-v3`` and ``pick_place`` work too). ``observation.state`` is the
    9-D end-effector and finger positions; ``observation.environment_state`` (17,) is privileged (object
    poses and goal), for state-based reference policies only. ``render_rgb``: lerobot-eval's videos from
    the RGB camera (~600 ms a frame here) instead of the depth frame the observation already rendered.
    ``--env.noise_std`` / ``--env.drop_fraction`` perturb one frame in every ``perturb_every`` (Gaussian noise
    in metres / a fraction of the points dropped; ``envs/depth_view.py``), the paper's Table III test.
    """

    task: str | None = "reach"
    fps: int = 80
    episode_length: int = 200
    num_points: int = 512
    image_size: int = 128
    terminate_on_success: bool = True
    render_rgb: bool = False
    render_mode: str = "rgb_array"
    noise_std: float = 0.0
    drop_fraction: float = 0.0
    perturb_every: int = 2
    perturb_phase: int = 1
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=lambda: dict(FEATURES_MAP))

    def __post_init__(self):
        from .metaworld import canonical_task
        from .metaworld_schema import ACTION_DIM as MW_ACTION_DIM
        from .metaworld_schema import ENV_STATE_DIM as MW_ENV_STATE_DIM
        from .metaworld_schema import STATE_DIM as MW_STATE_DIM

        self.task = canonical_task(self.task)
        if self.episode_length < 1 or self.num_points < 1 or self.image_size < 8:
            raise ValueError("episode_length and num_points must be >= 1 and image_size >= 8")
        self.features = {
            "action": PolicyFeature(type=FeatureType.ACTION, shape=(MW_ACTION_DIM,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(MW_STATE_DIM,)),
            "points": PolicyFeature(type=FeatureType.STATE, shape=(self.num_points, 3)),
            "environment_state": PolicyFeature(type=FeatureType.ENV, shape=(MW_ENV_STATE_DIM,)),
        }

    @property
    def gym_kwargs(self) -> dict:
        return {
            "task": self.task,
            "num_points": self.num_points,
            "image_size": self.image_size,
            "terminate_on_success": self.terminate_on_success,
            "render_rgb": self.render_rgb,
            "render_mode": self.render_mode,
            "max_episode_steps": self.episode_length,
            "noise_std": self.noise_std,
            "drop_fraction": self.drop_fraction,
            "perturb_every": self.perturb_every,
            "perturb_phase": self.perturb_phase,
        }

    def make_env(self) -> gym.Env:
        from .metaworld import make_metaworld_env

        return make_metaworld_env(**self.gym_kwargs)

    def create_envs(
        self, n_envs: int, use_async_envs: bool = False
    ) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        return _vector_envs(METAWORLD_ENV_TYPE, self.make_env, n_envs, use_async_envs)


KINOVA_ENV_TYPE = "curveflow_kinova"


def _kinova_camera():
    from lerobot_curveflow.robots.kinova_gen3.config_kinova_gen3 import KinovaGen3CameraConfig

    return KinovaGen3CameraConfig()


@EnvConfig.register_subclass(KINOVA_ENV_TYPE)
@dataclass
class CurveFlowKinovaEnvConfig(EnvConfig):
    """The Kinova Gen3 twin's task through the robot adapter (see envs/kinova.py): ``lerobot-eval
    --env.type=curveflow_kinova --env.task=battery_slot [--env.task_split=unseen]`` prints the success over
    its seeds.

    ``--env.control=joint``: joint-angle state (8,) and actions (8,) instead of the tool pose (envs/kinova.py).
    ``--env.gripper_levels=[0.0,0.5,1.0]``: each gripper command rounded to the nearest of these openings
    before it is sent (the robot's ``gripper_levels``: the openings the demonstrations commanded).
    ``--env.camera_width=640 --env.camera_height=480``: the twin camera's size, as the demonstrations were
    collected (``curveflow-kinova-collect --camera-width``; default 160 x 120).
    ``observation.state`` (17,) and ``observation.images.front_depth`` (1, H, W) in millimetres, as the
    collector's dataset gives them; ``observation.environment_state`` (8,) is privileged (object and target
    positions and yaws), for state-based reference policies only.
    """

    task: str | None = "sort"
    task_split: str = "train"
    control: str = "pose"
    fps: int = 20
    episode_length: int = 300
    settle_periods: int = 10
    gripper_levels: list[float] | None = None  # the robot's: gripper commands rounded to these openings
    # the twin camera's depth stream, as the demonstrations were collected (the robot camera's default size)
    camera_width: int = field(default_factory=lambda: _kinova_camera().width)
    camera_height: int = field(default_factory=lambda: _kinova_camera().height)
    render_mode: str = "rgb_array"
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self):
        from lerobot_curveflow.robots.kinova_gen3.config_kinova_gen3 import KinovaGen3CameraConfig
        from lerobot_curveflow.robots.kinova_gen3.schema import (
            ACTION_KEYS,
            JOINT_ACTION_KEYS,
            JOINT_STATE_KEYS,
            STATE_KEYS,
        )
        from lerobot_curveflow.robots.kinova_gen3.tasks import SPLITS, TASK_NAMES

        from .kinova import CONTROLS, ENV_STATE_DIM

        if self.task not in TASK_NAMES:
            raise ValueError(f"--env.task must be one of {list(TASK_NAMES)}, got '{self.task}'")
        if self.task_split not in SPLITS:
            raise ValueError(f"--env.task_split must be one of {list(SPLITS)}, got '{self.task_split}'")
        if self.control not in CONTROLS:
            raise ValueError(f"--env.control must be one of {list(CONTROLS)}, got '{self.control}'")
        joint = self.control == "joint"
        state_keys = JOINT_STATE_KEYS if joint else STATE_KEYS
        action_keys = JOINT_ACTION_KEYS if joint else ACTION_KEYS
        if self.episode_length < 1:
            raise ValueError(f"--env.episode_length must be >= 1, got {self.episode_length}")
        levels = self.gripper_levels
        if levels is not None and (not levels or not all(0.0 <= float(v) <= 1.0 for v in levels)):
            raise ValueError(f"--env.gripper_levels must be openings in [0, 1], got {levels}")
        if self.camera_width < 1 or self.camera_height < 1:
            raise ValueError(
                f"--env.camera_width / --env.camera_height must be >= 1, got {self.camera_width} x {self.camera_height}"
            )
        cam = KinovaGen3CameraConfig(width=self.camera_width, height=self.camera_height)
        depth = f"images.{cam.name}_depth"
        self.features = {
            "action": PolicyFeature(type=FeatureType.ACTION, shape=(len(action_keys),)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(len(state_keys),)),
            depth: PolicyFeature(type=FeatureType.VISUAL, shape=(1, cam.height, cam.width)),
            "environment_state": PolicyFeature(type=FeatureType.ENV, shape=(ENV_STATE_DIM,)),
        }
        self.features_map = {
            "action": "action",
            "agent_pos": "observation.state",
            depth: f"observation.{depth}",
            "environment_state": "observation.environment_state",
        }

    @property
    def gym_kwargs(self) -> dict:
        return {
            "task": self.task,
            "task_split": self.task_split,
            "control": self.control,
            "settle_periods": self.settle_periods,
            "gripper_levels": self.gripper_levels,
            "camera_width": self.camera_width,
            "camera_height": self.camera_height,
            "render_mode": self.render_mode,
            "max_episode_steps": self.episode_length,
        }

    def make_env(self) -> gym.Env:
        from .kinova import make_kinova_env

        return make_kinova_env(**self.gym_kwargs)

    def create_envs(
        self, n_envs: int, use_async_envs: bool = False
    ) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        return _vector_envs(KINOVA_ENV_TYPE, self.make_env, n_envs, use_async_envs)


def _vector_envs(
    env_type: str, make_one, n_envs: int, use_async_envs: bool
) -> dict[str, dict[int, gym.vector.VectorEnv]]:
    """``{env_type: {0: vector env}}`` of n_envs copies (same-step autoreset), async only when asked: what
    LeRobot's ``create_envs`` returns."""
    from gymnasium.vector import AutoresetMode

    if use_async_envs and n_envs > 1:
        vec = gym.vector.AsyncVectorEnv(
            [make_one] * n_envs, autoreset_mode=AutoresetMode.SAME_STEP, context="forkserver"
        )
    else:
        vec = gym.vector.SyncVectorEnv([make_one] * n_envs, autoreset_mode=AutoresetMode.SAME_STEP)
    return {env_type: {0: vec}}
