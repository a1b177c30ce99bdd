"""Shortcut jumps (Frans et al. 2024, "One Step Diffusion via Shortcut Models"): a one-step head by self-consistency.

The network is the same average velocity u(z_t, r, t) as the MeanFlow head (``meanflow.py``; the U-Net takes
the jump length h = t - r as its interval input), so that one jump z_r = z_t - h u(z_t, r, t) lands on the
ODE trajectory of the path (eq. 20), integrated from noise (t = 1) towards data (t = 0). Instead of a
derivative identity it is trained by the additivity of such jumps: a jump of length h equals two jumps of
length h / 2,

    u(z_t, t - h, t) = [u(z_t, t - h/2, t) + u(z_m, t - h, t - h/2)] / 2,   z_m = z_t - (h/2) u(z_t, t - h/2, t),

which holds exactly for the exact average velocity (tested on a linear flow) and needs two forward passes,
no Jacobian. The right side, under no gradient, is the regression target of the left. Jump lengths are the
powers of two h = 2^-k, k = 0 .. levels - 1 (one and two steps are levels 0 and 1); the shortest level
bootstraps from two Euler steps of the instantaneous velocity (interval 0), which the rest of each batch
learns with eq. 24 exactly as the velocity head does: the learnable schedule and the curvature regulariser
(eq. 23) compose unchanged, and the target is a property of the learned ODE, not of the schedule. The
prediction on jump rows is made at z_t of the learnable path, so their error reaches the schedule as the
eq.-24 rows' does (z_t was not detached there; the difference was not measured).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

MAX_LEVELS = 16
"""Most jump levels: 2^-15 is 1/32768 of the path, and each further level thins every level's share of the batch."""

JumpFn = Callable[[Tensor, Tensor, Tensor], Tensor]
"""u(z, t, h): z (B, ...), start time t (B,), jump length h = t - r (B,) -> average velocity (B, ...)."""


def sample_jump(level: Tensor, u: Tensor, *, levels: int) -> tuple[Tensor, Tensor]:
    """Start times and jump lengths (t, h), each (B,), from integer levels (B,) in [0, levels) and uniform u (B,).

    h = 2^-level and t = h + (1 - h) u, so that the jump ends at t - h in [0, 1 - h]; h = 1 has t = 1 (the
    one-step jump from pure noise).
    """
    if levels < 1:
        raise ValueError(f"levels must be >= 1, got {levels}")
    if level.shape != u.shape or level.ndim != 1:
        raise ValueError(f"level and u must be (B,), got {tuple(level.shape)} and {tuple(u.shape)}")
    if bool(((level < 0) | (level >= levels)).any()):
        raise ValueError(f"levels must lie in [0, {levels}), got {level.tolist()}")
    h = torch.pow(2.0, -level.to(u.dtype))
    return h + (1.0 - h) * u, h


def shortcut_target(u_fn: JumpFn, z: Tensor, t: Tensor, h: Tensor, *, min_jump: float) -> Tensor:
    """The self-consistency target [u(z_t, t, h/2) + u(z_m, t - h/2, h/2)] / 2 for jumps h from t; z (B, ...).

    Jumps no longer than ``min_jump`` (the shortest trained level) use interval 0 for the two halves (two
    Euler steps of the instantaneous velocity). Computed without a graph (the target stops the gradient).
    """
    if t.shape != h.shape or t.ndim != 1 or t.shape[0] != z.shape[0]:
        raise ValueError(f"t and h must be (B,) = ({z.shape[0]},), got {tuple(t.shape)}, {tuple(h.shape)}")
    half = h / 2
    inner = torch.where(h > min_jump, half, torch.zeros_like(half))
    step = half.reshape(-1, *([1] * (z.ndim - 1)))
    with torch.no_grad():
        first = u_fn(z, t, inner)
        second = u_fn(z - step * first, t - half, inner)
    return (first + second) / 2
