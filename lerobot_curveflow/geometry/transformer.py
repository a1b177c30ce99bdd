"""SE(3)-equivariant spatio-temporal transformer on scalar-vector point features (eq. 14-19).

Features live on the flattened window: ``P = B * T * N`` rows, scalars ``s`` (P, C_s) (invariant),
vectors ``v`` (P, C_v, 3) (equivariant), positions ``x`` (P, 3). Neighbourhoods are row indices
``idx`` (P, K): within a frame for the spatial branch (kNN, cost O(P K)), across all frames of the
window for the temporal branch (the k_t nearest points of every frame, with the frame offset psi(t - k)).
Attention logits use only invariants (eq. 16, 18) and the vector update uses relative positions (eq. 17),
so the whole stack is rotation-equivariant. The per-frame encoder also uses ``x_i`` itself as a vector
feature, so points must be given relative to an origin (the canonical origin, eq. 12).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from lerobot_curveflow.geometry.rotations import safe_norm
from lerobot_curveflow.geometry.vn_layers import VNEdgeConv, VNInvariant, VNLinear, VNNorm, knn


class RadialBasis(nn.Module):
    """Learnable Gaussian radial basis ``exp(-((d - mu_r) / w_r)^2)``: d (...,) -> (..., R)."""

    def __init__(self, *, num_rbf: int, cutoff: float):
        super().__init__()
        self.centers = nn.Parameter(torch.linspace(0.0, cutoff, num_rbf))
        self.log_widths = nn.Parameter(torch.full((num_rbf,), math.log(cutoff / max(num_rbf - 1, 1))))

    def forward(self, d: Tensor) -> Tensor:
        return torch.exp(-(((d.unsqueeze(-1) - self.centers) / self.log_widths.exp()) ** 2))


class EquivariantAttention(nn.Module):
    """One attention branch, eq. 16-18.

    ``alpha_ij = softmax_j(phi(|x_i - x_j|) + q_i . k_j / sqrt(d) + psi(t_i - t_j))`` per head, with phi a
    learnable radial-basis kernel (eq. 16), an invariant query-key term on the scalars (option
    ``feature_attention``) and psi the relative frame offset (eq. 18, temporal branch only). Updates:
    ``ds_i = W_o sum_j alpha_ij (V s_j + U rbf_ij)``, ``dv_i = W_o' sum_j alpha_ij (W_v v_j + b(rbf_ij) (x_j - x_i))`` (eq. 17).
    """

    def __init__(
        self,
        *,
        scalar_dim: int,
        vector_dim: int,
        num_heads: int,
        num_rbf: int,
        rbf_cutoff: float,
        num_offsets: int = 0,
        feature_attention: bool = True,
        consensus: bool = False,
    ):
        super().__init__()
        self.consensus = consensus
        if scalar_dim % num_heads or vector_dim % num_heads:
            raise ValueError(
                f"scalar_dim {scalar_dim} and vector_dim {vector_dim} must divide by num_heads {num_heads}"
            )
        self.h, self.cs, self.cv = num_heads, scalar_dim, vector_dim
        dk = max(scalar_dim // num_heads, 1)  # key width per head
        self.rbf = RadialBasis(num_rbf=num_rbf, cutoff=rbf_cutoff)
        self.phi = nn.Linear(num_rbf, num_heads)
        self.feature_attention = feature_attention
        self.q = nn.Linear(scalar_dim, num_heads * dk, bias=False) if feature_attention else None
        n_key = num_heads * dk if feature_attention else 0
        self.kv = nn.Linear(scalar_dim, n_key + scalar_dim)  # per head: [key | value], see forward
        self.n_key = n_key
        self.wv = VNLinear(vector_dim, vector_dim)
        self.bv = nn.Linear(num_rbf, vector_dim)
        self.rbf_out = nn.Linear(num_heads * num_rbf, scalar_dim, bias=False)
        self.out_s = nn.Linear(scalar_dim, scalar_dim)
        self.out_v = VNLinear(vector_dim, vector_dim)
        self.psi = nn.Embedding(num_offsets, num_heads) if num_offsets > 0 else None
        if self.psi is not None:
            nn.init.zeros_(self.psi.weight)
        if consensus:  # values are the features themselves; out = A (aggregate - own), A = I / 2 at init
            self.kv = nn.Linear(scalar_dim, n_key) if n_key else None
            self.wv = None
            nn.init.zeros_(self.bv.weight), nn.init.zeros_(self.bv.bias), nn.init.zeros_(self.rbf_out.weight)
            with torch.no_grad():
                self.out_s.weight.copy_(0.5 * torch.eye(scalar_dim)), self.out_s.bias.zero_()
                self.out_v.weight.copy_(0.5 * torch.eye(vector_dim))

    def forward(
        self,
        s: Tensor,
        v: Tensor,
        x: Tensor,
        idx: Tensor,
        offset: Tensor | None = None,
        *,
        s_raw: Tensor | None = None,
        v_raw: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """s (P, C_s), v (P, C_v, 3) (normalised), x (P, 3), idx (P, K) rows, offset (P, K) psi indices.

        Returns (ds, dv). With ``consensus`` the values are the raw features ``s_raw, v_raw`` and the
        update is ``A (sum_j alpha_ij h_j - h_i)``: with A = I/2 (its initial value) ``h + dh`` is the
        convex blend of a point's feature with its attention-weighted neighbours in all frames.
        """
        p, k = idx.shape
        h, cs, cv, dk = self.h, self.cs, self.cv, self.n_key // self.h
        flat_idx = idx.reshape(-1)
        # The linear key/value maps commute with the attention sum (sum_j alpha_ij = 1), so only the raw
        # per-point features are gathered, (P, K, C_s) and (P, K, 3 C_v), and mixed after aggregation.
        rel = x.index_select(0, flat_idx).view(p, k, 3) - x.unsqueeze(1)  # (P, K, 3)
        rbf = self.rbf(safe_norm(rel))  # (P, K, R)
        logits = self.phi(rbf)  # (P, K, H) eq. 16
        s_j = (
            s.index_select(0, flat_idx).view(p, k, cs)
            if self.feature_attention or not self.consensus
            else None
        )
        if self.feature_attention:
            q = self.q(s).view(p, h, dk)
            w_kv, b_kv = self.kv.weight, self.kv.bias
            if not self.consensus:  # kv rows per head: [key (dk) | scalar value (C_s / H)]
                w_kv, b_kv = w_kv.view(h, -1, cs)[:, :dk], b_kv.view(h, -1)[:, :dk]
            w_key, b_key = w_kv.reshape(h, dk, cs), b_kv.reshape(h, dk)
            q_w = torch.einsum(
                "phd,hdc->pch", q, w_key
            )  # q_i . (W_k s_j + b_k) = (W_k^T q_i) . s_j + q_i . b_k
            feat = torch.bmm(s_j, q_w) + (q * b_key).sum(-1).unsqueeze(1)  # (P, K, H)
            logits = logits + feat * (1.0 / math.sqrt(dk))
        if self.psi is not None and offset is not None:
            logits = logits + self.psi(offset)  # eq. 18
        alpha = torch.softmax(logits.transpose(1, 2), dim=-1)  # (P, H, K): over neighbours (and frames)
        if self.consensus:  # values: the features themselves, head h aggregates its own channel slice
            s_val = s_j if s_raw is None else s_raw.index_select(0, flat_idx).view(p, k, cs)
            v_val = (v if v_raw is None else v_raw).reshape(-1, cv * 3).index_select(0, flat_idx)
            agg_s = torch.bmm(alpha, s_val).view(p, h, h, cs // h).diagonal(dim1=1, dim2=2)
            ds = agg_s.transpose(1, 2).reshape(p, cs)
            agg_v = torch.bmm(alpha, v_val.view(p, k, cv * 3)).view(p, h, h, cv // h * 3)
            dv = agg_v.diagonal(dim1=1, dim2=2).transpose(1, 2).reshape(p, cv, 3)
        else:
            f0 = dk + cs // h
            w_val = self.kv.weight.view(h, f0, cs)[:, dk:]  # (H, C_s / H, C_s)
            b_val = self.kv.bias.view(h, f0)[:, dk:]
            agg_s = torch.bmm(alpha, s_j)  # (P, H, C_s)
            ds = torch.einsum("phc,hfc->phf", agg_s, w_val) + b_val * alpha.sum(-1, keepdim=True)
            ds = ds.reshape(p, cs)
            v_j = v.reshape(-1, cv * 3).index_select(0, flat_idx).view(p, k, cv * 3)
            agg_v = torch.bmm(alpha, v_j).view(p, h, cv, 3)
            dv = torch.einsum("hoc,phcd->phod", self.wv.weight.view(h, cv // h, cv), agg_v).reshape(p, cv, 3)
        ds = ds + self.rbf_out(torch.bmm(alpha, rbf).view(p, -1))
        coef = alpha.repeat_interleave(cv // h, dim=1) * self.bv(rbf).transpose(1, 2)  # (P, C_v, K)
        dv = dv + torch.bmm(coef, rel)  # eq. 17: sum_j alpha_ij b(rbf_ij) (x_j - x_i)
        if self.consensus:
            ds = ds - (s if s_raw is None else s_raw)
            dv = dv - (v if v_raw is None else v_raw)
        return self.out_s(ds), self.out_v(dv)


class SpatioTemporalLayer(nn.Module):
    """Eq. 19 ``h_out = h + f_spatial(h) + f_temporal(h_{1:T})`` then an equivariant gated feed-forward."""

    def __init__(
        self,
        *,
        scalar_dim: int,
        vector_dim: int,
        num_heads: int,
        num_rbf: int,
        rbf_cutoff: float,
        max_frames: int,
        use_temporal: bool,
        feature_attention: bool = True,
        temporal_consensus: bool = True,
    ):
        super().__init__()
        kw = dict(
            scalar_dim=scalar_dim,
            vector_dim=vector_dim,
            num_heads=num_heads,
            num_rbf=num_rbf,
            rbf_cutoff=rbf_cutoff,
            feature_attention=feature_attention,
        )
        self.norm_s, self.norm_v = nn.LayerNorm(scalar_dim), VNNorm(vector_dim)
        self.spatial = EquivariantAttention(**kw)
        self.temporal = (
            EquivariantAttention(**kw, num_offsets=2 * max_frames - 1, consensus=temporal_consensus)
            if use_temporal
            else None
        )
        self.norm_s2, self.norm_v2 = nn.LayerNorm(scalar_dim), VNNorm(vector_dim)
        self.ff_v = VNLinear(vector_dim, vector_dim)
        self.ff_inv = VNLinear(vector_dim, vector_dim)
        self.ff = nn.Sequential(
            nn.Linear(scalar_dim + vector_dim, 2 * scalar_dim),
            nn.GELU(),
            nn.Linear(2 * scalar_dim, scalar_dim + vector_dim),
        )
        self.cs = scalar_dim

    def forward(
        self,
        s: Tensor,
        v: Tensor,
        x: Tensor,
        spatial_idx: Tensor,
        temporal_idx: Tensor | None = None,
        temporal_offset: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        sn, vn = self.norm_s(s), self.norm_v(v)
        ds, dv = self.spatial(sn, vn, x, spatial_idx)
        if self.temporal is not None and temporal_idx is not None:
            ds_t, dv_t = self.temporal(sn, vn, x, temporal_idx, temporal_offset, s_raw=s, v_raw=v)
            ds, dv = ds + ds_t, dv + dv_t
        s, v = s + ds, v + dv  # eq. 19
        sn, vn = self.norm_s2(s), self.norm_v2(v)
        out = self.ff(torch.cat([sn, safe_norm(self.ff_inv(vn))], dim=-1))
        gate = torch.sigmoid(out[:, self.cs :]).unsqueeze(-1)
        return s + out[:, : self.cs], v + gate * self.ff_v(vn)


@dataclass
class WindowGraphs:
    """kNN neighbourhoods of a window; invariant under a rigid motion of the whole window."""

    local: Tensor  # (B, T, N, k) spatial kNN inside each frame, indices into that frame
    spatial: Tensor  # (B*T*N, k) the same as rows of the flattened window
    temporal: Tensor | None  # (B*T*N, T*k_t) the k_t nearest points of every frame (own frame included)
    offset: Tensor | None  # (B*T*N, T*k_t) psi indices t - k + T - 1


def window_graphs(points: Tensor, *, k_spatial: int, k_temporal: int, use_temporal: bool) -> WindowGraphs:
    """Neighbourhoods of a window points (B, T, N, 3) (see :class:`WindowGraphs`)."""
    b, t, n, _ = points.shape
    base = (torch.arange(b * t, device=points.device) * n).view(b, t, 1, 1)
    flat = points.reshape(b * t, n, 3)
    sp = knn(flat, flat, k_spatial).view(b, t, n, -1)
    spatial = (sp + base).reshape(b * t * n, -1)
    if not use_temporal:
        return WindowGraphs(local=sp, spatial=spatial, temporal=None, offset=None)
    kt = min(k_temporal, n)
    cols, offs = [], []
    for ti in range(t):
        row_c, row_o = [], []
        for tk in range(t):
            idx = sp[:, ti, :, :kt] if ti == tk else knn(points[:, ti], points[:, tk], kt)
            row_c.append(idx + base[:, tk])
            row_o.append(torch.full_like(idx, ti - tk + t - 1))
        cols.append(torch.cat(row_c, dim=-1))
        offs.append(torch.cat(row_o, dim=-1))
    temporal = torch.stack(cols, dim=1).reshape(b * t * n, -1)
    offset = torch.stack(offs, dim=1).reshape(b * t * n, -1)
    return WindowGraphs(local=sp, spatial=spatial, temporal=temporal, offset=offset)


class SpatioTemporalEncoder(nn.Module):
    """Shared per-frame geometric encoder (eq. 15) and ``num_layers`` spatio-temporal layers (eq. 16-19).

    points (B, T, N, 3) (already canonical and scaled) -> s (B, T, N, C_s), v (B, T, N, C_v, 3).
    The per-frame encoder is a VN edge convolution on ``[x_j - x_i, x_i]`` (VN-DGCNN) whose invariants
    (norms, inner products) give the scalars. ``point_coords``: the scalars also receive the coordinates
    ``x_i`` themselves. Use it on canonical points only (they are invariant there); on raw points it makes
    the scalars depend on the pose, so this module alone is then no longer equivariant.
    """

    def __init__(
        self,
        *,
        max_frames: int,
        scalar_dim: int = 32,
        vector_dim: int = 8,
        num_layers: int = 2,
        num_heads: int = 4,
        k_neighbors: int = 16,
        k_temporal: int = 8,
        num_rbf: int = 16,
        rbf_cutoff: float = 1.0,
        use_temporal: bool = True,
        feature_attention: bool = True,
        temporal_consensus: bool = True,
        point_coords: bool = False,
    ):
        super().__init__()
        self.k_neighbors, self.k_temporal, self.use_temporal = k_neighbors, k_temporal, use_temporal
        self.point_coords = point_coords
        self.scalar_dim, self.vector_dim = scalar_dim, vector_dim
        self.embed_v = VNEdgeConv(1, vector_dim)
        self.embed_inv = VNInvariant(vector_dim)
        self.embed_s = nn.Linear(self.embed_inv.out_dim + (3 if point_coords else 0), scalar_dim)
        self.layers = nn.ModuleList(
            SpatioTemporalLayer(
                scalar_dim=scalar_dim,
                vector_dim=vector_dim,
                num_heads=num_heads,
                num_rbf=num_rbf,
                rbf_cutoff=rbf_cutoff,
                max_frames=max_frames,
                use_temporal=use_temporal,
                feature_attention=feature_attention,
                temporal_consensus=temporal_consensus,
            )
            for _ in range(num_layers)
        )

    def graphs(self, points: Tensor) -> WindowGraphs:
        """The kNN graphs this encoder uses for points (B, T, N, 3)."""
        return window_graphs(
            points, k_spatial=self.k_neighbors, k_temporal=self.k_temporal, use_temporal=self.use_temporal
        )

    def forward(self, points: Tensor, graphs: WindowGraphs | None = None) -> tuple[Tensor, Tensor]:
        """points (B, T, N, 3); ``graphs`` may be computed on any rigid motion of the same window."""
        b, t, n, _ = points.shape
        g = self.graphs(points) if graphs is None else graphs
        x = points.reshape(b * t * n, 3)
        v = self.embed_v(x.view(b * t, n, 1, 3), g.local.reshape(b * t, n, -1))
        v = v.reshape(b * t * n, self.vector_dim, 3)
        inv = self.embed_inv(v)
        s = self.embed_s(torch.cat([inv, x], dim=-1) if self.point_coords else inv)
        for layer in self.layers:
            s, v = layer(s, v, x, g.spatial, g.temporal, g.offset)
        return s.view(b, t, n, -1), v.view(b, t, n, self.vector_dim, 3)
