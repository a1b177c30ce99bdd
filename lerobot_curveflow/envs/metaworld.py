"""Meta-World v3 tasks observed as DP3 observes them: a depth camera's point cloud and the robot's positions.

Observation (gym Dict), DP3's protocol (3D Diffusion Policy, arXiv 2403.03954: its Meta-World env and paper):
- ``points`` (N, 3) float32, world frame: planar depth of the ``corner2`` camera moved to DP3's position
  (0.6, 0.295, 0.8), 128 x 128 px by default, back-projected, cropped to the workspace box (the table top
  z = 0 removed by its lower bound) and farthest-point sampled to N (512 by default), through the same
  ``DepthToPointsStep`` as the policy's preprocessor;
- ``agent_pos`` (9,) = end-effector (the tool centre point; DP3 takes the hand body 4.5 cm above it) and
  finger pad positions (``envs/metaworld_schema.py``); no goal and no object pose;
- ``environment_state`` (17,) = the privileged object poses and goal, for state-based references only.

Action (4,): world-frame delta xyz (0.01 m per unit, clipped to [-1, 1]) and the gripper effort.
Episodes: 200 steps (DP3's cut; Meta-World's own is 500), success = ``info["success"]`` at any step; the
episode ends at the first success (``terminate_on_success``, as LeRobot's own Meta-World env), which
leaves "success at any step" unchanged and saves rendering the frames after it.

Layouts: a new random layout (object and goal positions from Meta-World's own ranges) at every reset;
``reset(seed=s)`` gives layout s on every machine (Meta-World's seeded layout sampler, reseeded; the arm
settles home from where the last episode left it, so the first cloud agrees to ~1e-5 m, not bit for bit); the
demonstrations use seeds 0.. and evaluations 1000.. (lerobot-eval's default), so they never share a layout.

``render()`` returns the last depth frame as a colour image (free: the observation already rendered it)
unless ``render_rgb`` asks for the camera's RGB, which costs ~600 ms a frame on this CPU renderer (lerobot-eval
renders up to 10 episodes into videos). Bad frames: ``envs/depth_view.py`` (the first frame's fallback
point is the end-effector). ``noise_std`` / ``drop_fraction`` perturb one frame in every ``perturb_every``
(``envs/depth_view.py``; the paper's Table III test); the clean frames are the collector's.
"""

from __future__ import annotations

import json
import os
from functools import lru_cache
from importlib import resources
from typing import Any

import gymnasium as gym
import numpy as np

from lerobot_curveflow.envs.depth_view import DepthCloudEnv
from lerobot_curveflow.envs.metaworld_schema import ACTION_DIM, ENV_STATE_DIM, STATE_DIM

CAMERA = "corner2"
CAMERA_POS = (0.6, 0.295, 0.8)  # DP3's corner2 position (its orientation is Meta-World's)
# Workspace crop in the world frame: the table top (z = 0) removed by the z lower bound; the x / y bounds
# keep the table's inside and drop the low retaining walls around it (at y = 0.22, y = 0.98, x = -0.57),
# which would otherwise take a tenth of the sampled points in every frame without ever moving.
CROP_MIN = (-0.5, 0.25, 0.005)
CROP_MAX = (0.5, 0.95, 0.7)
MAX_EPISODE_STEPS = 200  # DP3's episode length
FPS = 80  # Meta-World's control rate: frame_skip 5 x 2.5 ms
# The ten tasks of the benchmark table (one of each level at least), in DP3's level split.
BENCHMARK_TASKS = (
    "reach", "dial-turn", "lever-pull", "hammer", "peg-insert-side",
    "assembly", "pick-place", "push", "stick-pull", "pick-place-wall",
)  # fmt: skip


@lru_cache(maxsize=1)
def _lerobot_metaworld_config() -> dict:
    """LeRobot's own Meta-World table: task descriptions and DP3's difficulty split (easy .. very_hard)."""
    path = resources.files("lerobot") / "envs" / "metaworld_config.json"
    return json.loads(path.read_text())


def task_names() -> tuple[str, ...]:
    """The 50 Meta-World v3 tasks, without the ``-v3`` suffix."""
    return tuple(sorted(k.removesuffix("-v3") for k in _lerobot_metaworld_config()["TASK_DESCRIPTIONS"]))


def canonical_task(task: str) -> str:
    """``"pick-place-v3"`` / ``"pick_place"`` / ``"pick-place"`` -> ``"pick-place"``; unknown names raise."""
    name = str(task).strip().removesuffix("-v3").replace("_", "-")
    if name not in task_names():
        raise ValueError(f"Unknown Meta-World task '{task}'; expected one of {list(task_names())}")
    return name


def task_level(task: str) -> str:
    """DP3's (and LeRobot's) difficulty of a task: "easy", "medium", "hard" or "very_hard"."""
    name = canonical_task(task) + "-v3"
    for level, tasks in _lerobot_metaworld_config()["DIFFICULTY_TO_TASKS"].items():
        if name in tasks:
            return level
    raise ValueError(f"Meta-World task '{task}' has no difficulty level in LeRobot's table")


def task_description(task: str) -> str:
    return _lerobot_metaworld_config()["TASK_DESCRIPTIONS"][canonical_task(task) + "-v3"]


def _inner_env(task: str, *, max_episode_steps: int):
    from lerobot_curveflow.envs.fetch import _offscreen_gl_by_default

    _offscreen_gl_by_default()
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

    env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{canonical_task(task)}-v3-goal-observable"](seed=0)
    env._freeze_rand_vec = False  # a new layout at every reset ...
    env.seeded_rand_vec = True  # ... drawn from the env's own generator, so env.seed(s) makes it reproducible
    env.max_path_length = int(max_episode_steps)
    return env


def make_expert(task: str):
    """Meta-World's scripted policy of a task: ``expert(obs39) -> action (4,)`` on the raw 39-D observation."""
    from metaworld.policies import ENV_POLICY_MAP

    return ENV_POLICY_MAP[f"{canonical_task(task)}-v3"]().get_action


class MetaWorldPointCloudEnv(DepthCloudEnv):
    """A Meta-World v3 task with DP3's point-cloud observation (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}
    env_name = "curveflow_metaworld"

    def __init__(
        self,
        *,
        task: str = "reach",
        num_points: int = 512,
        image_size: int = 128,
        camera: str = CAMERA,
        camera_pos: tuple[float, float, float] | None = CAMERA_POS,
        crop_min: tuple[float, float, float] = CROP_MIN,
        crop_max: tuple[float, float, float] = CROP_MAX,
        max_episode_steps: int = MAX_EPISODE_STEPS,
        terminate_on_success: bool = True,
        bad_frames: str = "repeat",
        render_mode: str | None = "rgb_array",
        render_rgb: bool = False,
        render_size: int = 128,
        noise_std: float = 0.0,
        drop_fraction: float = 0.0,
        perturb_every: int = 2,
        perturb_phase: int = 1,
    ):
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        self._init_perturbation(  # before the inner env is built, so that a bad value leaks nothing
            noise_std=noise_std,
            drop_fraction=drop_fraction,
            perturb_every=perturb_every,
            perturb_phase=perturb_phase,
        )
        self.task = canonical_task(task)
        self.level = task_level(self.task)
        self.task_description = task_description(self.task)
        self.max_episode_steps = int(max_episode_steps)
        self.terminate_on_success = bool(terminate_on_success)
        self.render_mode = render_mode
        self.render_rgb = bool(render_rgb)
        self.render_size = int(render_size)
        self._mw = _inner_env(self.task, max_episode_steps=self.max_episode_steps)
        import mujoco

        self._mj = mujoco
        self.model, self.data = self._mw.model, self._mw.data
        cam_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam_id < 0:
            raise ValueError(f"Camera '{camera}' not in the Meta-World model")
        if camera_pos is not None:
            self.model.cam_pos[cam_id] = np.asarray(camera_pos, dtype=np.float64)
        mujoco.mj_forward(self.model, self.data)
        self._init_depth_view(
            camera_id=cam_id,
            camera_name=camera,
            image_size=image_size,
            crop_min=crop_min,
            crop_max=crop_max,
            num_points=num_points,
            bad_frames=bad_frames,
        )
        self._rgb_renderer = None
        self._raw_obs: np.ndarray | None = None
        self._step_count = 0
        self._success_steps = 0
        self.observation_space = gym.spaces.Dict(
            {
                "agent_pos": gym.spaces.Box(-np.inf, np.inf, shape=(STATE_DIM,), dtype=np.float64),
                "points": gym.spaces.Box(-np.inf, np.inf, shape=(self.num_points, 3), dtype=np.float32),
                "environment_state": gym.spaces.Box(
                    -np.inf, np.inf, shape=(ENV_STATE_DIM,), dtype=np.float64
                ),
            }
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)

    # ---------- observation ----------
    def agent_pos(self) -> np.ndarray:
        """(9,) end-effector and right / left finger pad positions, world frame (DP3's ``agent_pos``)."""
        mw = self._mw
        return np.concatenate(
            [mw.tcp_center, mw._get_site_pos("rightEndEffector"), mw._get_site_pos("leftEndEffector")]
        ).astype(np.float64)

    def _observe(self, raw: np.ndarray) -> dict[str, np.ndarray]:
        self._raw_obs = np.asarray(raw, dtype=np.float64)
        state = self.agent_pos()
        points = self._perturb(self._points_from_view(fallback_xyz=state[0:3], step_index=self._step_count))
        env_state = np.concatenate([self._raw_obs[4:18], self._raw_obs[-3:]]).astype(np.float64)
        return {"agent_pos": state, "points": points.astype(np.float32), "environment_state": env_state}

    def privileged_obs(self) -> np.ndarray:
        """Meta-World's 39-D observation (object poses, goal), for the scripted experts only."""
        assert self._raw_obs is not None, "reset the env first"
        return self._raw_obs

    def object_positions(self) -> np.ndarray:
        """(K, 3) the simulator's object positions (one or two objects), for tests and plots."""
        return np.array(self._mw._get_pos_objects(), dtype=np.float64).reshape(-1, 3)  # a copy, not a view

    # ---------- gym API ----------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._mw.seed(int(seed))  # the layout generator (seeded_rand_vec) and the action space
        raw, _ = self._mw.reset()
        self._step_count = 0
        self._success_steps = 0
        self._new_episode_view()
        obs = self._observe(raw)
        self._view_after_reset()
        return obs, {"is_success": False, **self._view_info()}

    def step(self, action):
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (ACTION_DIM,) or not np.all(np.isfinite(action)):
            raise ValueError(f"action must be a finite ({ACTION_DIM},) vector, got shape {action.shape}")
        if self._raw_obs is None:
            raise RuntimeError("reset the env before stepping it")
        raw, reward, _, truncated, info = self._mw.step(np.clip(action, -1.0, 1.0).astype(np.float32))
        self._step_count += 1
        obs = self._observe(raw)
        self._count_frame(first_step=self._step_count == 1)
        success = bool(info.get("success", 0.0) > 0.5)
        self._success_steps += int(success)
        terminated = success and self.terminate_on_success
        truncated = bool(truncated) or self._step_count >= self.max_episode_steps
        out = {"is_success": success, "success_steps": self._success_steps, **self._view_info()}
        return obs, float(reward), terminated, truncated and not terminated, out

    def render(self) -> np.ndarray:
        """(H, W, 3) uint8: the last depth frame in colour (near = bright), or the camera's RGB (``render_rgb``)."""
        if self.render_rgb:
            if self._rgb_renderer is None:
                self._rgb_renderer = self._mj.Renderer(self.model, self.render_size, self.render_size)
            self._rgb_renderer.update_scene(self.data, camera=self._cam_id)
            return self._rgb_renderer.render().copy()
        depth = (
            self.last_depth if self.last_depth is not None else np.zeros((self.image_size,) * 2, np.float32)
        )
        return depth_to_rgb(depth, near=0.3, far=2.0)

    def close(self):
        self._log_faults(label=self.task)
        self._close_depth_view()
        if self._rgb_renderer is not None:
            self._rgb_renderer.close()
        self._rgb_renderer = None
        self._mw.close()


def depth_to_rgb(depth: np.ndarray, *, near: float, far: float) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) uint8, a viridis-like ramp from far (dark) to near (bright); holes black."""
    d = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(d) & (d > 0) & (d < far)
    x = np.clip((far - np.where(valid, d, far)) / (far - near), 0.0, 1.0)
    rgb = np.stack([0.27 + 0.72 * x**2, 0.0 + 0.9 * x, 0.33 + 0.3 * np.sin(np.pi * x)], axis=-1)
    return (255 * np.clip(rgb, 0, 1) * valid[..., None]).astype(np.uint8)


def make_metaworld_env(*, max_episode_steps: int = MAX_EPISODE_STEPS, **kwargs) -> gym.Env:
    """MetaWorldPointCloudEnv in a TimeLimit of ``max_episode_steps`` (200 by default: DP3's cut)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    env = MetaWorldPointCloudEnv(max_episode_steps=max_episode_steps, **kwargs)
    return gym.wrappers.TimeLimit(env, max_episode_steps=max_episode_steps)


def zero_action_success(*, task: str, seeds: list[int], max_episode_steps: int = MAX_EPISODE_STEPS) -> float:
    """Fraction of layouts solved while the arm does nothing (the floor a success rate is read against).

    Physics only: no camera is rendered (success does not depend on what the camera sees).
    """
    mw = _inner_env(task, max_episode_steps=max_episode_steps)
    wins = 0
    try:
        for s in seeds:
            mw.seed(int(s))
            mw.reset()
            for _ in range(max_episode_steps):
                _, _, _, trunc, info = mw.step(np.zeros(ACTION_DIM, dtype=np.float32))
                if info["success"] > 0.5:
                    wins += 1
                    break
                if trunc:
                    break
    finally:
        mw.close()
    return wins / max(len(seeds), 1)


def env_info(env: MetaWorldPointCloudEnv) -> dict[str, Any]:
    """What a dataset records about the env: camera, crop, episode length (``meta/curveflow_pointcloud.json``)."""
    return {
        "benchmark": "metaworld",
        "task": env.task,
        "level": env.level,
        "camera": env.camera,
        "camera_pos": [float(x) for x in env.model.cam_pos[env._cam_id]],
        "image_size": env.image_size,
        "max_episode_steps": env.max_episode_steps,
        "metaworld_version": _metaworld_version(),
    }


def _metaworld_version() -> str:
    from importlib.metadata import version

    return version("metaworld")
