"""Depth -> point cloud: back-projection, crop, FPS, padding and the LeRobot processor step."""

from .depth import (
    CameraSpec,
    backproject,
    backproject_valid,
    crop_mask,
    mask_outside_workspace,
    mujoco_camera_to_base,
    mujoco_intrinsics,
)
from .sampling import EmptyPointCloudError, fps_numpy, fps_torch, sample_fixed, sample_fixed_ragged

__all__ = [
    "CameraSpec",
    "EmptyPointCloudError",
    "backproject",
    "backproject_valid",
    "crop_mask",
    "fps_numpy",
    "fps_torch",
    "mask_outside_workspace",
    "mujoco_camera_to_base",
    "mujoco_intrinsics",
    "sample_fixed",
    "sample_fixed_ragged",
]
