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

import functools
import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch

from lerobot_curveflow.validation import check_finite

_OPENCV_FROM_MUJOCO = np.diag([1.0, -1.0, -1.0])
NONFINITE_MODES = ("error", "invalid")
UNIT_MODES = ("error", "holes")
# The median depth of a frame's non-zero pixels is a scene's only between these (metres): below, metres
# were read as millimetres; above, millimetres as metres. The median ignores a far plane or sky that covers
# under half the image, and a frame of LeRobot's 10 mm hole clamp (0.01 m) is not below the lower bound.
UNIT_MIN_MEDIAN_M = 0.005
UNIT_MAX_MEDIAN_M = 100.0
_UNIT_CHECK_PIXELS = 4096  # pixels per image the median is taken over (an even subsample)


class DepthUnitError(ValueError):
    """Depth whose values cannot be in the camera's unit (millimetres read as metres, or the reverse)."""


@dataclass
class CameraSpec:
    """One depth camera: the batch key of its depth image, intrinsics, extrinsic and depth units.

    `extrinsic` is the 4x4 camera(OpenCV)-to-base transform as nested lists (row-major).
    `depth_scale` is metres per stored depth unit (1.0 for metres, 0.001 for millimetres).
    Pixels with depth <= `min_depth` or >= `max_depth` (metres) are invalid (sensor holes, far plane).
    `stride`: only every stride-th pixel of every stride-th row is back-projected (pixel (stride j, stride i)
    with the full image's intrinsics): a 640x480 camera at stride 4 gives 160x120 points, at 1/16 of the cost.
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
    stride: int = 1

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
        if isinstance(self.stride, bool) or int(self.stride) != self.stride or self.stride < 1:
            raise ValueError(f"Camera '{self.key}': stride must be an integer >= 1, got {self.stride!r}")
        self.stride = int(self.stride)
        if not 0.0 <= self.min_depth < self.max_depth:
            raise ValueError(
                f"Camera '{self.key}': need 0 <= min_depth < max_depth, got {self.min_depth}, {self.max_depth}"
            )

    def to_dict(self) -> dict:
        """The spec as a dict; ``stride`` only when it is not 1, so that files written for full-resolution
        cameras stay readable by versions without it."""
        d = asdict(self)
        if d["stride"] == 1:
            d.pop("stride")
        return d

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


def _unit_message(camera: CameraSpec, median_stored: float) -> str:
    median = median_stored * camera.depth_scale
    unit = {1e-3: "millimetres", 1.0: "metres"}.get(camera.depth_scale, f"{camera.depth_scale} m per unit")
    found, fix = ("metres", "m") if median < UNIT_MIN_MEDIAN_M else ("millimetres", "mm")
    return (
        f"'{camera.key}': the median depth pixel is {median_stored:.4g} in the given unit, which the camera's "
        f"depth_scale {camera.depth_scale} ({unit}) makes {median:.4g} m: the depth looks like {found}. In "
        "training, read the dataset in the camera's unit (LeRobot's --dataset.depth_output_unit, default mm) or "
        f"store its unit with `curveflow-camera --root <dataset> --key {camera.key} --depth-unit {fix}`; live, "
        "give the policy depth in the unit it was trained on (a RealSense gives uint16 millimetres)."
    )


def _positive_median(depth: torch.Tensor) -> torch.Tensor:
    """(B,) median of the non-zero finite pixels of depth (B, H, W) below the image's maximum (an even
    subsample; NaN when none). The maximum is left out: a simulator's far plane or a decoder's far clamp is
    one value that can cover most of an image (MuJoCo's background: 112-139 m here)."""
    flat = depth.reshape(depth.shape[0], -1)
    step = max(1, flat.shape[1] // _UNIT_CHECK_PIXELS)
    flat = flat[:, ::step].to(torch.float64)
    ok = torch.isfinite(flat) & (flat > 0)
    top = torch.where(ok, flat, torch.zeros((), dtype=flat.dtype)).amax(dim=1, keepdim=True)
    below = ok & (flat < top)
    ok = torch.where(below.any(dim=1, keepdim=True), below, ok)  # an image of one value keeps it
    flat = torch.where(ok, flat, torch.full((), float("nan"), dtype=flat.dtype))
    return torch.nanmedian(flat, dim=1).values


def depth_unit_check(depth: torch.Tensor, camera: CameraSpec) -> tuple[torch.Tensor, torch.Tensor]:
    """((B,) wrong, (B,) judged) for depth images (B, H, W) in stored units: ``wrong`` where an image cannot
    be in the camera's unit (the median of its non-zero pixels below the maximum is nearer than 5 mm or
    farther than 100 m once scaled), ``judged`` where there was a pixel to judge (not holes only)."""
    median = _positive_median(depth) * camera.depth_scale
    judged = ~torch.isnan(median)
    return judged & ((median < UNIT_MIN_MEDIAN_M) | (median > UNIT_MAX_MEDIAN_M)), judged


def depth_unit_mismatch(depth: torch.Tensor, camera: CameraSpec) -> torch.Tensor:
    """(B,) bool: which depth images (B, H, W) cannot be in the camera's unit (``depth_unit_check``)."""
    return depth_unit_check(depth, camera)[0]


def _check_depth(
    depth: torch.Tensor, camera: CameraSpec, *, nonfinite: str = "error", units: str = "error"
) -> torch.Tensor:
    """Depth (B, H, W) in metres as float32/float64, after the shape, finiteness and unit checks.

    nonfinite: "error" raises on a NaN/inf pixel (naming the camera key); "invalid" sets such pixels to 0,
    which every camera treats as a hole (min_depth >= 0), as sensors that mark holes with NaN intend.
    units: an image that cannot be in the camera's unit (``depth_unit_mismatch``) raises
    :class:`DepthUnitError` naming the key, the unit found and the flag ("error"), or becomes all holes
    ("holes": a live frame after others have passed).
    """
    if depth.ndim != 3 or tuple(depth.shape[-2:]) != (camera.height, camera.width):
        raise ValueError(
            f"'{camera.key}': expected depth of shape (B, {camera.height}, {camera.width}), "
            f"got {tuple(depth.shape)}"
        )
    if nonfinite not in NONFINITE_MODES:
        raise ValueError(f"nonfinite must be one of {NONFINITE_MODES}, got '{nonfinite}'")
    if units not in UNIT_MODES:
        raise ValueError(f"units must be one of {UNIT_MODES}, got '{units}'")
    dtype = depth.dtype if depth.dtype in (torch.float32, torch.float64) else torch.float32
    depth = depth.to(dtype)
    if depth.is_floating_point() and not torch.isfinite(depth).all():
        if nonfinite == "error":
            check_finite(depth, camera.key, context="depth pixels (live frames treat them as holes)")
        depth = torch.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0)
    if camera.stride > 1:
        depth = depth[:, :: camera.stride, :: camera.stride]
    wrong = depth_unit_mismatch(depth, camera)
    if bool(wrong.any()):
        if units == "error":
            raise DepthUnitError(_unit_message(camera, float(_positive_median(depth[wrong][:1])[0])))
        depth = torch.where(wrong[:, None, None], torch.zeros((), dtype=depth.dtype), depth)
    return depth * camera.depth_scale


@functools.lru_cache(maxsize=16)
def _rays_cached(key: tuple, height: int, width: int, dtype: torch.dtype, device: str) -> torch.Tensor:
    fx, fy, cx, cy, stride, rot = key
    v, u = torch.meshgrid(
        torch.arange(height, dtype=torch.float64) * stride,
        torch.arange(width, dtype=torch.float64) * stride,
        indexing="ij",
    )
    cam = torch.stack([(u - cx) / fx, (v - cy) / fy, torch.ones_like(u)], dim=-1).reshape(-1, 3)
    return (cam @ torch.tensor(rot, dtype=torch.float64).T).to(dtype=dtype, device=device).T.contiguous()


def pixel_rays(camera: CameraSpec, *, height: int, width: int, dtype: torch.dtype, device) -> torch.Tensor:
    """(3, P) base-frame ray R [(u - cx) / fx, (v - cy) / fy, 1] of each pixel of the (strided) grid, row-major:
    pixel p at planar depth z is at ``z * rays[:, p] + t``. Computed in float64 once per camera and grid."""
    rot = tuple(tuple(float(x) for x in row[:3]) for row in camera.extrinsic[:3])
    key = (float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy), int(camera.stride), rot)
    return _rays_cached(key, int(height), int(width), dtype, str(device))


def _translation(camera: CameraSpec) -> list[float]:
    return [float(camera.extrinsic[i][3]) for i in range(3)]


def backproject(
    *, depth: torch.Tensor, camera: CameraSpec, nonfinite: str = "error", units: str = "error"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Back-project depth (B, H, W) in stored units to base-frame points (B, P, 3) and a validity mask (B, P),
    P = H * W (or the strided grid's size).

    NaN/inf depth raises (naming the camera key) or, with nonfinite="invalid", counts as a hole; invalid
    pixels (holes, far plane) are masked out. ``units``: see ``_check_depth``.
    """
    d = _check_depth(depth, camera, nonfinite=nonfinite, units=units)
    B, H, W = d.shape
    rays = pixel_rays(camera, height=H, width=W, dtype=d.dtype, device=d.device)
    flat = d.reshape(B, H * W)
    t = _translation(camera)
    points = torch.stack([flat * rays[i] + t[i] for i in range(3)], dim=-1)
    valid = (flat > camera.min_depth) & (flat < camera.max_depth)
    return points, valid


def backproject_valid(
    *,
    depth: torch.Tensor,
    camera: CameraSpec,
    nonfinite: str = "error",
    units: str = "error",
    box_min: list[float] | None = None,
    box_max: list[float] | None = None,
    plane_z: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Base-frame points (M, 3) of only the valid pixels of depth (B, H, W), and each one's image index (M,).

    The same points as `backproject(...)[0][valid]`, bit for bit, in the same order (image, then row-major
    pixel), without computing the invalid pixels: cheaper when most of an image is masked or far. With a
    crop (``box_min`` / ``box_max`` / ``plane_z``, as `crop_mask`), only the points inside are returned, the
    box applied coordinate by coordinate as each is computed (the points outside are never assembled).
    """
    d = _check_depth(depth, camera, nonfinite=nonfinite, units=units)
    B, H, W = d.shape
    flat = d.reshape(B, H * W)
    image, pixel = torch.nonzero((flat > camera.min_depth) & (flat < camera.max_depth), as_tuple=True)
    z = flat[image, pixel]
    rays = pixel_rays(camera, height=H, width=W, dtype=d.dtype, device=d.device)
    t = _translation(camera)
    coords, keep = [], None
    for i in range(3):
        c = z * rays[i][pixel] + t[i]
        inside = None
        if box_min is not None:
            inside = c >= box_min[i]
        if box_max is not None:
            inside = c <= box_max[i] if inside is None else inside & (c <= box_max[i])
        if i == 2 and plane_z is not None:
            inside = c > plane_z if inside is None else inside & (c > plane_z)
        if inside is not None:
            keep = inside if keep is None else keep & inside
        coords.append(c)
    if keep is not None:
        idx = torch.nonzero(keep, as_tuple=True)[0]
        coords, image = [c[idx] for c in coords], image[idx]
    return torch.stack(coords, dim=-1), image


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
    points, valid = backproject(depth=depth, camera=replace(camera, stride=1))
    grow = float(margin)
    keep = valid & crop_mask(
        points=points,
        box_min=None if box_min is None else [float(x) - grow for x in box_min],
        box_max=None if box_max is None else [float(x) + grow for x in box_max],
        plane_z=None if plane_z is None else float(plane_z) - grow,
    )
    return torch.where(keep.reshape(depth.shape), depth, torch.zeros((), dtype=depth.dtype))
