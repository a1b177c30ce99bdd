"""Spatio-temporal transformer (eq. 14-19): invariant scalars, equivariant vectors, graphs, psi offsets."""

import math

import pytest
import torch

from lerobot_curveflow.geometry.rotations import random_rotation, safe_norm
from lerobot_curveflow.geometry.transformer import (
    EquivariantAttention,
    RadialBasis,
    SpatioTemporalEncoder,
    window_graphs,
)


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


def _attention_per_edge(att: EquivariantAttention, s, v, x, idx, offset, s_raw, v_raw):
    """Eq. 16-18 written per edge: keys/values mapped per neighbour, then the attention-weighted sum."""
    p, k = idx.shape
    h, cs, cv = att.h, att.cs, att.cv
    dk = att.n_key // h
    rel = x[idx] - x.unsqueeze(1)
    rbf = att.rbf(safe_norm(rel))
    logits = att.phi(rbf)
    if att.consensus:
        key = att.kv(s).view(p, h, dk) if att.kv is not None else None
        val_s, val_v = s_raw.view(p, h, cs // h), v_raw.reshape(p, h, cv // h * 3)
    else:
        kv = att.kv(s).view(p, h, -1)
        key, val_s = kv[..., :dk], kv[..., dk:]
        val_v = att.wv(v).reshape(p, h, cv // h * 3)
    if att.feature_attention:
        logits = logits + (att.q(s).view(p, 1, h, dk) * key[idx]).sum(-1) / math.sqrt(dk)
    if att.psi is not None:
        logits = logits + att.psi(offset)
    alpha = torch.softmax(logits, dim=1)  # (P, K, H)
    ds = (alpha.unsqueeze(-1) * val_s[idx]).sum(1).reshape(p, cs)
    ds = ds + att.rbf_out((alpha.unsqueeze(-1) * rbf.unsqueeze(2)).sum(1).reshape(p, -1))
    dv = (alpha.unsqueeze(-1) * val_v[idx]).sum(1).reshape(p, cv, 3)
    b = att.bv(rbf).view(p, k, h, cv // h)  # per channel of head h
    dv = dv + ((alpha.unsqueeze(-1) * b).reshape(p, k, cv).unsqueeze(-1) * rel.unsqueeze(2)).sum(1)
    if att.consensus:
        ds, dv = ds - s_raw, dv - v_raw
    return att.out_s(ds), att.out_v(dv)


@pytest.mark.parametrize("consensus", [False, True])
@pytest.mark.parametrize("feature_attention", [True, False])
def test_attention_matches_per_edge_definition(consensus, feature_attention):
    """The gathered-features implementation equals the per-edge eq. 16-18, values and gradients."""
    torch.manual_seed(int(consensus) + 2 * int(feature_attention))
    p, k, cs, cv = 30, 5, 8, 4
    att = EquivariantAttention(
        scalar_dim=cs,
        vector_dim=cv,
        num_heads=2,
        num_rbf=4,
        rbf_cutoff=2.0,
        num_offsets=3,
        feature_attention=feature_attention,
        consensus=consensus,
    ).double()
    for prm in att.parameters():  # move off the (partly zero / identity) initial values
        prm.data.add_(0.3 * torch.randn_like(prm))
    s, s_raw = torch.randn(p, cs, dtype=torch.float64), torch.randn(p, cs, dtype=torch.float64)
    v, v_raw = torch.randn(p, cv, 3, dtype=torch.float64), torch.randn(p, cv, 3, dtype=torch.float64)
    x = torch.randn(p, 3, dtype=torch.float64)
    idx = torch.stack([torch.randperm(p)[:k] for _ in range(p)])
    offset = torch.randint(0, 3, (p, k))
    inputs = [s, v, x, s_raw, v_raw]
    for t in inputs:
        t.requires_grad_(True)
    got = att(s, v, x, idx, offset, s_raw=s_raw, v_raw=v_raw)
    want = _attention_per_edge(att, s, v, x, idx, offset, s_raw, v_raw)
    g = [torch.randn_like(t) for t in want]
    wrt = inputs + list(att.parameters())
    grad_got = torch.autograd.grad(sum((a * b).sum() for a, b in zip(got, g)), wrt, allow_unused=True)
    grad_want = torch.autograd.grad(sum((a * b).sum() for a, b in zip(want, g)), wrt, allow_unused=True)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b)
    for a, b in zip(grad_got, grad_want):
        if a is None or b is None:
            assert (a is None or not a.any()) and (b is None or not b.any())
        else:
            torch.testing.assert_close(a, b)
