"""Fetch Push / PickAndPlace / Reach with point-cloud observations from an external depth camera.

Observation (gym Dict): `agent_pos` (8,) = [gripper position (3, world), goal position (3, world),
finger joints (2)] and `points` (N, 3) float32 in the world frame (= the Fetch base frame used here).
The goal is a MuJoCo site, invisible to depth; it is given as a `position` slice of the state so that it
rotates and translates with the scene under the policy's SE(3) canonicalisation (a marker in the cloud
would be lost to FPS/crop and confound object and goal). The object's pose is NOT in the state: the
policy must see the object through the points; `environment_state` (6,) = [object position (3, world),
object Euler angles (3)] is the simulator's privileged object pose (LeRobot maps it to
`observation.environment_state`), for state-based reference policies only (absent in Reach, which has
no object; CurveFlow ignores it). Action (4,): world-frame delta xyz (x 0.05 m per unit)
and the gripper command (positive opens; ignored by Push and Reach). Names, sizes and layouts of these:
``envs/fetch_schema.py``.

Variants: `sector` ("all" | "train" | "test") places object and goal in disjoint half-planes of directions
about the table centre; `camera_orbit_deg` orbits the depth camera about the vertical axis through the
table centre (clouds stay in the world frame, occlusion changes); `noise_std` / `drop_fraction` perturb
one frame out of every `perturb_every` (with a window of 2 frames and perturb_every=2, every window the
policy sees after the first holds exactly one perturbed frame, as in the paper's Table III); `blackout` makes the camera
see nothing (depth all 0) on those frames, a fault test for the bad-frame handling below.

Bad frames never end an episode (``bad_frames="repeat"``, the default; the collector uses "error"): the
shared rules of ``envs/depth_view.py``, with the gripper position as the first frame's fallback point.
Success stays the simulator's: the block is where it is whatever the camera saw, so such an episode
succeeds or fails on the physics (``info['empty_view_frames']`` tells how often the policy acted on a
repeated view).
"""

from __future__ import annotations

import logging
import math
import os
from typing import Any

import gymnasium as gym
import numpy as np

from lerobot_curveflow.envs.depth_view import BAD_FRAMES, DepthCloudEnv
from lerobot_curveflow.envs.fetch_schema import ACTION_DIM, ENV_STATE_DIM, STATE_DIM

logger = logging.getLogger(__name__)

TASKS = {"push": "FetchPush-v4", "pick_and_place": "FetchPickAndPlace-v4", "reach": "FetchReach-v4"}
TASK_STRINGS = {
    "push": "Push the block to the goal.",
    "pick_and_place": "Pick up the block and place it at the goal.",
    "reach": "Move the gripper to the goal.",
}
# Workspace crop in the world frame (table top at z = 0.40 removed by the z lower bound).
CROP_MIN = (1.0, 0.35, 0.405)
CROP_MAX = (1.65, 1.15, 1.0)
SECTORS = {"all": (0.0, 360.0), "train": (0.0, 180.0), "test": (180.0, 360.0)}
MAX_EPISODE_STEPS = 50
__all__ = ["BAD_FRAMES", "FetchPointCloudEnv", "make_fetch_env"]


def _offscreen_gl_by_default() -> None:
    """Without a display, MuJoCo's default GL (GLFW) cannot render and the process aborts on the first depth
    frame: pick EGL (offscreen) unless the user chose a backend. Must run before MuJoCo is imported."""
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")
        if os.environ["MUJOCO_GL"] == "egl":
            os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def _drop_adroit_notice() -> None:
    """gymnasium-robotics 1.4.2 prints a notice about its Adroit hand tasks' rewards on import (through
    ``farama_notifications``); this package uses only its Fetch tasks, so that one notice is dropped."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        from farama_notifications import notifications

        notifications.get("gymnasium_robotics", {}).pop(version("gymnasium-robotics"), None)
    except (ImportError, PackageNotFoundError):
        return


def _inner_env(task: str):
    _offscreen_gl_by_default()
    _drop_adroit_notice()
    import gymnasium_robotics  # registers the Fetch ids

    gym.register_envs(gymnasium_robotics)
    if task not in TASKS:
        raise ValueError(f"Unknown Fetch task '{task}'; expected one of {sorted(TASKS)}")
    return gym.make(TASKS[task], disable_env_checker=True).unwrapped


class FetchPointCloudEnv(DepthCloudEnv):
    """A Fetch task observed through a depth camera as a fixed-size point cloud (see module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}
    env_name = "curveflow_fetch"

    def __init__(
        self,
        *,
        task: str = "push",
        num_points: int = 512,
        image_size: int = 128,
        camera: str = "external_camera_0",
        camera_orbit_deg: float = 0.0,
        sector: str = "all",
        noise_std: float = 0.0,
        drop_fraction: float = 0.0,
        blackout: bool = False,
        bad_frames: str = "repeat",
        perturb_every: int = 2,
        perturb_phase: int = 1,
        render_mode: str | None = "rgb_array",
        render_size: int = 256,
    ):
        if sector not in SECTORS:
            raise ValueError(f"sector must be one of {sorted(SECTORS)}, got '{sector}'")
        if bad_frames not in BAD_FRAMES:  # before the inner env is built, so that nothing leaks
            raise ValueError(f"bad_frames must be one of {BAD_FRAMES}, got '{bad_frames}'")
        self._init_perturbation(
            noise_std=noise_std,
            drop_fraction=drop_fraction,
            perturb_every=perturb_every,
            perturb_phase=perturb_phase,
        )
        self.task = task
        self.camera_orbit_deg = float(camera_orbit_deg)
        self.sector = sector
        self.blackout = bool(blackout)
        self.render_mode = render_mode
        self.render_size = render_size
        self.task_description = TASK_STRINGS[task] if task in TASKS else ""

        self._env = _inner_env(task)
        import mujoco

        self._mj = mujoco
        self.model, self.data = self._env.model, self._env.data
        # Fetch's mocap body carries crosshair boxes (2 m long, contype 0), a viewer aid that would show in
        # the depth image (and the clouds) as lines through the commanded position. Geom group 5 is not
        # drawn by MuJoCo's default render options, so they leave every render of this env.
        mocap_bodies = np.flatnonzero(self.model.body_mocapid >= 0)
        self.model.geom_group[np.isin(self.model.geom_bodyid, mocap_bodies)] = 5
        cam_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam_id < 0:
            raise ValueError(f"Camera '{camera}' not in the Fetch model")
        self._cam_id = cam_id
        self.table_centre = np.array(self._env.initial_gripper_xpos[:2], dtype=np.float64)
        self._orbit_camera()
        self._init_depth_view(
            camera_id=cam_id,
            camera_name=camera,
            image_size=image_size,
            crop_min=CROP_MIN,
            crop_max=CROP_MAX,
            num_points=num_points,
            bad_frames=bad_frames,
        )
        self._rgb_renderer = None
        self._step_count = 0
        self._last_raw: dict[str, Any] = {}

        spaces = {
            "agent_pos": gym.spaces.Box(-np.inf, np.inf, shape=(STATE_DIM,), dtype=np.float64),
            "points": gym.spaces.Box(-np.inf, np.inf, shape=(num_points, 3), dtype=np.float32),
        }
        if self.has_object:
            spaces["environment_state"] = gym.spaces.Box(
                -np.inf, np.inf, shape=(ENV_STATE_DIM,), dtype=np.float64
            )
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)

    @property
    def has_object(self) -> bool:
        """Whether the task has a block (Push, PickAndPlace) and so an `environment_state`."""
        return bool(self._env.has_object)

    # ---------- camera ----------
    def _orbit_camera(self) -> None:
        """Rotate the camera about the world z axis through the table centre by camera_orbit_deg."""
        mj = self._mj
        mj.mj_forward(self.model, self.data)
        if self.camera_orbit_deg == 0.0:
            return
        a = math.radians(self.camera_orbit_deg)
        Rz = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
        c = np.array([*self.table_centre, 0.0])
        p_w = self.data.cam_xpos[self._cam_id].copy()
        R_w = self.data.cam_xmat[self._cam_id].reshape(3, 3).copy()
        p_new, R_new = c + Rz @ (p_w - c), Rz @ R_w
        body = self.model.cam_bodyid[self._cam_id]
        R_b = self.data.xmat[body].reshape(3, 3)
        p_b = self.data.xpos[body]
        self.model.cam_pos[self._cam_id] = R_b.T @ (p_new - p_b)
        q = np.zeros(4)
        mj.mju_mat2Quat(q, (R_b.T @ R_new).flatten())
        self.model.cam_quat[self._cam_id] = q
        mj.mj_forward(self.model, self.data)

    def render(self) -> np.ndarray:
        """RGB (render_size, render_size, 3) uint8 from the same external camera."""
        if self._rgb_renderer is None:
            self._rgb_renderer = self._mj.Renderer(self.model, self.render_size, self.render_size)
        self._rgb_renderer.update_scene(self.data, camera=self._cam_id)
        return self._rgb_renderer.render().copy()

    # ---------- placement ----------
    def _apply_sector(self) -> None:
        """Map object and goal angles about the table centre into the chosen sector (radius kept)."""
        lo, hi = SECTORS[self.sector]
        if (lo, hi) == (0.0, 360.0):
            return

        def remap(xy: np.ndarray) -> np.ndarray:
            rel = xy - self.table_centre
            r, ang = np.hypot(*rel), math.degrees(math.atan2(rel[1], rel[0])) % 360.0
            new = math.radians(lo + ang / 360.0 * (hi - lo))
            return self.table_centre + r * np.array([math.cos(new), math.sin(new)])

        env = self._env
        if env.has_object:
            qpos = env._utils.get_joint_qpos(self.model, self.data, "object0:joint").copy()
            qpos[:2] = remap(qpos[:2])
            env._utils.set_joint_qpos(self.model, self.data, "object0:joint", qpos)
        env.goal = env.goal.copy()
        env.goal[:2] = remap(env.goal[:2])
        self._mj.mj_forward(self.model, self.data)

    # ---------- gym API ----------
    def _blackout_now(self) -> bool:
        return self.blackout and self._perturbed_frame()

    def _observe(self) -> dict[str, np.ndarray]:
        raw = self._env._get_obs()
        self._last_raw = raw
        o = raw["observation"]
        fingers = o[9:11] if self._env.has_object else o[3:5]  # Reach's vector has no object block
        state = np.concatenate([o[0:3], raw["desired_goal"], fingers]).astype(np.float64)
        points = self._perturb(self._points_from_view(fallback_xyz=state[0:3], step_index=self._step_count))
        out = {"agent_pos": state, "points": points.astype(np.float32)}
        if self.has_object:
            out["environment_state"] = np.concatenate([o[3:6], o[11:14]]).astype(np.float64)
        return out

    def privileged_obs(self) -> dict[str, np.ndarray]:
        """The underlying Fetch observation dict (object pose etc.), for scripted experts only."""
        return self._last_raw

    def _info(self, success: bool) -> dict[str, Any]:
        return {"is_success": success, **self._view_info()}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._env.reset(seed=seed)
        self._apply_sector()
        self._step_count = 0
        self._new_episode_view()
        obs = self._observe()
        self._view_after_reset()
        return obs, self._info(False)

    def step(self, action):
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (ACTION_DIM,) or not np.all(np.isfinite(action)):
            raise ValueError(f"action must be a finite ({ACTION_DIM},) vector, got shape {action.shape}")
        _, reward, _, _, info = self._env.step(np.clip(action, -1.0, 1.0))
        self._step_count += 1
        obs = self._observe()
        self._count_frame(first_step=self._step_count == 1)
        success = bool(info.get("is_success", 0.0) > 0.5)
        return obs, float(reward), False, False, self._info(success)

    def close(self):
        self._log_faults(label=self.task)
        self._close_depth_view()
        if self._rgb_renderer is not None:
            self._rgb_renderer.close()
        self._rgb_renderer = None
        self._env.close()


def make_fetch_env(*, max_episode_steps: int = MAX_EPISODE_STEPS, **kwargs) -> gym.Env:
    """FetchPointCloudEnv wrapped in a TimeLimit (default 50 steps, the Fetch tasks' length)."""
    return gym.wrappers.TimeLimit(FetchPointCloudEnv(**kwargs), max_episode_steps=max_episode_steps)
