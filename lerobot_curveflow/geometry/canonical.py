"""The canonicaliser (eq. 8-13): a VN-DGCNN that maps a point cloud to its canonical frame ``(R, origin)``.

``origin`` is the centroid of the cloud (eq. 12); an SO(3)-equivariant vector-neuron network on the
centred cloud outputs two vectors ``r1, r2`` and Gram-Schmidt (eq. 11) makes ``R`` in SO(3). Then
``x_cn = R^T (x - origin)`` is invariant to any rigid motion of the input: ``R(g x) = R_g R(x)``.

The policy calls it on the LATEST frame of the observation window; that frame defines ``T_t = (R, origin)``
for the whole window, the state and the action chunk.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lerobot_curveflow.geometry.rotations import gram_schmidt, yaw_frame
from lerobot_curveflow.geometry.vn_layers import VNEdgeConv, VNLinear, VNLinearLeakyReLU, knn

CANONICAL_GROUPS = ("se3", "so2")


class Canonicalizer(nn.Module):
    """Estimate ``(R, origin)`` of a cloud. points (B, N, 3) -> rotation (B, 3, 3), origin (B, 3).

    ``group="se3"``: full rotation (Gram-Schmidt of two VN output vectors). ``group="so2"``: rotation about
    the gravity axis ``+z`` only (the horizontal part of the first VN vector), for tabletop tasks.
    """

    def __init__(
        self,
        *,
        group: str = "se3",
        hidden_channels: int = 32,
        num_layers: int = 2,
        k_neighbors: int = 16,
    ):
        super().__init__()
        if group not in CANONICAL_GROUPS:
            raise ValueError(f"canonical_group must be one of {CANONICAL_GROUPS}, got {group!r}")
        if num_layers < 1:
            raise ValueError(f"num_layers must be >= 1, got {num_layers}")
        self.group = group
        self.k_neighbors = k_neighbors
        chans = [1] + [hidden_channels] * num_layers
        self.convs = nn.ModuleList(VNEdgeConv(a, b) for a, b in zip(chans[:-1], chans[1:]))
        self.mix = VNLinearLeakyReLU(2 * hidden_channels, hidden_channels)
        self.head = VNLinear(hidden_channels, 2)

    def vectors(self, centred: Tensor, idx: Tensor | None = None) -> Tensor:
        """The two equivariant vectors ``(r1, r2)`` (B, 2, 3) of a centred cloud (B, N, 3)."""
        idx = knn(centred, centred, self.k_neighbors) if idx is None else idx[..., : self.k_neighbors]
        v = centred.unsqueeze(-2)  # (B, N, 1, 3)
        for conv in self.convs:
            v = conv(v, idx)
        glob = v.mean(dim=1, keepdim=True).expand_as(v)
        v = self.mix(torch.cat([v, glob], dim=-2)).mean(dim=1)  # (B, C, 3)
        return self.head(v)

    def forward(self, points: Tensor, idx: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Eq. 11-12: points (B, N, 3) -> (R (B, 3, 3), origin (B, 3)).

        ``idx`` (B, N, >= k): an optional precomputed kNN graph of the same cloud (sorted by distance).
        """
        if points.dim() != 3 or points.shape[-1] != 3:
            raise ValueError(f"Canonicalizer expects points (B, N, 3), got {tuple(points.shape)}")
        if points.shape[1] == 0:
            raise ValueError("Canonicalizer: the point cloud is empty (N = 0)")
        origin = points.mean(dim=1)
        r = self.vectors(points - origin.unsqueeze(1), idx)
        if self.group == "se3":
            rot = gram_schmidt(r[:, 0], r[:, 1])
        else:
            rot = yaw_frame(r[:, 0], r[:, 1])
        return rot, origin
