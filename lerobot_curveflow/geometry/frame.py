"""The canonical frame ``T_t = (R, o)`` with its length unit, as one object (eqs. 12-13).

Base -> canonical: a point ``x`` becomes ``R^T (x - o) / scale``; state and action vectors follow their
geometric layout (``layout.py``): position slices as points, vectors ``R^T v`` (and ``/ scale`` when they are
lengths: not here, vector slices of actions are normalised by the processor), rotation6d ``R^T M``,
scalars unchanged. Canonical -> base is the exact inverse. Every map between the two frames in the
policy goes through this class, so points, state and actions cannot disagree about the frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import torch
from torch import Tensor

from lerobot_curveflow.geometry.layout import LayoutSlice, from_canonical, position_mask, to_canonical


@lru_cache(maxsize=64)
def _units(layout: tuple[LayoutSlice, ...], scale: float) -> Tensor:
    """(D,) float64: ``scale`` on position slices, 1 elsewhere (the length unit of each entry)."""
    return torch.where(position_mask(layout), scale, 1.0).to(torch.float64)


@dataclass
class CanonicalFrame:
    """``rotation`` (B, 3, 3) in SO(3), ``origin`` (B, 3) in the base frame, ``scale`` metres per unit."""

    rotation: Tensor
    origin: Tensor
    scale: float = 1.0

    def __post_init__(self) -> None:
        b = self.rotation.shape[0]
        if self.rotation.shape != (b, 3, 3) or self.origin.shape != (b, 3):
            raise ValueError(
                f"CanonicalFrame needs rotation (B, 3, 3) and origin (B, 3); got {tuple(self.rotation.shape)} "
                f"and {tuple(self.origin.shape)}"
            )
        if not self.scale > 0:
            raise ValueError(f"scale must be > 0, got {self.scale}")

    @classmethod
    def translation(cls, origin: Tensor, *, scale: float = 1.0) -> CanonicalFrame:
        """A frame with the identity rotation at ``origin`` (B, 3) (the non-canonical variant)."""
        eye = torch.eye(3, dtype=origin.dtype, device=origin.device).expand(origin.shape[0], 3, 3)
        return cls(rotation=eye, origin=origin, scale=scale)

    @property
    def batch_size(self) -> int:
        return self.rotation.shape[0]

    # --- points --------------------------------------------------------------------------------------
    def points_to_canonical(self, points: Tensor) -> Tensor:
        """points (B, ..., 3) in the base frame -> ``R^T (x - o) / scale``, same shape."""
        flat = points.reshape(self.batch_size, -1, 3) - self.origin.to(points.dtype).unsqueeze(1)
        # Rows: (x - o)^T R = (R^T (x - o))^T.
        return (flat @ self.rotation.to(points.dtype) / self.scale).reshape(points.shape)

    def points_from_canonical(self, points_cn: Tensor) -> Tensor:
        """Exact inverse of :meth:`points_to_canonical`: ``R (scale x) + o``."""
        flat = points_cn.reshape(self.batch_size, -1, 3) * self.scale
        out = flat @ self.rotation.to(points_cn.dtype).transpose(-1, -2) + self.origin.to(
            points_cn.dtype
        ).unsqueeze(1)
        return out.reshape(points_cn.shape)

    # --- layout vectors (state, actions) -------------------------------------------------------------
    def _unit(self, layout: Sequence[LayoutSlice], like: Tensor) -> Tensor:
        return _units(tuple(layout), self.scale).to(device=like.device, dtype=like.dtype)

    def to_canonical(self, x: Tensor, layout: Sequence[LayoutSlice]) -> Tensor:
        """x (B, ..., D) in the base frame -> canonical (eq. 13); position slices also ``/ scale``."""
        cn = to_canonical(x, layout, rotation=self.rotation, origin=self.origin)
        return cn / self._unit(layout, cn)

    def from_canonical(self, x_cn: Tensor, layout: Sequence[LayoutSlice]) -> Tensor:
        """Exact inverse of :meth:`to_canonical` (how predicted actions return to the base frame)."""
        return from_canonical(
            x_cn * self._unit(layout, x_cn), layout, rotation=self.rotation, origin=self.origin
        )
