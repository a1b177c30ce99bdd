"""Fixed-size point clouds: farthest point sampling (fpsample on CPU, vectorised torch on GPU) and padding.

Padding rule (used by both paths): when a cloud has fewer valid points than N, all of its valid points
are kept (in FPS order) and the list is repeated cyclically until it has N entries. Every padded entry is
a copy of a real, already-sampled point, so a centroid moves by at most the duplicated points' weight
and max-pooling sees no new values; zeros or sentinel values would drag the centroid towards the origin
and inject fake extrema into an equivariant encoder.
"""

from __future__ import annotations

import fpsample
import numpy as np
import torch


class EmptyPointCloudError(ValueError):
    """A cloud has no valid point after the depth range and the crop (the message names the key)."""

    def __init__(self, message: str, *, key: str, empty: list[int]):
        super().__init__(message)
        self.key = key
        self.empty = empty


def _raise_if_empty(counts: torch.Tensor, key: str) -> None:
    """Raise :class:`EmptyPointCloudError` naming ``key`` when any of the (B,) per-cloud counts is 0."""
    empty = torch.nonzero(counts == 0).flatten().tolist()
    if empty:
        raise EmptyPointCloudError(
            f"'{key}': no valid point after depth range and crop in cloud(s) {empty} of the batch",
            key=key,
            empty=empty,
        )


def cyclic_pad_indices(*, num_valid: int, num_points: int) -> np.ndarray:
    """Indices (num_points,) 0, 1, ..., num_valid - 1, 0, 1, ... that pad a list of num_valid entries."""
    if num_valid <= 0:
        raise ValueError("cannot pad an empty point cloud")
    return np.arange(num_points) % num_valid


def fps_numpy(*, points: np.ndarray, num_points: int, start_idx: int = 0) -> np.ndarray:
    """FPS indices (num_points,) into points (P, 3) via fpsample; cyclic padding when P < num_points.

    fpsample 1.0.2's kdline sampler is exact FPS (in greedy order, so a shorter sample is a prefix of a
    longer one) but does not begin at `start_idx`: it begins at another, deterministic point.
    """
    P = points.shape[0]
    if P == 0:
        raise ValueError("cannot sample from an empty point cloud")
    if P <= num_points:
        return cyclic_pad_indices(num_valid=P, num_points=num_points)
    h = 3 if P < 4096 else 5
    idx = fpsample.bucket_fps_kdline_sampling(
        np.ascontiguousarray(points, dtype=np.float32), num_points, h=h, start_idx=start_idx
    )
    return np.asarray(idx, dtype=np.int64)


def fps_torch(*, points: torch.Tensor, valid: torch.Tensor, num_points: int) -> torch.Tensor:
    """Vectorised FPS over a batch: points (B, P, 3), valid (B, P) bool -> indices (B, num_points).

    Starts at each cloud's first valid point; clouds with fewer valid points than num_points are padded
    cyclically with their own sampled points. Every cloud must have at least one valid point.
    """
    B, P, _ = points.shape
    n_valid = valid.sum(dim=1)
    if (n_valid == 0).any():
        raise ValueError("cannot sample from an empty point cloud")
    pts = points.to(torch.float32)
    batch = torch.arange(B, device=points.device)
    dist = torch.where(valid, torch.full_like(pts[..., 0], float("inf")), torch.full_like(pts[..., 0], -1.0))
    farthest = valid.to(torch.int8).argmax(dim=1)
    out = torch.empty(B, num_points, dtype=torch.long, device=points.device)
    for i in range(num_points):
        out[:, i] = farthest
        d = ((pts - pts[batch, farthest].unsqueeze(1)) ** 2).sum(-1)
        dist = torch.where(valid, torch.minimum(dist, d), dist)
        farthest = dist.argmax(dim=1)
    # Cyclic padding: position i >= n_valid takes the sample at i mod n_valid.
    pos = torch.arange(num_points, device=points.device).unsqueeze(0) % n_valid.clamp(
        max=num_points
    ).unsqueeze(1)
    return torch.gather(out, 1, pos)


def sample_fixed(
    *, points: torch.Tensor, valid: torch.Tensor, num_points: int, key: str = "points"
) -> torch.Tensor:
    """Fixed-size clouds (B, num_points, 3) from points (B, P, 3) with validity mask (B, P).

    CPU tensors use fpsample per cloud; CUDA tensors use the vectorised torch FPS. Raises, naming `key`,
    when a cloud has no valid point (:class:`EmptyPointCloudError`).
    """
    if points.ndim != 3 or points.shape[-1] != 3 or valid.shape != points.shape[:2]:
        raise ValueError(
            f"'{key}': expected points (B, P, 3) and mask (B, P), got {tuple(points.shape)}, "
            f"{tuple(valid.shape)}"
        )
    _raise_if_empty(valid.sum(dim=1), key)
    if points.device.type == "cpu":
        out = torch.empty(points.shape[0], num_points, 3, dtype=points.dtype)
        pts_np = points.detach().numpy()
        valid_np = valid.numpy()
        for b in range(points.shape[0]):
            cloud = pts_np[b][valid_np[b]]
            out[b] = torch.from_numpy(cloud[fps_numpy(points=cloud, num_points=num_points)])
        return out
    idx = fps_torch(points=points, valid=valid, num_points=num_points)
    return torch.gather(points, 1, idx.unsqueeze(-1).expand(-1, -1, 3))


def sample_fixed_ragged(
    *, points: torch.Tensor, cloud: torch.Tensor, num_clouds: int, num_points: int, key: str = "points"
) -> torch.Tensor:
    """Fixed-size clouds (num_clouds, num_points, 3) from the valid points only (M, 3) of several clouds.

    `cloud` (M,) gives each point's cloud index, non-decreasing (points of cloud 0 first); within a cloud
    the order is that of the dense mask, so the result equals `sample_fixed` on the dense (B, P, 3) points
    and mask. CPU only (fpsample per cloud). Raises, naming `key`, when a cloud has no point.
    """
    if points.ndim != 2 or points.shape[-1] != 3 or cloud.shape != points.shape[:1]:
        raise ValueError(
            f"'{key}': expected points (M, 3) and cloud indices (M,), got {tuple(points.shape)}, "
            f"{tuple(cloud.shape)}"
        )
    counts = torch.bincount(cloud, minlength=num_clouds)
    _raise_if_empty(counts, key)
    pts_np = points.detach().numpy()
    out = torch.empty(num_clouds, num_points, 3, dtype=points.dtype)
    start = 0
    for b, n in enumerate(counts.tolist()):
        cloud_np = pts_np[start : start + n]
        out[b] = torch.from_numpy(cloud_np[fps_numpy(points=cloud_np, num_points=num_points)])
        start += n
    return out
