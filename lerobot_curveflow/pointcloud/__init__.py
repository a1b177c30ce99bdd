"""Depth -> point cloud: back-projection, crop, FPS, padding and the LeRobot processor step."""

from .depth import (
    CameraSpec,
    backproject,
    crop_mask,
    mask_outside_workspace,
    mujoco_camera_to_base,
    mujoco_intrinsics,
)
from .sampling import fps_numpy, fps_torch, sample_fixed

__all__ = [
    "CameraSpec",
    "backproject",
    "crop_mask",
    "fps_numpy",
    "mask_outside_workspace",
    "fps_torch",
    "mujoco_camera_to_base",
    "mujoco_intrinsics",
    "sample_fixed",
]
