"""Spatio-temporal transformer (eq. 14-19): invariant scalars, equivariant vectors, graphs, psi offsets."""

import pytest
import torch

from lerobot_curveflow.geometry.rotations import random_rotation
from lerobot_curveflow.geometry.transformer import RadialBasis, SpatioTemporalEncoder, window_graphs


def _window(b, t, n, gen):
    return torch.randn(b, t, n, 3, generator=gen, dtype=torch.float64) * 0.3


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("use_temporal", [True, False])
def test_scalars_invariant_vectors_equivariant(seed, use_temporal):
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    enc = SpatioTemporalEncoder(max_frames=3, k_neighbors=6, k_temporal=3, use_temporal=use_temporal).double()
    x = _window(2, 3, 40, gen)
    # rotation about the origin (the encoder feeds points relative to the canonical origin, and x_i is a
    # vector feature, so translations are removed before this stack)
    g = random_rotation(2, generator=gen)
    gx = torch.einsum("bij,btnj->btni", g, x)
    s, v = enc(x)
    sg, vg = enc(gx)
    torch.testing.assert_close(sg, s, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(vg, torch.einsum("bij,btncj->btnci", g, v), rtol=1e-9, atol=1e-9)


def test_point_order_permutes_outputs():
    gen = torch.Generator().manual_seed(0)
    enc = SpatioTemporalEncoder(max_frames=2, k_neighbors=6, k_temporal=3).double()
    x = _window(1, 2, 30, gen)
    perm = torch.randperm(30, generator=gen)
    s, v = enc(x)
    sp, vp = enc(x[:, :, perm])
    torch.testing.assert_close(sp, s[:, :, perm])
    torch.testing.assert_close(vp, v[:, :, perm])


def test_temporal_branch_mixes_frames_and_spatial_does_not():
    gen = torch.Generator().manual_seed(1)
    x = _window(1, 2, 30, gen)
    y = x.clone()
    y[:, 0] += 0.05 * torch.randn(30, 3, generator=gen, dtype=torch.float64)
    for temporal in (True, False):
        torch.manual_seed(0)
        enc = SpatioTemporalEncoder(max_frames=2, k_neighbors=6, k_temporal=3, use_temporal=temporal).double()
        changed = (enc(y)[0][:, 1] - enc(x)[0][:, 1]).abs().max()
        assert (changed > 1e-6) if temporal else (changed == 0)


def test_window_graphs_layout():
    gen = torch.Generator().manual_seed(0)
    x = _window(2, 3, 10, gen)
    g = window_graphs(x, k_spatial=4, k_temporal=2, use_temporal=True)
    assert g.local.shape == (2, 3, 10, 4) and g.spatial.shape == (60, 4)
    assert g.temporal.shape == (60, 6) and g.offset.shape == (60, 6)
    frame_of_row = torch.arange(60) // 10 % 3
    assert (frame_of_row[g.spatial] == frame_of_row[:, None]).all()  # spatial stays inside the frame
    src = frame_of_row[g.temporal]  # temporal: 2 neighbours in each frame, psi index t - k + T - 1
    assert (src == torch.tensor([0, 0, 1, 1, 2, 2])).all()
    assert (g.offset == frame_of_row[:, None] - src + 2).all()
    assert (
        torch.arange(60) // 30 == g.temporal.div(30, rounding_mode="floor").T
    ).all()  # batch stays separate


def test_radial_basis_shape_and_gradient():
    rbf = RadialBasis(num_rbf=5, cutoff=1.0).double()
    d = torch.linspace(0, 2, 7, dtype=torch.float64, requires_grad=True)
    out = rbf(d)
    assert out.shape == (7, 5) and torch.isfinite(out).all()
    assert torch.autograd.gradcheck(lambda z: rbf(z), (d,))
