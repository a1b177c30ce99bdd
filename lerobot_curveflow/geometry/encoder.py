"""The CurveFlow observation encoder: canonical frame (eq. 8-13) + spatio-temporal transformer (eq. 14-19).

``CurveFlowEncoder(points (B, m, N, 3), state (B, m, S)) -> EncoderOutput(cond (B, C), rotation, origin)``.
The LATEST frame of the window defines ``T_t = (R, origin)`` (origin = its centroid) for the whole window,
the state and, in the policy, the action chunk (``to_canonical`` / ``from_canonical`` of ``layout.py``).
With ``use_canonical`` every entry of ``cond`` is invariant under a rigid motion of the inputs.

Ablations with the same interface: ``use_temporal=False`` (per-frame layers only), ``use_canonical=False``
(the paper's non-canonical variant: identity frame, zero origin) and ``encoder_type="dp3"`` (DP3-style
per-point MLP + max-pool on the same, optionally canonical, points).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from lerobot_curveflow.geometry.canonical import Canonicalizer
from lerobot_curveflow.geometry.layout import parse_layout, position_mask, to_canonical
from lerobot_curveflow.geometry.transformer import SpatioTemporalEncoder
from lerobot_curveflow.geometry.vn_layers import VNInvariant

ENCODER_TYPES = ("equivariant", "dp3")


@dataclass
class EncoderOutput:
    cond: (
        Tensor  # (B, C) invariant conditioning vector (pooled scalars + vector invariants + canonical state)
    )
    rotation: Tensor  # (B, 3, 3) canonical frame rotation R (identity when canonical is off)
    origin: Tensor  # (B, 3) canonical frame origin (centroid of the LATEST frame; zeros when canonical off)


class DP3Encoder(nn.Module):
    """DP3-style baseline: per-point MLP with LayerNorm + ReLU, max-pool over points, linear projection.

    points (B, T, N, 3) -> (B, T, out_channels).
    """

    def __init__(self, *, channels: Sequence[int] = (64, 128, 256), out_channels: int = 64):
        super().__init__()
        layers: list[nn.Module] = []
        prev = 3
        for c in channels:
            layers += [nn.Linear(prev, c), nn.LayerNorm(c), nn.ReLU()]
            prev = c
        self.mlp = nn.Sequential(*layers)
        self.proj = nn.Sequential(nn.Linear(prev, out_channels), nn.LayerNorm(out_channels))
        self.out_channels = out_channels

    def forward(self, points: Tensor) -> Tensor:
        return self.proj(self.mlp(points).amax(dim=-2))


def _check_finite(x: Tensor, name: str) -> None:
    bad = ~torch.isfinite(x)
    if bool(bad.any()):
        n_nan, n_inf = int(torch.isnan(x).sum()), int(torch.isinf(x).sum())
        raise ValueError(f"{name} contains {n_nan} NaN and {n_inf} inf values (shape {tuple(x.shape)})")


class CurveFlowEncoder(nn.Module):
    """Observation encoder of CurveFlow. See the module docstring; ``out_dim`` is the size of ``cond``."""

    def __init__(
        self,
        *,
        n_obs_steps: int,
        state_dim: int,
        state_layout: Sequence[str],
        encoder_type: str = "equivariant",
        use_temporal: bool = True,
        use_canonical: bool = True,
        canonical_group: str = "se3",
        position_scale: float = 1.0,
        scalar_dim: int = 32,
        vector_dim: int = 8,
        num_layers: int = 2,
        num_heads: int = 2,
        k_neighbors: int = 16,
        k_temporal: int = 4,
        num_rbf: int = 8,
        rbf_cutoff: float = 1.0,
        feature_attention: bool = True,
        temporal_consensus: bool = True,
        canonical_channels: int = 16,
        canonical_layers: int = 2,
        dp3_channels: Sequence[int] = (64, 128, 256),
        dp3_out_channels: int = 64,
    ):
        super().__init__()
        if encoder_type not in ENCODER_TYPES:
            raise ValueError(f"encoder_type must be one of {ENCODER_TYPES}, got {encoder_type!r}")
        if n_obs_steps < 1:
            raise ValueError(f"n_obs_steps must be >= 1, got {n_obs_steps}")
        if not position_scale > 0:
            raise ValueError(f"position_scale must be > 0, got {position_scale}")
        self.n_obs_steps, self.state_dim = n_obs_steps, state_dim
        self.state_slices = parse_layout(state_layout, size=state_dim, name="state_layout")
        self.encoder_type, self.use_temporal, self.use_canonical = encoder_type, use_temporal, use_canonical
        self.position_scale = float(position_scale)
        self.register_buffer("_pos_mask", position_mask(self.state_slices), persistent=False)
        self.canonicalizer = (
            Canonicalizer(
                group=canonical_group,
                hidden_channels=canonical_channels,
                num_layers=canonical_layers,
                k_neighbors=k_neighbors,
            )
            if use_canonical
            else None
        )
        if encoder_type == "equivariant":
            self.backbone = SpatioTemporalEncoder(
                max_frames=n_obs_steps,
                scalar_dim=scalar_dim,
                vector_dim=vector_dim,
                num_layers=num_layers,
                num_heads=num_heads,
                k_neighbors=k_neighbors,
                k_temporal=k_temporal,
                num_rbf=num_rbf,
                rbf_cutoff=rbf_cutoff,
                use_temporal=use_temporal,
                feature_attention=feature_attention,
                temporal_consensus=temporal_consensus,
            )
            self.pool_inv = VNInvariant(vector_dim)
            per_frame = 2 * scalar_dim + self.pool_inv.out_dim + 3 * vector_dim
        else:
            self.backbone = DP3Encoder(channels=dp3_channels, out_channels=dp3_out_channels)
            per_frame = dp3_out_channels
        self.out_dim = n_obs_steps * (per_frame + state_dim)

    def _validate(self, points: Tensor, state: Tensor) -> None:
        if points.dim() != 4 or points.shape[-1] != 3:
            raise ValueError(f"observation.points must be (B, m, N, 3), got shape {tuple(points.shape)}")
        b, m, n, _ = points.shape
        if m != self.n_obs_steps:
            raise ValueError(f"observation.points has m={m} frames but n_obs_steps={self.n_obs_steps}")
        if n == 0:
            raise ValueError("observation.points is empty (N = 0 points per frame)")
        if state.shape != (b, m, self.state_dim):
            raise ValueError(
                f"observation.state must be (B, m, S) = ({b}, {m}, {self.state_dim}), got {tuple(state.shape)}"
            )
        _check_finite(points, "observation.points")
        _check_finite(state, "observation.state")

    def canonical_frame(self, points: Tensor, idx: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """(R (B, 3, 3), origin (B, 3)) from the LATEST frame of points (B, m, N, 3)."""
        if self.canonicalizer is None:
            b = points.shape[0]
            eye = torch.eye(3, dtype=points.dtype, device=points.device).expand(b, 3, 3)
            return eye, points.new_zeros(b, 3)
        return self.canonicalizer(points[:, -1], idx)

    def forward(self, points: Tensor, state: Tensor) -> EncoderOutput:
        """points (B, m, N, 3), state (B, m, S) -> EncoderOutput."""
        self._validate(points, state)
        b, m, n, _ = points.shape
        graphs = self.backbone.graphs(points) if self.encoder_type == "equivariant" else None
        rot, origin = self.canonical_frame(points, None if graphs is None else graphs.local[:, -1])
        pts = (points - origin.view(b, 1, 1, 3)) @ rot.view(b, 1, 3, 3)  # rows: R^T (x - o), eq. 12
        pts = pts / self.position_scale
        state_cn = to_canonical(state, self.state_slices, rotation=rot, origin=origin)
        scale = torch.where(self._pos_mask, 1.0 / self.position_scale, 1.0).to(state_cn.dtype)
        state_cn = state_cn * scale
        if self.encoder_type == "equivariant":
            s, v = self.backbone(pts, graphs)
            pooled_v = v.mean(dim=2)  # (B, m, C_v, 3)
            feats = torch.cat(
                [s.mean(dim=2), s.amax(dim=2), self.pool_inv(pooled_v), pooled_v.flatten(-2)], dim=-1
            )
        else:
            feats = self.backbone(pts)
        cond = torch.cat([feats, state_cn], dim=-1).reshape(b, -1)
        return EncoderOutput(cond=cond, rotation=rot, origin=origin)
