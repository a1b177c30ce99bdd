"""The canonicaliser (eqs. 8-13): an SO(3)-equivariant network that maps a cloud to its frame ``(R, o)``.

Eq. 12: ``o`` is the centroid of the cloud in the paper; here it may also be given (the policy uses the
gripper, a ``position`` slice of the state: exact, equivariant, and not dragged around by the arm's shape).
An SO(3)-equivariant vector-neuron network on the centred cloud ``x - o`` outputs two vectors ``r1, r2``;
Gram-Schmidt (eq. 11) makes ``R`` in SO(3) (``group="se3"``), or the horizontal part of ``r1`` makes a yaw
about gravity (``group="so2"``, the group of a fixed-base arm on a table). Then ``R^T (x - o)`` is invariant
to any rigid motion of the input (of the group): ``R(g x) = R_g R(x)``.

Conditioning. The vectors are means over points of equivariant per-point features. About the centroid, the
first layer's features cancel in that mean (the mean of ``x - o`` is exactly zero), so ``r1, r2`` come out
small and nearly parallel, and Gram-Schmidt amplifies rounding and small shape changes into large frame
changes. About an origin that is not the centroid, the mean of ``x - o`` is a large, slowly varying vector;
the network also receives it as an extra channel, so the pooled vectors are dominated by it at initialisation.
Both networks pool over every point they are given: pass the whole observation window to define the frame
by all of its frames.

Networks: ``"pointnet"`` (per-point VN layers with a global-mean channel; no neighbour graph, cheap) or
``"dgcnn"`` (VN edge convolutions on a kNN graph, as VN-DGCNN).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lerobot_curveflow.geometry.rotations import gram_schmidt, safe_norm, yaw_frame
from lerobot_curveflow.geometry.vn_layers import VNEdgeConv, VNLinear, VNLinearLeakyReLU, knn

CANONICAL_GROUPS = ("se3", "so2")
CANONICAL_NETWORKS = ("pointnet", "dgcnn")


class Canonicalizer(nn.Module):
    """Estimate ``(R, origin)`` of a cloud. points (B, N, 3) -> rotation (B, 3, 3), origin (B, 3)."""

    def __init__(
        self,
        *,
        group: str = "se3",
        network: str = "dgcnn",
        hidden_channels: int = 32,
        num_layers: int = 2,
        k_neighbors: int = 16,
    ):
        super().__init__()
        if group not in CANONICAL_GROUPS:
            raise ValueError(f"canonical_group must be one of {CANONICAL_GROUPS}, got {group!r}")
        if network not in CANONICAL_NETWORKS:
            raise ValueError(f"canonical_network must be one of {CANONICAL_NETWORKS}, got {network!r}")
        if num_layers < 1:
            raise ValueError(f"num_layers must be >= 1, got {num_layers}")
        self.group, self.network = group, network
        self.k_neighbors = k_neighbors
        if network == "dgcnn":
            chans = [1] + [hidden_channels] * num_layers
            self.convs = nn.ModuleList(VNEdgeConv(a, b) for a, b in zip(chans[:-1], chans[1:]))
        else:
            # Per point: x - o, x - m and (|x - m| / rms) (x - m), m the cloud's mean (see `vectors`).
            chans = [3] + [hidden_channels] * num_layers
            # Each layer sees its input and the input's mean over the cloud (2 C_in channels).
            self.convs = nn.ModuleList(VNLinearLeakyReLU(2 * a, b) for a, b in zip(chans[:-1], chans[1:]))
        self.mix = VNLinearLeakyReLU(2 * hidden_channels, hidden_channels)
        # +1: the mean of the centred cloud itself, a direct equivariant channel. At initialisation r1 is that
        # mean plus a small learned part (the learned features are rescaled by 0.1), so the frame starts as
        # steady as the mean is (see the module docstring); r2 starts from the learned features.
        self.head = VNLinear(hidden_channels + 1, 2)
        with torch.no_grad():
            self.head.weight[0, :-1] *= 0.1
            self.head.weight[:, -1] = torch.tensor([1.0, 0.0])

    def vectors(self, centred: Tensor, idx: Tensor | None = None) -> Tensor:
        """The two equivariant vectors ``(r1, r2)`` (B, 2, 3) of a cloud (B, N, 3) about its origin."""
        if self.network == "dgcnn":
            v = centred.unsqueeze(-2)  # (B, N, 1, 3)
            idx = knn(centred, centred, self.k_neighbors) if idx is None else idx[..., : self.k_neighbors]
            for conv in self.convs:
                v = conv(v, idx)
        else:
            # A single vector channel per point would keep every VN feature parallel to x - o (the VN
            # nonlinearity then acts as a fixed scalar), and its mean about the centroid is exactly 0. The
            # offset from the cloud's mean and its radius-weighted copy make the features nonlinear in x.
            about_mean = centred - centred.mean(dim=1, keepdim=True)
            radius = safe_norm(about_mean, keepdim=True)  # floored: finite gradients at coincident points
            rms = radius.square().mean(dim=1, keepdim=True).sqrt().clamp_min(torch.finfo(centred.dtype).eps)
            v = torch.stack([centred, about_mean, about_mean * (radius / rms)], dim=-2)  # (B, N, 3, 3)
            for layer in self.convs:
                v = layer(torch.cat([v, v.mean(dim=1, keepdim=True).expand_as(v)], dim=-2))
        glob = v.mean(dim=1, keepdim=True).expand_as(v)
        v = self.mix(torch.cat([v, glob], dim=-2)).mean(dim=1)  # (B, C, 3)
        return self.head(torch.cat([v, centred.mean(dim=1, keepdim=True)], dim=-2))

    def forward(
        self, points: Tensor, idx: Tensor | None = None, *, origin: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Eqs. 11-12: points (B, N, 3) -> (R (B, 3, 3), origin (B, 3)).

        ``origin`` (B, 3): the frame's origin (default: the centroid, eq. 12). ``idx`` (B, N, >= k): an
        optional precomputed kNN graph of the same cloud (``"dgcnn"`` only; sorted by distance).
        """
        if points.dim() != 3 or points.shape[-1] != 3:
            raise ValueError(f"Canonicalizer expects points (B, N, 3), got {tuple(points.shape)}")
        if points.shape[1] == 0:
            raise ValueError("Canonicalizer: the point cloud is empty (N = 0)")
        if origin is None:
            origin = points.mean(dim=1)
        elif origin.shape != (points.shape[0], 3):
            raise ValueError(f"origin must be (B, 3) = ({points.shape[0]}, 3), got {tuple(origin.shape)}")
        r = self.vectors(points - origin.unsqueeze(1), idx)
        if self.group == "se3":
            rot = gram_schmidt(r[:, 0], r[:, 1])
        else:
            rot = yaw_frame(r[:, 0], r[:, 1])
        return rot, origin
