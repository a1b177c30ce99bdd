"""Depth image -> point cloud in the robot base frame (pinhole back-projection), crop and plane removal.

Camera convention (OpenCV, also what RealSense intrinsics use): x right, y down, z forward (along the
optical axis); pixel (u, v) = (column, row) has its centre at integer coordinates, so a camera whose
principal point is the image centre has cx = (W - 1) / 2, cy = (H - 1) / 2. A point at planar depth d
back-projects to p_cam = ((u - cx) d / fx, (v - cy) d / fy, d), then p_base = R p_cam + t with the 4x4
camera-to-base extrinsic T = [[R, t], [0, 1]].

MuJoCo cameras look along -z with y up; `mujoco_camera_to_base` converts a MuJoCo camera pose to the
OpenCV-convention extrinsic used here (flip of the y and z axes).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from lerobot_curveflow.validation import check_finite

_OPENCV_FROM_MUJOCO = np.diag([1.0, -1.0, -1.0])
NONFINITE_MODES = ("error", "invalid")


@dataclass
class CameraSpec:
    """One depth camera: the batch key of its depth image, intrinsics, extrinsic and depth units.

    `extrinsic` is the 4x4 camera(OpenCV)-to-base transform as nested lists (row-major).
    `depth_scale` is metres per stored depth unit (1.0 for metres, 0.001 for millimetres).
    Pixels with depth <= `min_depth` or >= `max_depth` (metres) are invalid (sensor holes, far plane).
    """

    key: str
    height: int
    width: int
    fx: float
    fy: float
    cx: float
    cy: float
    extrinsic: list[list[float]] = field(default_factory=lambda: np.eye(4).tolist())
    depth_scale: float = 1.0
    min_depth: float = 1e-3
    max_depth: float = 10.0

    def __post_init__(self):
        ext = np.asarray(self.extrinsic, dtype=np.float64)
        if ext.shape == (16,):
            ext = ext.reshape(4, 4)
        if ext.shape != (4, 4) or not np.all(np.isfinite(ext)):
            raise ValueError(
                f"Camera '{self.key}': extrinsic must be a finite 4x4 matrix, got shape {ext.shape}"
            )
        rot = ext[:3, :3]
        if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-5) or np.linalg.det(rot) < 0:
            raise ValueError(f"Camera '{self.key}': extrinsic rotation block is not a proper rotation")
        self.extrinsic = ext.tolist()
        for name in ("fx", "fy", "cx", "cy", "depth_scale"):
            value = getattr(self, name)
            if value is None or not math.isfinite(float(value)):
                raise ValueError(f"Camera '{self.key}': missing or non-finite intrinsic '{name}' ({value})")
        if self.fx <= 0 or self.fy <= 0 or self.depth_scale <= 0:
            raise ValueError(f"Camera '{self.key}': fx, fy and depth_scale must be positive")
        if self.height <= 0 or self.width <= 0:
            raise ValueError(f"Camera '{self.key}': height/width must be positive")
        if not 0.0 <= self.min_depth < self.max_depth:
            raise ValueError(
                f"Camera '{self.key}': need 0 <= min_depth < max_depth, got {self.min_depth}, {self.max_depth}"
            )

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> CameraSpec:
        required = ("key", "height", "width", "fx", "fy", "cx", "cy")
        missing = [k for k in required if k not in d or d[k] is None]
        if missing:
            raise ValueError(f"Camera spec for '{d.get('key', '?')}' is missing {missing}")
        return cls(**d)


def mujoco_intrinsics(*, fovy_deg: float, height: int, width: int) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) of a MuJoCo camera: f = 0.5 H / tan(fovy / 2), square pixels, centred."""
    f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2.0)
    return f, f, (width - 1) / 2.0, (height - 1) / 2.0


def mujoco_camera_to_base(*, cam_xpos: np.ndarray, cam_xmat: np.ndarray) -> np.ndarray:
    """4x4 OpenCV-convention camera-to-world transform from MuJoCo's `data.cam_xpos`, `data.cam_xmat`."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(cam_xmat, dtype=np.float64).reshape(3, 3) @ _OPENCV_FROM_MUJOCO
    T[:3, 3] = np.asarray(cam_xpos, dtype=np.float64)
    return T


def _check_depth(depth: torch.Tensor, camera: CameraSpec, *, nonfinite: str = "error") -> torch.Tensor:
    """Depth (B, H, W) in metres as float32/float64, after the shape and finiteness checks.

    nonfinite: "error" raises on a NaN/inf pixel (naming the camera key); "invalid" sets such pixels to 0,
    which every camera treats as a hole (min_depth >= 0), as sensors that mark holes with NaN intend.
    """
    if depth.ndim != 3 or tuple(depth.shape[-2:]) != (camera.height, camera.width):
        raise ValueError(
            f"'{camera.key}': expected depth of shape (B, {camera.height}, {camera.width}), "
            f"got {tuple(depth.shape)}"
        )
    if nonfinite not in NONFINITE_MODES:
        raise ValueError(f"nonfinite must be one of {NONFINITE_MODES}, got '{nonfinite}'")
    dtype = depth.dtype if depth.dtype in (torch.float32, torch.float64) else torch.float32
    depth = depth.to(dtype)
    if depth.is_floating_point() and not torch.isfinite(depth).all():
        if nonfinite == "error":
            check_finite(depth, camera.key, context="depth pixels (live frames treat them as holes)")
        depth = torch.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0)
    return depth * camera.depth_scale


def _pixels_to_base(*, u: torch.Tensor, v: torch.Tensor, z: torch.Tensor, camera: CameraSpec) -> torch.Tensor:
    """Pinhole back-projection of pixel (u, v) at planar depth z (metres), then camera -> base: (..., 3).

    Written element-wise (no matmul), so any subset of pixels gives bit-identical points.
    """
    x = (u - camera.cx) / camera.fx * z
    y = (v - camera.cy) / camera.fy * z
    T = torch.as_tensor(camera.extrinsic, dtype=z.dtype, device=z.device)
    return torch.stack(
        [T[i, 0] * x + T[i, 1] * y + T[i, 2] * z + T[i, 3] for i in range(3)],
        dim=-1,
    )


def backproject(
    *, depth: torch.Tensor, camera: CameraSpec, nonfinite: str = "error"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Back-project depth (B, H, W) in stored units to base-frame points (B, H*W, 3) and a validity mask (B, H*W).

    NaN/inf depth raises (naming the camera key) or, with nonfinite="invalid", counts as a hole; invalid
    pixels (holes, far plane) are masked out.
    """
    d = _check_depth(depth, camera, nonfinite=nonfinite)
    B, H, W = d.shape
    v, u = torch.meshgrid(
        torch.arange(H, device=d.device, dtype=d.dtype),
        torch.arange(W, device=d.device, dtype=d.dtype),
        indexing="ij",
    )
    points = _pixels_to_base(u=u, v=v, z=d, camera=camera).reshape(B, H * W, 3)
    flat = d.reshape(B, H * W)
    valid = (flat > camera.min_depth) & (flat < camera.max_depth)
    return points, valid


def backproject_valid(
    *, depth: torch.Tensor, camera: CameraSpec, nonfinite: str = "error"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Base-frame points (M, 3) of only the valid pixels of depth (B, H, W), and each one's image index (M,).

    The same points as `backproject(...)[0][valid]`, bit for bit, in the same order (image, then row-major
    pixel), without computing the invalid pixels: cheaper when most of an image is masked or far.
    """
    d = _check_depth(depth, camera, nonfinite=nonfinite)
    B, H, W = d.shape
    flat = d.reshape(B, H * W)
    image, pixel = torch.nonzero((flat > camera.min_depth) & (flat < camera.max_depth), as_tuple=True)
    z = flat[image, pixel]
    u = (pixel % W).to(d.dtype)
    v = torch.div(pixel, W, rounding_mode="floor").to(d.dtype)
    return _pixels_to_base(u=u, v=v, z=z, camera=camera), image


def crop_mask(
    *,
    points: torch.Tensor,
    box_min: list[float] | None,
    box_max: list[float] | None,
    plane_z: float | None = None,
) -> torch.Tensor:
    """Mask (...,) of points (..., 3) inside the closed crop box and strictly above the plane z = plane_z.

    Plane removal drops the support plane (table top) given its height in the base frame; points with
    z <= plane_z are removed.
    """
    mask = torch.ones(points.shape[:-1], dtype=torch.bool, device=points.device)
    if box_min is not None:
        mask &= (points >= torch.as_tensor(box_min, dtype=points.dtype, device=points.device)).all(-1)
    if box_max is not None:
        mask &= (points <= torch.as_tensor(box_max, dtype=points.dtype, device=points.device)).all(-1)
    if plane_z is not None:
        mask &= points[..., 2] > plane_z
    return mask


def mask_outside_workspace(
    *,
    depth: torch.Tensor,
    camera: CameraSpec,
    box_min: list[float] | None,
    box_max: list[float] | None,
    plane_z: float | None = None,
    margin: float = 1e-3,
) -> torch.Tensor:
    """Depth (B, H, W) with every pixel that back-projects outside the workspace set to 0 (invalid).

    The workspace is the crop box grown by `margin` metres on every side (and the plane lowered by it), so
    a pixel the crop keeps still lands inside after the depth is rounded by a lossy-in-depth store (1 mm
    codes move a point by < 1 mm); the exact crop is applied later by `curveflow_depth_to_points`, which
    therefore gives the same points from the masked depth as from the full image. Storing masked depth
    makes the lossless depth video cheaper to decode (the background costs nothing).
    """
    points, valid = backproject(depth=depth, camera=camera)
    grow = float(margin)
    keep = valid & crop_mask(
        points=points,
        box_min=None if box_min is None else [float(x) - grow for x in box_min],
        box_max=None if box_max is None else [float(x) + grow for x in box_max],
        plane_z=None if plane_z is None else float(plane_z) - grow,
    )
    return torch.where(keep.reshape(depth.shape), depth, torch.zeros((), dtype=depth.dtype))
