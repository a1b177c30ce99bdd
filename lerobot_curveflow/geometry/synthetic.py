"""Synthetic tabletop point-cloud windows for the encoder's tests, robustness checks and benchmark."""

from __future__ import annotations

import torch
from torch import Tensor


def _box_surface(n: int, half: Tensor, centre: Tensor, gen: torch.Generator, dtype: torch.dtype) -> Tensor:
    """n points on the surface of an axis-aligned box (half extents ``half`` (3,), centre (3,))."""
    u = torch.rand(n, 3, generator=gen, dtype=dtype) * 2 - 1
    face = torch.randint(0, 3, (n,), generator=gen)
    sign = torch.where(torch.rand(n, generator=gen) < 0.5, -1.0, 1.0).to(dtype)
    u[torch.arange(n), face] = sign
    return u * half + centre


def tabletop_window(
    *,
    batch: int,
    frames: int,
    points: int,
    generator: torch.Generator,
    dtype: torch.dtype = torch.float64,
    motion: float = 0.02,
) -> Tensor:
    """(batch, frames, points, 3) windows: a table patch and two boxes, one box moving ``motion`` m a frame.

    Sizes in metres (scene about 0.6 m across); every frame samples its points afresh.
    """
    out = torch.empty(batch, frames, points, 3, dtype=dtype)
    n_table = points // 2
    n_box = (points - n_table) // 2
    n_last = points - n_table - n_box
    for b in range(batch):
        half = [torch.rand(3, generator=generator, dtype=dtype) * 0.06 + 0.03 for _ in range(2)]
        ctr = [torch.cat([torch.rand(2, generator=generator, dtype=dtype) * 0.4 - 0.2, h[2:]]) for h in half]
        step = torch.randn(3, generator=generator, dtype=dtype)
        step[2] = 0
        step = step / step.norm() * motion
        for t in range(frames):
            table = torch.rand(n_table, 3, generator=generator, dtype=dtype) * torch.tensor(
                [0.6, 0.4, 0.0], dtype=dtype
            ) - torch.tensor([0.3, 0.2, 0.0], dtype=dtype)
            moved = ctr[0] + step * (t - frames + 1)
            out[b, t] = torch.cat(
                [
                    table,
                    _box_surface(n_box, half[0], moved, generator, dtype),
                    _box_surface(n_last, half[1], ctr[1], generator, dtype),
                ]
            )
    return out
