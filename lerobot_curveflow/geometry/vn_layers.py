"""Vector-neuron layers on (..., C, 3) features and k-nearest-neighbour graphs (VN-DGCNN style).

Every layer here is SO(3)-equivariant on its own: ``f(v Q^T) = f(v) Q^T`` for features ``v`` (..., C, 3)
and Q in SO(3) (rows of ``v`` are 3-vectors). Invariant outputs (norms, inner products) are marked as such.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from lerobot_curveflow.geometry.rotations import safe_norm


class VNLinear(nn.Module):
    """Channel mixing ``v' = W v``: (..., C_in, 3) -> (..., C_out, 3); no bias (a bias breaks equivariance)."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels))
        nn.init.uniform_(self.weight, -1.0 / math.sqrt(in_channels), 1.0 / math.sqrt(in_channels))

    def forward(self, v: Tensor) -> Tensor:
        return torch.einsum("oc,...cd->...od", self.weight, v)


def vn_leaky_relu(q: Tensor, k: Tensor, *, negative_slope: float = 0.2) -> Tensor:
    """VN nonlinearity: keep ``q`` where ``<q, k> >= 0``, else remove its component along ``k``.

    q: (..., C, 3), k: (..., C, 3) or (..., 1, 3) (one shared direction). The learned direction ``k`` is an
    equivariant function of the input, so the result is equivariant; ``negative_slope`` blends with the
    identity as a leaky ReLU does: ``q - (1 - slope) min(<q, k>, 0) / |k|^2 k``.
    """
    dot = (q * k).sum(-1, keepdim=True)
    k_sq = (k * k).sum(-1, keepdim=True).clamp_min(torch.finfo(q.dtype).tiny ** 0.5)
    coef = dot.clamp(max=0.0) * ((1.0 - negative_slope) / k_sq)
    return q - coef * k


class VNLinearLeakyReLU(nn.Module):
    """``VNLinear`` followed by the VN leaky ReLU with a learned direction per channel (or one shared)."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        *,
        share_direction: bool = False,
        negative_slope: float = 0.2,
    ):
        super().__init__()
        self.linear = VNLinear(in_channels, out_channels)
        self.direction = VNLinear(in_channels, 1 if share_direction else out_channels)
        self.negative_slope = negative_slope

    def forward(self, v: Tensor) -> Tensor:
        return vn_leaky_relu(self.linear(v), self.direction(v), negative_slope=self.negative_slope)


class VNNorm(nn.Module):
    """Equivariant normalisation: divide each point's vectors by the RMS of their norms, learnable gain.

    (..., C, 3) -> (..., C, 3); a zero feature stays zero (no NaN).
    """

    def __init__(self, channels: int, *, eps: float = 1e-6):
        super().__init__()
        self.gain = nn.Parameter(torch.ones(channels, 1))
        self.eps = eps

    def forward(self, v: Tensor) -> Tensor:
        rms = torch.sqrt((v * v).sum(-1).mean(-1, keepdim=True) + self.eps)
        return v / rms.unsqueeze(-1) * self.gain


class VNInvariant(nn.Module):
    """Rotation-invariant features of (..., C, 3) vectors: norms (C) and inner products with 3 learned
    equivariant directions (C x 3): ``[|v_c|, <v_c, z_j>]`` -> (..., 4C)."""

    def __init__(self, channels: int):
        super().__init__()
        self.frame = VNLinear(channels, 3)
        self.out_dim = 4 * channels

    def forward(self, v: Tensor) -> Tensor:
        z = self.frame(v)  # (..., 3, 3)
        inner = torch.einsum("...cd,...jd->...cj", v, z)
        return torch.cat([safe_norm(v), inner.flatten(-2)], dim=-1)


# ----------------------------------------------------------------------------------------------------------
# k-nearest-neighbour graphs


def knn(query: Tensor, keys: Tensor, k: int) -> Tensor:
    """Indices (B, N, k') of the ``k' = min(k, M)`` nearest ``keys`` (B, M, 3) for each ``query`` (B, N, 3).

    A query that is also a key finds itself first (distance 0). Ties (duplicate points) are broken by
    ``topk``; duplicates carry identical features, so the result does not depend on the tie-break.
    """
    if query.shape[-1] != 3 or keys.shape[-1] != 3:
        raise ValueError(f"knn needs (B, N, 3) clouds, got {tuple(query.shape)} and {tuple(keys.shape)}")
    if keys.shape[-2] == 0:
        raise ValueError("knn: the key cloud is empty (0 points)")
    k = min(int(k), keys.shape[-2])
    if k <= 0:
        raise ValueError(f"knn: k must be positive, got {k}")
    with torch.no_grad():
        # |k|^2 - 2 q.k ranks like |q - k|^2 (|q|^2 is constant along a row)
        d2 = torch.baddbmm((keys * keys).sum(-1).unsqueeze(-2), query, keys.transpose(-1, -2), alpha=-2.0)
        return d2.topk(k, dim=-1, largest=False, sorted=True).indices


def gather_neighbors(feat: Tensor, idx: Tensor) -> Tensor:
    """Gather per-point features ``feat`` (B, M, *F) at ``idx`` (B, N, k) -> (B, N, k, *F)."""
    b, n, k = idx.shape
    m, tail = feat.shape[1], feat.shape[2:]
    offset = torch.arange(b, device=idx.device).view(b, 1, 1) * m
    rows = feat.reshape(b * m, -1).index_select(0, (idx + offset).reshape(-1))
    return rows.reshape(b, n, k, *tail)


class VNEdgeConv(nn.Module):
    """VN-DGCNN edge convolution: ``mean_j sigma(W [v_j - v_i, v_i])`` over the kNN graph ``idx``.

    v: (B, N, C_in, 3), idx: (B, N, k) -> (B, N, C_out, 3). With ``W = [W_1, W_2]``, the edge feature is
    ``W_1 v_j + (W_2 - W_1) v_i``. The VN nonlinearity uses one learned direction per edge
    (``share_direction``) or one per channel.

    Shared direction (the default): the output is computed without any (B, N, k, C_out, 3) tensor. With
    ``q_ij = Q v_j + c_i`` (``Q`` = rows of ``W_1``), ``d_ij`` the edge's direction (3,) and the VN leaky ReLU
    ``q - (1 - slope) min(<q, d>, 0) / |d|^2 d``:
    ``mean_j sigma(q_ij) = Q mean_j v_j + c_i - (1 - slope) / k sum_j coef_ijc d_ij`` with
    ``<q_ij, d_ij> = Q <v_j, d_ij> + <c_i, d_ij>``, so only the C_in input channels of each neighbour are
    gathered, (B, N, k, C_in, 3); the rest is per-edge scalars and small batched matrix products.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        *,
        share_direction: bool = True,
        negative_slope: float = 0.2,
    ):
        super().__init__()
        n_dir = 1 if share_direction else out_channels
        self.linear = VNLinear(2 * in_channels, out_channels + n_dir)  # rows: [feature; direction]
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.share_direction = share_direction
        self.negative_slope = negative_slope

    def forward(self, v: Tensor, idx: Tensor) -> Tensor:
        w = self.linear.weight
        c, co = self.in_channels, self.out_channels
        if not self.share_direction:
            nb = torch.einsum("oc,bncd->bnod", w[:, :c], v)
            ctr = torch.einsum("oc,bncd->bnod", w[:, c:] - w[:, :c], v)
            edge = gather_neighbors(nb, idx) + ctr.unsqueeze(2)  # (B, N, k, 2 C_out, 3)
            q, kdir = edge[..., :co, :], edge[..., co:, :]
            return vn_leaky_relu(q, kdir, negative_slope=self.negative_slope).mean(dim=2)
        b, n, k = idx.shape
        w_nb, w_ctr = w[:, :c], w[:, c:] - w[:, :c]  # (C_out + 1, C_in) each
        ctr = torch.einsum("oc,bncd->bnod", w_ctr, v).reshape(b * n, co + 1, 3)
        ctr_q, ctr_d = ctr[:, :co], ctr[:, co:]  # (BN, C_out, 3), (BN, 1, 3)
        nb_d = torch.einsum("c,bncd->bnd", w_nb[co], v)  # (B, N, 3) neighbour part of the direction
        vv = (v * nb_d.unsqueeze(-2)).sum(-1)  # (B, N, C_in) <v_j, nb_d_j>
        vj = gather_neighbors(v, idx).reshape(b * n, k * c, 3)  # neighbours' input features
        per_j = gather_neighbors(torch.cat([nb_d, vv], dim=-1), idx).reshape(b * n, k, 3 + c)
        d = per_j[..., :3] + ctr_d  # (BN, k, 3) edge directions
        d_sq = (d * d).sum(-1).clamp_min(torch.finfo(v.dtype).tiny ** 0.5)  # (BN, k)
        vd = per_j[..., 3:] + torch.bmm(vj, ctr_d.transpose(1, 2)).view(b * n, k, c)  # <v_j, d_ij>
        dot = vd @ w_nb[:co].t() + torch.bmm(d, ctr_q.transpose(1, 2))  # (BN, k, C_out) = <q_ij, d_ij>
        coef = dot.clamp(max=0.0) * ((1.0 - self.negative_slope) / k / d_sq).unsqueeze(-1)
        v_mean = vj.view(b * n, k, c * 3).mean(dim=1).view(b * n, c, 3)
        out = torch.einsum("oc,ncd->nod", w_nb[:co], v_mean) + ctr_q
        out = out - torch.bmm(coef.transpose(1, 2), d)  # (BN, C_out, 3)
        return out.view(b, n, co, 3)
