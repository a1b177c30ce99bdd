"""Sensitivity of the conditioning vector to a perturbation of ONE frame of the window (paper Table III).

``sensitivity = mean_b |c(perturbed_b) - c(clean_b)| / mean_{a != b} |c(clean_a) - c(clean_b)|``: how far
the perturbation moves ``c``, measured in units of how far ``c`` moves between different scenes. Scale-free,
so encoders of different widths and ablations can be compared side by side.
"""

from __future__ import annotations

import torch
from torch import Tensor

from lerobot_curveflow.geometry.encoder import CurveFlowEncoder


def perturb_frame(
    points: Tensor,
    *,
    frame: int,
    kind: str,
    generator: torch.Generator,
    noise_std: float = 0.01,
    drop: float = 0.3,
) -> Tensor:
    """Copy of points (B, m, N, 3) with ONE frame perturbed: ``"noise"`` adds Gaussian noise (std in metres),
    ``"drop"`` removes ``drop`` of its points and refills by repeating kept ones (the padding convention)."""
    out = points.clone()
    b, _, n, _ = points.shape
    if kind == "noise":
        out[:, frame] += noise_std * torch.randn(b, n, 3, generator=generator, dtype=points.dtype)
    elif kind == "drop":
        keep = max(1, int(round(n * (1 - drop))))
        for i in range(b):
            kept = points[i, frame, torch.randperm(n, generator=generator)[:keep]]
            fill = kept[torch.randint(0, keep, (n - keep,), generator=generator)]
            out[i, frame] = torch.cat([kept, fill])
    else:
        raise ValueError(f"kind must be 'noise' or 'drop', got {kind!r}")
    return out


@torch.no_grad()
def sensitivity(encoder: CurveFlowEncoder, points: Tensor, perturbed: Tensor, state: Tensor) -> float:
    """Scale-free movement of ``cond`` under the perturbation (see module docstring); needs B >= 2."""
    c = encoder(points, state).cond
    cp = encoder(perturbed, state).cond
    b = c.shape[0]
    spread = torch.cdist(c, c).sum() / (b * (b - 1))
    return float((cp - c).norm(dim=-1).mean() / spread)
