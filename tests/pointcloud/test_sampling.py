"""FPS (fpsample and vectorised torch) and cyclic padding: shapes, membership, farthest-point property."""

import numpy as np
import pytest
import torch

from lerobot_curveflow.pointcloud.sampling import (
    cyclic_pad_indices,
    fps_numpy,
    fps_torch,
    sample_fixed,
    sample_fixed_ragged,
)


def _naive_fps(points: np.ndarray, n: int, start: int = 0) -> list[int]:
    sel = [start]
    d = np.linalg.norm(points - points[start], axis=1)
    for _ in range(n - 1):
        i = int(np.argmax(d))
        sel.append(i)
        d = np.minimum(d, np.linalg.norm(points - points[i], axis=1))
    return sel


def test_fps_numpy_returns_distinct_indices_when_enough_points():
    pts = np.random.default_rng(0).normal(size=(2000, 3)).astype(np.float32)
    idx = fps_numpy(points=pts, num_points=512)
    assert idx.shape == (512,) and len(np.unique(idx)) == 512 and idx.max() < 2000


def test_fps_numpy_spreads_points_better_than_random():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(3000, 3)).astype(np.float32)
    sub = pts[fps_numpy(points=pts, num_points=64)]
    rnd = pts[rng.choice(3000, 64, replace=False)]

    def min_pair(x):
        d = np.linalg.norm(x[:, None] - x[None], axis=-1) + np.eye(len(x)) * 1e9
        return d.min()

    assert min_pair(sub) > min_pair(rnd)


def test_padding_repeats_sampled_points_cyclically():
    assert cyclic_pad_indices(num_valid=3, num_points=7).tolist() == [0, 1, 2, 0, 1, 2, 0]
    pts = np.random.default_rng(2).normal(size=(5, 3)).astype(np.float32)
    idx = fps_numpy(points=pts, num_points=12)
    assert sorted(set(idx.tolist())) == [0, 1, 2, 3, 4]
    with pytest.raises(ValueError, match="empty"):
        fps_numpy(points=np.zeros((0, 3), np.float32), num_points=4)


def test_torch_fps_matches_exact_fps_on_valid_points():
    rng = np.random.default_rng(3)
    pts = torch.from_numpy(rng.normal(size=(2, 300, 3)))
    valid = torch.from_numpy(rng.uniform(size=(2, 300)) > 0.3)
    valid[:, 0] = True
    idx = fps_torch(points=pts, valid=valid, num_points=20)
    for b in range(2):
        vid = torch.nonzero(valid[b]).flatten().numpy()
        expect = vid[_naive_fps(pts[b].numpy()[vid], 20)]
        assert idx[b].tolist() == expect.tolist()


def test_torch_fps_pads_with_own_samples_and_never_picks_invalid():
    pts = torch.randn(3, 50, 3)
    valid = torch.zeros(3, 50, dtype=torch.bool)
    valid[0, :2], valid[1, 10:40], valid[2, 49] = True, True, True
    idx = fps_torch(points=pts, valid=valid, num_points=8)
    assert idx.shape == (3, 8)
    assert valid.gather(1, idx).all()
    assert idx[0].tolist() == [idx[0, 0].item(), idx[0, 1].item()] * 4
    assert len(set(idx[1].tolist())) == 8 and set(idx[2].tolist()) == {49}
    with pytest.raises(ValueError, match="empty"):
        fps_torch(points=pts, valid=torch.zeros(3, 50, dtype=torch.bool), num_points=4)


def test_sample_fixed_shapes_membership_and_error_names_key():
    rng = np.random.default_rng(4)
    pts = torch.from_numpy(rng.normal(size=(4, 100, 3)).astype(np.float32))
    valid = torch.from_numpy(rng.uniform(size=(4, 100)) > 0.5)
    out = sample_fixed(points=pts, valid=valid, num_points=64)
    assert out.shape == (4, 64, 3)
    for b in range(4):
        allowed = {tuple(p) for p in pts[b][valid[b]].tolist()}
        assert {tuple(p) for p in out[b].tolist()} <= allowed
        # Padding keeps the unique set equal to the valid set when fewer than N survive.
        if valid[b].sum() <= 64:
            assert {tuple(p) for p in out[b].tolist()} == allowed
    valid[2] = False
    with pytest.raises(ValueError, match=r"'cam_key': no valid point.*\[2\]"):
        sample_fixed(points=pts, valid=valid, num_points=8, key="cam_key")


def test_ragged_sampling_equals_dense_sampling_and_names_empty_clouds():
    rng = np.random.default_rng(5)
    points = torch.from_numpy(rng.normal(size=(4, 300, 3)))
    valid = torch.from_numpy(rng.random((4, 300)) < 0.4)
    valid[2, 10:] = False  # 10 points: padded cyclically
    dense = sample_fixed(points=points, valid=valid, num_points=64)
    cloud = torch.nonzero(valid)[:, 0]
    ragged = sample_fixed_ragged(points=points[valid], cloud=cloud, num_clouds=4, num_points=64)
    assert torch.equal(ragged, dense)
    with pytest.raises(ValueError, match=r"'cam_key'.*cloud\(s\) \[1\]"):
        keep = cloud != 1
        sample_fixed_ragged(
            points=points[valid][keep], cloud=cloud[keep], num_clouds=4, num_points=8, key="cam_key"
        )
    with pytest.raises(ValueError, match="cloud indices"):
        sample_fixed_ragged(
            points=points[0], cloud=torch.zeros(5, dtype=torch.long), num_clouds=1, num_points=8
        )


def test_fps_numpy_is_exact_greedy_fps_from_its_first_index():
    """fpsample's kdline sampler is exact FPS in greedy order (its first index need not be start_idx)."""
    rng = np.random.default_rng(6)
    pts = rng.normal(size=(700, 3)).astype(np.float32)
    idx = fps_numpy(points=pts, num_points=40)
    assert idx.tolist() == _naive_fps(pts, 40, start=int(idx[0]))
    assert fps_numpy(points=pts, num_points=16).tolist() == idx[:16].tolist()
