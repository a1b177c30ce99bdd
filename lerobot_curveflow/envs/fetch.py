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
policy sees holds exactly one perturbed frame, as in the paper's Table III); `blackout` makes the camera
see nothing (depth all 0) on those frames, a fault test for the bad-frame handling below.

Bad frames never end an episode (``bad_frames="repeat"``, the default; the collector uses "error",
which raises naming the camera key). A frame with no point inside the crop box (the block pushed off the
table and the gripper out of the box, or a failed render: one retry with a new renderer first) repeats
the episode's last valid cloud, or, on the first frame, a cloud of N copies of the gripper position;
NaN/inf depth pixels count as holes. `info` carries `empty_view` (this frame) and `empty_view_frames`
(this episode so far); `frame_faults` counts over the env's life and `close()` logs them. Success stays
the simulator's: the block is where it is whatever the camera saw, so such an episode succeeds or fails
on the physics (the counts tell how often the policy acted on a repeated view).
"""

from __future__ import annotations

import logging
import math
import os
from typing import Any

import gymnasium as gym
import numpy as np

from lerobot_curveflow.envs.fetch_schema import ACTION_DIM, ENV_STATE_DIM, STATE_DIM
from lerobot_curveflow.pointcloud.depth import CameraSpec, mujoco_camera_to_base, mujoco_intrinsics
from lerobot_curveflow.pointcloud.processor import DepthToPointsStep
from lerobot_curveflow.pointcloud.sampling import EmptyPointCloudError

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
BAD_FRAMES = ("repeat", "error")  # evaluation survives bad frames; collection refuses them


def _offscreen_gl_by_default() -> None:
    """Without a display, MuJoCo's default GL (GLFW) cannot render and the process aborts on the first depth
    frame: pick EGL (offscreen) unless the user chose a backend. Must run before MuJoCo is imported."""
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")
        if os.environ["MUJOCO_GL"] == "egl":
            os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def _inner_env(task: str):
    _offscreen_gl_by_default()
    import gymnasium_robotics  # registers the Fetch ids

    gym.register_envs(gymnasium_robotics)
    if task not in TASKS:
        raise ValueError(f"Unknown Fetch task '{task}'; expected one of {sorted(TASKS)}")
    return gym.make(TASKS[task], disable_env_checker=True).unwrapped


class FetchPointCloudEnv(gym.Env):
    """A Fetch task observed through a depth camera as a fixed-size point cloud (see module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}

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
        if bad_frames not in BAD_FRAMES:
            raise ValueError(f"bad_frames must be one of {BAD_FRAMES}, got '{bad_frames}'")
        self.bad_frames = bad_frames
        if not 0.0 <= drop_fraction < 1.0 or noise_std < 0:
            raise ValueError("drop_fraction must be in [0, 1) and noise_std >= 0")
        self.task = task
        self.num_points = num_points
        self.image_size = image_size
        self.camera = camera
        self.camera_orbit_deg = float(camera_orbit_deg)
        self.sector = sector
        self.noise_std = float(noise_std)
        self.drop_fraction = float(drop_fraction)
        self.blackout = bool(blackout)
        self.perturb_every = max(int(perturb_every), 1)
        self.perturb_phase = int(perturb_phase)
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
        self._cam_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if self._cam_id < 0:
            raise ValueError(f"Camera '{camera}' not in the Fetch model")
        self.table_centre = np.array(self._env.initial_gripper_xpos[:2], dtype=np.float64)
        self._orbit_camera()
        self._depth_renderer = None
        self._rgb_renderer = None
        self._step_count = 0
        self._last_raw: dict[str, Any] = {}
        self.last_depth: np.ndarray | None = None
        self._last_cloud: np.ndarray | None = None
        self._empty_streak = 0
        self._episode_empty = 0
        self._reset_empty = False
        self._frames = 0
        self._episodes = 0
        self._frame_faults = {"empty_view": 0, "render_retries": 0, "render_failed": 0, "nonfinite_pixels": 0}
        self._faults_logged = False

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
        self._points_step = DepthToPointsStep(
            cameras=[self.camera_spec(depth_scale=1.0).to_dict()],
            crop_min=list(CROP_MIN),
            crop_max=list(CROP_MAX),
            num_points=num_points,
        )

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

    def camera_spec(self, *, depth_scale: float = 1.0, key: str | None = None) -> CameraSpec:
        """Intrinsics + OpenCV-convention camera-to-world extrinsic of the depth camera at image_size."""
        fx, fy, cx, cy = mujoco_intrinsics(
            fovy_deg=float(self.model.cam_fovy[self._cam_id]), height=self.image_size, width=self.image_size
        )
        T = mujoco_camera_to_base(
            cam_xpos=self.data.cam_xpos[self._cam_id], cam_xmat=self.data.cam_xmat[self._cam_id]
        )
        return CameraSpec(
            key=key or f"observation.images.{self.camera}_depth",
            height=self.image_size,
            width=self.image_size,
            fx=fx,
            fy=fy,
            cx=cx,
            cy=cy,
            extrinsic=T.tolist(),
            depth_scale=depth_scale,
            min_depth=0.05,
            max_depth=5.0,
        )

    def render_depth(self) -> np.ndarray:
        """Planar depth (H, W) float32 in metres from the depth camera."""
        if self._depth_renderer is None:
            self._depth_renderer = self._mj.Renderer(self.model, self.image_size, self.image_size)
            self._depth_renderer.enable_depth_rendering()
        self._depth_renderer.update_scene(self.data, camera=self._cam_id)
        return np.asarray(self._depth_renderer.render(), dtype=np.float32)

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
    def _render_depth_or_none(self) -> np.ndarray | None:
        """The depth image; after a renderer error, one retry with a new renderer, then None (logged)."""
        if self.bad_frames == "error":
            return self.render_depth()
        for attempt in (0, 1):
            try:
                return self.render_depth()
            except Exception as e:  # a renderer hiccup (e.g. a lost EGL context) must not end the run
                self._frame_faults["render_retries" if attempt == 0 else "render_failed"] += 1
                logger.warning(
                    "curveflow_fetch: depth render failed (%s: %s)%s",
                    type(e).__name__,
                    e,
                    "; retrying with a new renderer" if attempt == 0 else "; this frame has no view",
                )
                if self._depth_renderer is not None:
                    try:
                        self._depth_renderer.close()
                    except Exception:  # already broken
                        pass
                self._depth_renderer = None
        return None

    def _points_from_view(self, state: np.ndarray) -> np.ndarray:
        """The frame's cloud (N, 3); never raises on a bad frame (see "Bad frames" in the module docstring)."""
        depth = self._render_depth_or_none()
        if depth is not None and self.blackout and self._perturbed_frame():
            depth = np.zeros_like(depth)
        self.last_depth = depth
        key = self._points_step.camera_keys[0]
        if self.bad_frames == "error":  # collection: the step raises, naming the camera key
            return self._points_step.points_from_depth({key: depth[None, None]})[0].numpy()
        cloud = None
        if depth is not None:
            nonfinite = int(np.size(depth) - np.count_nonzero(np.isfinite(depth)))
            if nonfinite:
                self._frame_faults["nonfinite_pixels"] += nonfinite
                depth = np.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0)  # holes
                self.last_depth = depth
            try:
                cloud = self._points_step.points_from_depth({key: depth[None, None]})[0].numpy()
            except EmptyPointCloudError:
                pass
        if cloud is not None:
            self._last_cloud = cloud
            self._empty_streak = 0
            return cloud
        self._episode_empty += 1
        if self._episode_empty == 1:  # once per episode; close() logs the totals
            logger.warning(
                "curveflow_fetch: no point inside the crop box at step %d of the episode (%s); the observation "
                "repeats the %s until the view returns (counted in info['empty_view_frames'])",
                self._step_count,
                "render failed" if depth is None else "nothing in view",
                "last valid cloud" if self._last_cloud is not None else "gripper position",
            )
        self._empty_streak += 1
        if self._last_cloud is not None:
            return self._last_cloud
        return np.repeat(state[None, 0:3], self.num_points, axis=0).astype(np.float32)

    def _observe(self) -> dict[str, np.ndarray]:
        raw = self._env._get_obs()
        self._last_raw = raw
        o = raw["observation"]
        fingers = o[9:11] if self._env.has_object else o[3:5]  # Reach's vector has no object block
        state = np.concatenate([o[0:3], raw["desired_goal"], fingers]).astype(np.float64)
        points = self._perturb(self._points_from_view(state))
        out = {"agent_pos": state, "points": points.astype(np.float32)}
        if self.has_object:
            out["environment_state"] = np.concatenate([o[3:6], o[11:14]]).astype(np.float64)
        return out

    def _perturbed_frame(self) -> bool:
        return self._step_count % self.perturb_every == self.perturb_phase % self.perturb_every

    def _perturb(self, points: np.ndarray) -> np.ndarray:
        if (self.noise_std == 0.0 and self.drop_fraction == 0.0) or not self._perturbed_frame():
            return points
        rng = self.np_random
        if self.drop_fraction > 0.0:
            keep = rng.permutation(len(points))[: max(1, round(len(points) * (1.0 - self.drop_fraction)))]
            points = points[np.sort(keep)][np.arange(len(points)) % len(keep)]
        if self.noise_std > 0.0:
            points = points + rng.normal(0.0, self.noise_std, size=points.shape)
        return points

    def privileged_obs(self) -> dict[str, np.ndarray]:
        """The underlying Fetch observation dict (object pose etc.), for scripted experts only."""
        return self._last_raw

    def _info(self, success: bool) -> dict[str, Any]:
        return {
            "is_success": success,
            "empty_view": self._empty_streak > 0,
            "empty_view_frames": self._episode_empty,
        }

    @property
    def frame_faults(self) -> dict[str, int]:
        """Counts over this env's life: frames, empty views, failed renders, NaN/inf depth pixels.

        Frames and episodes count episodes that took at least one step (a vector env's automatic reset
        after the last step is not an episode); renders and pixels count every observation.
        """
        return {"frames": self._frames, "episodes": self._episodes, **self._frame_faults}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._env.reset(seed=seed)
        self._apply_sector()
        self._step_count = 0
        self._last_cloud = None
        self._empty_streak = 0
        self._episode_empty = 0
        obs = self._observe()
        self._reset_empty = self._empty_streak > 0
        return obs, self._info(False)

    def step(self, action):
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (ACTION_DIM,) or not np.all(np.isfinite(action)):
            raise ValueError(f"action must be a finite ({ACTION_DIM},) vector, got shape {action.shape}")
        _, reward, _, _, info = self._env.step(np.clip(action, -1.0, 1.0))
        self._step_count += 1
        if self._step_count == 1:  # the episode's first step: its reset frame counts now
            self._episodes += 1
            self._frames += 1
            self._frame_faults["empty_view"] += int(self._reset_empty)
        obs = self._observe()
        self._frames += 1
        self._frame_faults["empty_view"] += int(self._empty_streak > 0)
        success = bool(info.get("is_success", 0.0) > 0.5)
        return obs, float(reward), False, False, self._info(success)

    def close(self):
        faults = self.frame_faults
        if faults["frames"] and not self._faults_logged:
            self._faults_logged = True
            bad = any(faults[k] for k in self._frame_faults)
            logger.log(
                logging.WARNING if bad else logging.INFO,
                "curveflow_fetch (%s): %d of %d frames in %d episode(s) had no point inside the crop box "
                "(observation = last valid cloud); %d depth render(s) retried, %d failed; %d NaN/inf depth "
                "pixel(s)",
                self.task,
                faults["empty_view"],
                faults["frames"],
                faults["episodes"],
                faults["render_retries"],
                faults["render_failed"],
                faults["nonfinite_pixels"],
            )
        for r in (self._depth_renderer, self._rgb_renderer):
            if r is not None:
                r.close()
        self._depth_renderer = self._rgb_renderer = None
        self._env.close()


def make_fetch_env(*, max_episode_steps: int = MAX_EPISODE_STEPS, **kwargs) -> gym.Env:
    """FetchPointCloudEnv wrapped in a TimeLimit (default 50 steps, the Fetch tasks' length)."""
    return gym.wrappers.TimeLimit(FetchPointCloudEnv(**kwargs), max_episode_steps=max_episode_steps)
