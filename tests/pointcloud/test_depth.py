"""Back-projection exactness (synthetic planes, random SE(3), MuJoCo cube), crop and bad input."""

import math

import numpy as np
import pytest
import torch

from lerobot_curveflow.pointcloud.depth import (
    CameraSpec,
    backproject,
    backproject_valid,
    crop_mask,
    mask_outside_workspace,
)


def _random_se3(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = q, rng.normal(size=3)
    return T


def _camera(rng, *, extrinsic=None, h=24, w=32, scale=1.0) -> CameraSpec:
    return CameraSpec(
        key="observation.images.cam_depth",
        height=h,
        width=w,
        fx=rng.uniform(20, 40),
        fy=rng.uniform(20, 40),
        cx=rng.uniform(10, 20),
        cy=rng.uniform(8, 14),
        extrinsic=(np.eye(4) if extrinsic is None else extrinsic).tolist(),
        depth_scale=scale,
    )


def test_backprojection_reprojects_to_pixels_and_applies_extrinsic():
    rng = np.random.default_rng(0)
    T = _random_se3(rng)
    cam_id = _camera(rng)
    cam_T = CameraSpec(**{**cam_id.to_dict(), "extrinsic": T.tolist()})
    depth = torch.from_numpy(rng.uniform(0.3, 3.0, size=(2, cam_id.height, cam_id.width)))
    p_cam, valid = backproject(depth=depth, camera=cam_id)
    assert valid.all()
    u = p_cam[..., 0] / p_cam[..., 2] * cam_id.fx + cam_id.cx
    v = p_cam[..., 1] / p_cam[..., 2] * cam_id.fy + cam_id.cy
    vv, uu = np.meshgrid(np.arange(cam_id.height), np.arange(cam_id.width), indexing="ij")
    np.testing.assert_allclose(u[0].numpy(), uu.ravel(), atol=1e-9)
    np.testing.assert_allclose(v[1].numpy(), vv.ravel(), atol=1e-9)
    np.testing.assert_allclose(p_cam[..., 2].numpy(), depth.reshape(2, -1).numpy(), atol=1e-12)
    p_base, _ = backproject(depth=depth, camera=cam_T)
    np.testing.assert_allclose(p_base.numpy(), (p_cam.numpy() @ T[:3, :3].T) + T[:3, 3], atol=1e-9)


def test_plane_points_lie_on_plane_and_depth_scale():
    rng = np.random.default_rng(1)
    cam = _camera(rng, scale=1e-3)
    n = np.array([0.1, -0.2, 1.0])
    n /= np.linalg.norm(n)
    dist = 1.5  # plane n . p = dist in the camera frame
    vv, uu = np.meshgrid(np.arange(cam.height), np.arange(cam.width), indexing="ij")
    rays = np.stack([(uu - cam.cx) / cam.fx, (vv - cam.cy) / cam.fy, np.ones_like(uu, dtype=float)], -1)
    depth_m = dist / (rays @ n)
    pts, valid = backproject(depth=torch.from_numpy(depth_m * 1000.0)[None], camera=cam)
    assert valid.all()
    np.testing.assert_allclose(pts[0].numpy() @ n, dist, atol=1e-9)


def test_invalid_pixels_are_masked_not_returned_as_points():
    rng = np.random.default_rng(2)
    cam = _camera(rng)
    depth = torch.full((1, cam.height, cam.width), 1.0, dtype=torch.float64)
    depth[0, 0, 0] = 0.0  # sensor hole
    depth[0, 1, 1] = 100.0  # far plane
    _, valid = backproject(depth=depth, camera=cam)
    assert valid.sum() == cam.height * cam.width - 2
    assert not valid[0, 0] and not valid[0, cam.width + 1]


def test_crop_box_is_closed_and_plane_is_strict():
    pts = torch.tensor([[0.0, 0.0, 0.5], [1.0, 1.0, 1.0], [1.0001, 0.5, 0.5], [0.5, 0.5, 0.4]])
    m = crop_mask(points=pts, box_min=[0, 0, 0], box_max=[1, 1, 1], plane_z=0.4)
    assert m.tolist() == [True, True, False, False]


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_depth_raises_naming_key(bad):
    cam = _camera(np.random.default_rng(3))
    depth = torch.ones(1, cam.height, cam.width)
    depth[0, 3, 3] = bad
    with pytest.raises(
        ValueError, match=r"observation.images.cam_depth. contains \d+ NaN and \d+ inf values"
    ):
        backproject(depth=depth, camera=cam)


def test_wrong_shape_raises_naming_key():
    cam = _camera(np.random.default_rng(4))
    with pytest.raises(ValueError, match="observation.images.cam_depth.*expected depth"):
        backproject(depth=torch.ones(1, cam.height + 1, cam.width), camera=cam)


def test_missing_intrinsics_and_bad_extrinsic_raise():
    d = _camera(np.random.default_rng(5)).to_dict()
    with pytest.raises(ValueError, match="missing.*fx"):
        CameraSpec.from_dict({k: v for k, v in d.items() if k != "fx"})
    with pytest.raises(ValueError, match="non-finite intrinsic 'cy'"):
        CameraSpec(**{**d, "cy": math.nan})
    with pytest.raises(ValueError, match="not a proper rotation"):
        CameraSpec(**{**d, "extrinsic": (2 * np.eye(4)).tolist()})


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_valid_only_backprojection_equals_the_dense_one_bit_for_bit(dtype):
    rng = np.random.default_rng(3)
    cam = _camera(rng, extrinsic=_random_se3(rng), scale=1e-3)
    depth = torch.from_numpy(rng.uniform(300, 2500, size=(3, cam.height, cam.width))).to(dtype)
    depth[depth > 2000] = 0  # holes
    depth[1, :5] = 1e6  # far plane
    dense, valid = backproject(depth=depth, camera=cam)
    pts, image = backproject_valid(depth=depth, camera=cam)
    assert 0 < valid.sum() < valid.numel() and pts.dtype == dtype
    assert torch.equal(pts, dense[valid])
    assert torch.equal(image, torch.nonzero(valid)[:, 0])  # image index, in row-major pixel order


def test_masking_outside_the_workspace_keeps_exactly_the_grown_box():
    rng = np.random.default_rng(4)
    cam = _camera(rng, extrinsic=_random_se3(rng))
    depth = torch.from_numpy(rng.uniform(0.3, 2.0, size=(2, cam.height, cam.width)))
    pts, valid = backproject(depth=depth, camera=cam)
    lo, hi = pts[valid].quantile(0.2, dim=0).tolist(), pts[valid].quantile(0.8, dim=0).tolist()
    masked = mask_outside_workspace(depth=depth, camera=cam, box_min=lo, box_max=hi, margin=0.01)
    grown = valid & crop_mask(points=pts, box_min=[x - 0.01 for x in lo], box_max=[x + 0.01 for x in hi])
    grown = grown.reshape(depth.shape)
    assert 0 < grown.sum() < grown.numel()
    assert torch.equal(masked[grown], depth[grown]) and not masked[~grown].any()
