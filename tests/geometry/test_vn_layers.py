"""Each vector-neuron layer is SO(3)-equivariant on its own (float64, random rotations)."""

import pytest
import torch

from lerobot_curveflow.geometry.rotations import random_rotation
from lerobot_curveflow.geometry.vn_layers import (
    VNEdgeConv,
    VNInvariant,
    VNLinear,
    VNLinearLeakyReLU,
    VNNorm,
    gather_neighbors,
    knn,
    vn_leaky_relu,
)


def _rot(v, q):  # v (B, ..., 3) rows, q (B, 3, 3)
    return torch.einsum("bij,b...j->b...i", q, v)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize(
    "layer",
    [
        lambda: VNLinear(5, 7),
        lambda: VNLinearLeakyReLU(5, 7),
        lambda: VNLinearLeakyReLU(5, 7, share_direction=True),
        lambda: VNNorm(5),
    ],
)
def test_pointwise_layers_equivariant(seed, layer):
    torch.manual_seed(seed)
    f = layer().double()
    v = torch.randn(3, 11, 5, 3, dtype=torch.float64)
    q = random_rotation(3, generator=torch.Generator().manual_seed(seed))
    torch.testing.assert_close(f(_rot(v, q)), _rot(f(v), q))


@pytest.mark.parametrize("seed", range(4))
def test_invariants(seed):
    torch.manual_seed(seed)
    v = torch.randn(3, 11, 5, 3, dtype=torch.float64)
    q = random_rotation(3, generator=torch.Generator().manual_seed(seed))
    inv = VNInvariant(5).double()
    torch.testing.assert_close(inv(_rot(v, q)), inv(v))
    assert inv(v).shape == (3, 11, inv.out_dim)


@pytest.mark.parametrize("seed", range(4))
def test_edge_conv_equivariant_and_permutation_equivariant(seed):
    torch.manual_seed(seed)
    x = torch.randn(2, 40, 3, dtype=torch.float64)
    q = random_rotation(2, generator=torch.Generator().manual_seed(seed))
    conv = VNEdgeConv(1, 6).double()
    idx = knn(x, x, 8)
    out = conv(x.unsqueeze(-2), idx)
    torch.testing.assert_close(conv(_rot(x, q).unsqueeze(-2), knn(_rot(x, q), _rot(x, q), 8)), _rot(out, q))
    perm = torch.randperm(40)
    xp = x[:, perm]
    torch.testing.assert_close(conv(xp.unsqueeze(-2), knn(xp, xp, 8)), out[:, perm])


def test_edge_conv_matches_naive_edge_features():
    torch.manual_seed(0)
    x = torch.randn(1, 20, 3, dtype=torch.float64)
    conv = VNEdgeConv(1, 4, share_direction=False).double()
    idx = knn(x, x, 5)
    xj = gather_neighbors(x, idx)  # (1, 20, 5, 3)
    edge = torch.stack([xj - x.unsqueeze(2), x.unsqueeze(2).expand_as(xj)], dim=-2)  # (1, 20, 5, 2, 3)
    lin = torch.einsum("oc,bnkcd->bnkod", conv.linear.weight, edge)
    want = vn_leaky_relu(lin[..., :4, :], lin[..., 4:, :]).mean(2)
    torch.testing.assert_close(conv(x.unsqueeze(-2), idx), want)


@pytest.mark.parametrize("in_channels", [1, 3])
def test_shared_direction_edge_conv_matches_naive_edge_features(in_channels):
    """The fused shared-direction path equals the per-edge definition, values and gradients (float64)."""
    torch.manual_seed(in_channels)
    v = torch.randn(2, 24, in_channels, 3, dtype=torch.float64, requires_grad=True)
    x = torch.randn(2, 24, 3, dtype=torch.float64)
    conv = VNEdgeConv(in_channels, 5, negative_slope=0.3).double()
    idx = knn(x, x, 6)

    def naive(v):
        vj = gather_neighbors(v, idx)  # (2, 24, 6, C_in, 3)
        edge = torch.cat([vj - v.unsqueeze(2), v.unsqueeze(2).expand_as(vj)], dim=-2)
        lin = torch.einsum("oc,bnkcd->bnkod", conv.linear.weight, edge)
        return vn_leaky_relu(lin[..., :5, :], lin[..., 5:, :], negative_slope=0.3).mean(2)

    want, got = naive(v), conv(v, idx)
    torch.testing.assert_close(got, want)
    g = torch.randn_like(want)
    gw_want = torch.autograd.grad((naive(v) * g).sum(), [v, conv.linear.weight])
    gw_got = torch.autograd.grad((conv(v, idx) * g).sum(), [v, conv.linear.weight])
    for a, b in zip(gw_got, gw_want):
        torch.testing.assert_close(a, b)


def test_vn_leaky_relu_definition():
    q = torch.tensor([[1.0, 0, 0], [-1.0, 1, 0]], dtype=torch.float64)
    k = torch.tensor([[1.0, 0, 0], [1.0, 0, 0]], dtype=torch.float64)
    out = vn_leaky_relu(q, k, negative_slope=0.0)
    torch.testing.assert_close(out, torch.tensor([[1.0, 0, 0], [0.0, 1, 0]], dtype=torch.float64))
    assert torch.isfinite(vn_leaky_relu(q, torch.zeros_like(k))).all()


def test_knn_properties():
    torch.manual_seed(0)
    x = torch.randn(2, 30, 3, dtype=torch.float64)
    idx = knn(x, x, 4)
    assert idx.shape == (2, 30, 4)
    assert (idx[..., 0] == torch.arange(30)).all()
    d = torch.cdist(x, x)
    want = d.topk(4, largest=False).values
    torch.testing.assert_close(torch.gather(d, 2, idx), want)
    assert knn(x[:, :3], x[:, :3], 16).shape == (2, 3, 3)  # fewer points than k: k clamps to N
    with pytest.raises(ValueError, match="empty"):
        knn(x, x[:, :0], 4)
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        knn(x[..., :2], x, 4)
