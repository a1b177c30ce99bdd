"""What the point-cloud envs share: one MuJoCo depth camera turned into a fixed-size cloud, bad frames kept.

``DepthCloudEnv`` is the base of the Fetch (``envs/fetch.py``) and Meta-World (``envs/metaworld.py``) envs.
A subclass sets ``model``, ``data`` and ``_mj`` (the mujoco module) and calls ``_init_depth_view`` with its
camera and workspace crop; it gets the camera's spec (intrinsics and the OpenCV-convention extrinsic),
depth rendering and the frame -> cloud path, through the same ``DepthToPointsStep`` that the policy's
preprocessor runs on depth datasets.

Bad frames never end an episode (``bad_frames="repeat"``, the default; collectors use "error", which raises
naming the camera key). A frame with no point inside the crop box (a covered camera, everything outside the
box, or a failed render: one retry with a new renderer first) repeats the episode's last valid cloud, or,
on the first frame, a cloud of N copies of a fallback point the subclass gives (the gripper); NaN/inf depth
pixels count as holes. ``_view_info()`` gives ``empty_view`` (this frame) and ``empty_view_frames`` (this
episode so far) for ``info``; ``frame_faults`` counts over the env's life and ``close()`` logs them.

Perturbed frames (the paper's Table III; ``_init_perturbation``): one frame out of every ``perturb_every``
(the step index modulo ``perturb_every`` equal to ``perturb_phase``) gets Gaussian noise of ``noise_std``
metres on every point and/or loses ``drop_fraction`` of its points, refilled by repeating kept ones (the
cloud keeps its size N). With a window of 2 frames and ``perturb_every=2``, every window the policy sees
after the first holds exactly one perturbed frame (LeRobot pads the first with copies of the reset frame,
step 0: perturbed at phase 0, clean at phase 1). A repeated frame (bad frame) is perturbed like any other;
the clean cloud is what is kept.
"""

from __future__ import annotations

import logging
from typing import Any

import gymnasium as gym
import numpy as np

from lerobot_curveflow.pointcloud.depth import CameraSpec, mujoco_camera_to_base, mujoco_intrinsics
from lerobot_curveflow.pointcloud.processor import DepthToPointsStep
from lerobot_curveflow.pointcloud.sampling import EmptyPointCloudError

logger = logging.getLogger(__name__)

BAD_FRAMES = ("repeat", "error")  # evaluation survives bad frames; collection refuses them


class DepthCloudEnv(gym.Env):
    """A gym env observed through one MuJoCo depth camera as a (N, 3) cloud (see the module docstring)."""

    env_name = "depth_cloud"  # the name used in log lines
    _mj: Any
    model: Any
    data: Any

    def _init_depth_view(
        self,
        *,
        camera_id: int,
        camera_name: str,
        image_size: int,
        crop_min: tuple[float, float, float],
        crop_max: tuple[float, float, float],
        num_points: int,
        bad_frames: str,
        min_depth: float = 0.05,
        max_depth: float = 5.0,
    ) -> None:
        if bad_frames not in BAD_FRAMES:
            raise ValueError(f"bad_frames must be one of {BAD_FRAMES}, got '{bad_frames}'")
        self.bad_frames = bad_frames
        self.camera = camera_name
        self.image_size = int(image_size)
        self.num_points = int(num_points)
        self._cam_id = int(camera_id)
        self._min_depth, self._max_depth = float(min_depth), float(max_depth)
        self._depth_renderer = None
        self.last_depth: np.ndarray | None = None
        self._last_cloud: np.ndarray | None = None
        self._empty_streak = 0
        self._episode_empty = 0
        self._reset_empty = False
        self._frames = 0
        self._episodes = 0
        self._frame_faults = {"empty_view": 0, "render_retries": 0, "render_failed": 0, "nonfinite_pixels": 0}
        self._faults_logged = False
        self._points_step = DepthToPointsStep(
            cameras=[self.camera_spec(depth_scale=1.0).to_dict()],
            crop_min=list(crop_min),
            crop_max=list(crop_max),
            num_points=self.num_points,
        )

    # ---------- perturbed frames ----------
    def _init_perturbation(
        self, *, noise_std: float, drop_fraction: float, perturb_every: int, perturb_phase: int
    ) -> None:
        """Set the perturbation (module docstring); the subclass keeps ``_step_count``, the index of the
        step whose frame is observed (0 at reset)."""
        if not 0.0 <= drop_fraction < 1.0 or not noise_std >= 0.0:
            raise ValueError(
                f"drop_fraction must be in [0, 1) and noise_std >= 0, got {drop_fraction} and {noise_std}"
            )
        if int(perturb_every) < 1:
            raise ValueError(f"perturb_every must be >= 1, got {perturb_every}")
        self._step_count = 0
        self.noise_std = float(noise_std)
        self.drop_fraction = float(drop_fraction)
        self.perturb_every = int(perturb_every)
        self.perturb_phase = int(perturb_phase)

    def _perturbed_frame(self) -> bool:
        """Whether this step's frame is one of the perturbed ones (module docstring)."""
        return self._step_count % self.perturb_every == self.perturb_phase % self.perturb_every

    def _perturb(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) -> (N, 3): noise and/or dropped points on a perturbed frame, else the points unchanged."""
        if (self.noise_std == 0.0 and self.drop_fraction == 0.0) or not self._perturbed_frame():
            return points
        rng = self.np_random
        if self.drop_fraction > 0.0:
            keep = rng.permutation(len(points))[: max(1, round(len(points) * (1.0 - self.drop_fraction)))]
            points = points[np.sort(keep)][np.arange(len(points)) % len(keep)]
        if self.noise_std > 0.0:
            points = points + rng.normal(0.0, self.noise_std, size=points.shape)
        return points

    # ---------- camera ----------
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
            min_depth=self._min_depth,
            max_depth=self._max_depth,
        )

    def render_depth(self) -> np.ndarray:
        """Planar depth (H, W) float32 in metres from the depth camera."""
        if self._depth_renderer is None:
            self._depth_renderer = self._mj.Renderer(self.model, self.image_size, self.image_size)
            self._depth_renderer.enable_depth_rendering()
        self._depth_renderer.update_scene(self.data, camera=self._cam_id)
        return np.asarray(self._depth_renderer.render(), dtype=np.float32)

    def _blackout_now(self) -> bool:
        """Whether the camera sees nothing on this frame (a fault-test variant; Fetch's ``blackout``)."""
        return False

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
                    "%s: depth render failed (%s: %s)%s",
                    self.env_name,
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

    # ---------- frame -> cloud ----------
    def _new_episode_view(self) -> None:
        """Forget the last episode's cloud and empty-view streak (call in reset, before observing)."""
        self._last_cloud = None
        self._empty_streak = 0
        self._episode_empty = 0

    def _points_from_view(self, *, fallback_xyz: np.ndarray, step_index: int) -> np.ndarray:
        """The frame's cloud (N, 3) float32; never raises on a bad frame in "repeat" mode (module docstring)."""
        depth = self._render_depth_or_none()
        if depth is not None and self._blackout_now():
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
                "%s: no point inside the crop box at step %d of the episode (%s); the observation repeats the "
                "%s until the view returns (counted in info['empty_view_frames'])",
                self.env_name,
                step_index,
                "render failed" if depth is None else "nothing in view",
                "last valid cloud" if self._last_cloud is not None else "gripper position",
            )
        self._empty_streak += 1
        if self._last_cloud is not None:
            return self._last_cloud
        fallback = np.asarray(fallback_xyz, dtype=np.float32).reshape(1, 3)
        return np.repeat(fallback, self.num_points, axis=0)

    # ---------- counting ----------
    def _view_after_reset(self) -> None:
        """Call at the end of reset: remembers whether the reset frame had no view."""
        self._reset_empty = self._empty_streak > 0

    def _count_frame(self, *, first_step: bool) -> None:
        """Call after each step's observation (``first_step``: the episode's first step)."""
        if first_step:  # the episode's first step: its reset frame counts now
            self._episodes += 1
            self._frames += 1
            self._frame_faults["empty_view"] += int(self._reset_empty)
        self._frames += 1
        self._frame_faults["empty_view"] += int(self._empty_streak > 0)

    def _view_info(self) -> dict[str, Any]:
        return {"empty_view": self._empty_streak > 0, "empty_view_frames": self._episode_empty}

    @property
    def frame_faults(self) -> dict[str, int]:
        """Counts over this env's life: frames, empty views, failed renders, NaN/inf depth pixels.

        Frames and episodes count episodes that took at least one step (a vector env's automatic reset
        after the last step is not an episode); renders and pixels count every observation.
        """
        return {"frames": self._frames, "episodes": self._episodes, **self._frame_faults}

    def _log_faults(self, *, label: str) -> None:
        faults = self.frame_faults
        if not faults["frames"] or self._faults_logged:
            return
        self._faults_logged = True
        bad = any(faults[k] for k in self._frame_faults)
        logger.log(
            logging.WARNING if bad else logging.INFO,
            "%s (%s): %d of %d frames in %d episode(s) had no point inside the crop box (observation = last "
            "valid cloud); %d depth render(s) retried, %d failed; %d NaN/inf depth pixel(s)",
            self.env_name,
            label,
            faults["empty_view"],
            faults["frames"],
            faults["episodes"],
            faults["render_retries"],
            faults["render_failed"],
            faults["nonfinite_pixels"],
        )

    def _close_depth_view(self) -> None:
        if self._depth_renderer is not None:
            self._depth_renderer.close()
        self._depth_renderer = None
