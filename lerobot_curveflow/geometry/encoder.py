"""The CurveFlow observation encoder: canonical frame (eqs. 8-13) + point backbone (eqs. 14-19 or DP3-style).

``CurveFlowEncoder(points (B, m, N, 3), state (B, m, S)) -> EncoderOutput(cond (B, C), frame)``.
One :class:`CanonicalFrame` ``T_t = (R, o)`` is defined for the whole window, the state and, in the policy,
the action chunk. Its origin is the first ``position`` slice of the LATEST state (``canonical_origin="state"``:
the gripper on Fetch and Kinova) or the centroid of the latest cloud (``"centroid"``, eq. 12); its rotation
comes from the canonicaliser on the latest frame or on every frame of the window (``canonical_window``),
on ``canonical_num_points`` points of each cloud spread over all distances from the origin (every
(N // k)-th point by distance: an equivariant, order-free choice), or, with ``canonical_network="state"``,
from the horizontal direction between the latest state's first two position slices, or, with one
position slice, from the horizontal part of the latest state's first rotation6d slice's first column (the
gripper's own yaw; no network either way).
With ``use_canonical`` every entry of ``cond`` is invariant under a rigid motion (of the chosen group) of the
inputs, whatever the backbone does with the canonical coordinates: that is what canonicalisation buys.

Backbones, same interface: ``encoder_type="equivariant"`` (the paper's spatio-temporal transformer; with
``point_coords`` its scalar channel also receives the canonical coordinates, and it pools scalars by mean
and max, so where things are survives pooling) and ``"dp3"`` (DP3-style per-point MLP + max-pool per frame).
Ablations: ``use_temporal=False`` (the transformer's per-frame layers only; the DP3-style backbone has no
temporal layers, it concatenates the frames' features, so the flag is refused there), ``use_canonical=False``
(identity rotation at the same origin: translation-equivariant only).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from lerobot_curveflow.constants import OBS_POINTS, OBS_STATE
from lerobot_curveflow.geometry.canonical import CANONICAL_NETWORKS, Canonicalizer
from lerobot_curveflow.geometry.frame import CanonicalFrame
from lerobot_curveflow.geometry.layout import parse_layout
from lerobot_curveflow.geometry.rotations import yaw_frame
from lerobot_curveflow.geometry.transformer import SpatioTemporalEncoder
from lerobot_curveflow.geometry.vn_layers import VNInvariant

ENCODER_TYPES = ("equivariant", "dp3")
TEMPORAL_NEEDS_TRANSFORMER = (
    "use_temporal=False switches off the equivariant transformer's temporal layers, but encoder_type={encoder_type!r} "
    "has none (it concatenates the window's frames), so the flag would change nothing. Leave use_temporal true (a "
    "saved checkpoint of this encoder with use_temporal false has the same weights: set it true to load it); for a "
    "one-frame policy train with n_obs_steps=1 (and drop_n_last_frames one larger); for the temporal ablation use "
    "encoder_type='equivariant'."
)
# The frame's origin: the state's first position slice, the latest cloud's centroid (eq. 12), or "base": the
# points' own frame's origin (the robot base, or the camera without an extrinsic), fixed: what a joint-space
# arm needs, whose actions do not move with the scene.
CANONICAL_ORIGINS = ("state", "centroid", "base")
# Where the frame's rotation comes from: an equivariant network on the cloud (canonical.py), or "state": the
# yaw of the direction from the state's first to its second position slice (Fetch: gripper -> goal;
# Meta-World: end-effector -> finger pad) or, with one position slice, of the state's tool rotation (Kinova),
# with no network (exact and equivariant; SO(2) only).
FRAME_NETWORKS = (*CANONICAL_NETWORKS, "state")


@dataclass
class EncoderOutput:
    cond: Tensor  # (B, C) invariant conditioning vector (pooled point features + canonical state, per frame)
    frame: CanonicalFrame  # T_t of the window (identity rotation when canonical is off)

    @property
    def rotation(self) -> Tensor:  # (B, 3, 3)
        return self.frame.rotation

    @property
    def origin(self) -> Tensor:  # (B, 3)
        return self.frame.origin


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


def _subsample_by_distance(points: Tensor, origin: Tensor, k: int) -> Tensor:
    """k of the N points of each cloud (B, m, N, 3) -> (B, m, k, 3): every (N // k)-th point in the order of
    distance from ``origin`` (B, 3). Distances are invariant, so the choice is equivariant under rigid
    motions and does not depend on the order of the points (up to exact ties)."""
    dist = (points - origin.to(points.dtype)[:, None, None]).square().sum(-1)  # (B, m, N)
    order = dist.argsort(dim=-1)[..., :: points.shape[2] // k][..., :k]
    return torch.gather(points, 2, order.unsqueeze(-1).expand(*order.shape, 3))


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
        canonical_origin: str = "centroid",
        canonical_network: str = "dgcnn",
        canonical_window: bool = False,
        canonical_num_points: int | None = None,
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
        point_coords: bool = False,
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
        if not use_temporal and encoder_type != "equivariant":
            raise ValueError(TEMPORAL_NEEDS_TRANSFORMER.format(encoder_type=encoder_type))
        if not position_scale > 0:
            raise ValueError(f"position_scale must be > 0, got {position_scale}")
        self.n_obs_steps, self.state_dim = n_obs_steps, state_dim
        self.state_slices = parse_layout(state_layout, size=state_dim, name="state_layout")
        if canonical_origin not in CANONICAL_ORIGINS:
            raise ValueError(f"canonical_origin must be one of {CANONICAL_ORIGINS}, got {canonical_origin!r}")
        positions = [sl for sl in self.state_slices if sl.kind == "position"]
        if canonical_origin == "state" and not positions:
            raise ValueError(
                f"canonical_origin='state' needs a 'position:3' slice in state_layout {list(state_layout)}"
            )
        self.canonical_origin, self.canonical_window = canonical_origin, bool(canonical_window)
        if canonical_num_points is not None and canonical_num_points < 1:
            raise ValueError(f"canonical_num_points must be >= 1 or None, got {canonical_num_points}")
        self.canonical_num_points = canonical_num_points
        self._origin_slice = positions[0] if positions else None
        self.encoder_type, self.use_temporal, self.use_canonical = encoder_type, use_temporal, use_canonical
        self.position_scale = float(position_scale)
        if canonical_network not in FRAME_NETWORKS:
            raise ValueError(f"canonical_network must be one of {FRAME_NETWORKS}, got {canonical_network!r}")
        self._direction = None  # (from, to) position slices of a state-defined yaw
        self._heading_rotation = None  # or the rotation6d slice whose first column gives it
        rotations = [sl for sl in self.state_slices if sl.kind == "rotation6d"]
        if use_canonical and canonical_network == "state":
            if canonical_group != "so2" or (len(positions) < 2 and not rotations):
                raise ValueError(
                    "canonical_network='state' needs canonical_group='so2' and two 'position:3' slices or a "
                    f"'rotation6d:6' slice in state_layout (got group {canonical_group!r}, layout "
                    f"{list(state_layout)})"
                )
            if len(positions) >= 2:
                self._direction = (positions[0], positions[1])
            else:
                self._heading_rotation = rotations[0]
        self.canonicalizer = (
            Canonicalizer(
                group=canonical_group,
                network=canonical_network,
                hidden_channels=canonical_channels,
                num_layers=canonical_layers,
                k_neighbors=k_neighbors,
            )
            if use_canonical and self._direction is None and self._heading_rotation is None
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
                point_coords=point_coords,
            )
            self.pool_inv = VNInvariant(vector_dim)
            per_frame = 2 * scalar_dim + self.pool_inv.out_dim + 3 * vector_dim
        else:
            self.backbone = DP3Encoder(channels=dp3_channels, out_channels=dp3_out_channels)
            per_frame = dp3_out_channels
        self.out_dim = n_obs_steps * (per_frame + state_dim)

    def _validate(self, points: Tensor, state: Tensor) -> None:
        """Shape contracts only: values are checked once where data enters (``validation.py``)."""
        if points.dim() != 4 or points.shape[-1] != 3:
            raise ValueError(f"{OBS_POINTS} must be (B, m, N, 3), got shape {tuple(points.shape)}")
        b, m, n, _ = points.shape
        if m != self.n_obs_steps:
            raise ValueError(f"{OBS_POINTS} has m={m} frames but n_obs_steps={self.n_obs_steps}")
        if n == 0:
            raise ValueError(f"{OBS_POINTS} is empty (N = 0 points per frame)")
        if state.shape != (b, m, self.state_dim):
            raise ValueError(
                f"{OBS_STATE} must be (B, m, S) = ({b}, {m}, {self.state_dim}), got {tuple(state.shape)}"
            )

    def canonical_frame(self, points: Tensor, state: Tensor, idx: Tensor | None = None) -> CanonicalFrame:
        """The window's frame from points (B, m, N, 3) and state (B, m, S) (base frame).

        ``idx``: the latest frame's kNN graph, reused by a ``"dgcnn"`` canonicaliser on that frame alone.
        """
        b, m, n, _ = points.shape
        if self.canonical_origin == "state":
            sl = self._origin_slice
            origin = state[:, -1, sl.start : sl.stop]
        elif self.canonical_origin == "base":
            origin = points.new_zeros(b, 3)
        else:
            origin = points[:, -1].mean(dim=1)
        if self._direction is not None:
            start, stop = self._direction
            heading = state[:, -1, stop.start : stop.stop] - state[:, -1, start.start : start.stop]
            return CanonicalFrame(rotation=yaw_frame(heading), origin=origin, scale=self.position_scale)
        if self._heading_rotation is not None:
            # The gripper's own yaw: its tool frame's x axis (first column) on the floor, its y axis where x is vertical.
            sl = self._heading_rotation
            rot6 = state[:, -1, sl.start : sl.stop]
            rotation = yaw_frame(rot6[:, 0:3], rot6[:, 3:6])
            return CanonicalFrame(rotation=rotation, origin=origin, scale=self.position_scale)
        if self.canonicalizer is None:
            return CanonicalFrame.translation(origin, scale=self.position_scale)
        k = n if self.canonical_num_points is None else min(n, self.canonical_num_points)
        sub = points if k == n else _subsample_by_distance(points, origin, k)
        cloud = sub.reshape(b, m * k, 3) if self.canonical_window and m > 1 else sub[:, -1]
        reuse = idx if (cloud.shape[1] == n and k == n) else None
        rot, origin = self.canonicalizer(cloud, reuse, origin=origin.to(points.dtype))
        return CanonicalFrame(rotation=rot, origin=origin, scale=self.position_scale)

    def forward(self, points: Tensor, state: Tensor) -> EncoderOutput:
        """points (B, m, N, 3), state (B, m, S) -> EncoderOutput."""
        self._validate(points, state)
        b = points.shape[0]
        graphs = self.backbone.graphs(points) if self.encoder_type == "equivariant" else None
        frame = self.canonical_frame(points, state, None if graphs is None else graphs.local[:, -1])
        pts = frame.points_to_canonical(points)  # eq. 12, in units of position_scale
        state_cn = frame.to_canonical(state, self.state_slices)  # eq. 13
        if self.encoder_type == "equivariant":
            s, v = self.backbone(pts, graphs)
            pooled_v = v.mean(dim=2)  # (B, m, C_v, 3)
            feats = torch.cat(
                [s.mean(dim=2), s.amax(dim=2), self.pool_inv(pooled_v), pooled_v.flatten(-2)], dim=-1
            )
        else:
            feats = self.backbone(pts)
        cond = torch.cat([feats, state_cn], dim=-1).reshape(b, -1)
        return EncoderOutput(cond=cond, frame=frame)
