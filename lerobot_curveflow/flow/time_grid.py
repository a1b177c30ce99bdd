"""A sampler time grid fitted to the NFE: what a t-only schedule can still change after training.

Since two t-only schedules give the same exact ODE up to a change of time (``schedule.py``), at a fixed
NFE the schedule acts as the solver's time grid. This fits that grid directly, after training, for the
NFE actually used: the num_steps + 1 boundaries 1 = t_0 > t_1 > ... > t_K = 0 (softmax increments, so
monotone with exact ends) minimise the mean squared distance between the K-step Euler endpoint and a
fine solve of the same learned field from the same noise.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from lerobot_curveflow.flow.solver import integrate

BatchedVelocity = Callable[[Tensor, Tensor], Tensor]  # (z (B, ...), t (B,)) -> (B, ...), differentiable in t


def grid_from_logits(logits: Tensor) -> Tensor:
    """(K,) logits -> (K + 1,) boundaries 1 = t_0 > ... > t_K = 0 (exact ends)."""
    steps = torch.softmax(logits, dim=0)
    inner = 1.0 - torch.cumsum(steps, dim=0)[:-1]
    one = torch.ones(1, dtype=logits.dtype, device=logits.device)
    zero = torch.zeros(1, dtype=logits.dtype, device=logits.device)
    return torch.cat([one, inner, zero])


def euler_on_grid(velocity: BatchedVelocity, noise: Tensor, grid: Tensor) -> Tensor:
    """Euler from noise (t = 1) along the (K + 1,) grid; differentiable in the grid."""
    z = noise
    for k in range(grid.shape[0] - 1):
        t = grid[k].expand(noise.shape[0])
        z = z + (grid[k + 1] - grid[k]) * velocity(z, t)
    return z


def fit_time_grid(
    velocity: BatchedVelocity,
    noise: Tensor,
    *,
    num_steps: int,
    reference_steps: int = 64,
    iterations: int = 200,
    lr: float = 0.05,
) -> list[float]:
    """The num_steps + 1 Euler boundaries that best reproduce the fine solve from ``noise`` (B, ...).

    Adam on the boundaries' logits from the uniform grid; returns the best grid seen (the uniform one
    included), so the fit never returns a grid worse than uniform on ``noise``.
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    if num_steps == 1:
        return [1.0, 0.0]  # one Euler step has nothing to place
    with torch.no_grad():
        reference = integrate(
            lambda z, t: velocity(z, torch.full((z.shape[0],), t, dtype=z.dtype, device=z.device)),
            noise,
            num_steps=reference_steps,
            method="rk4",
        )
    logits = torch.zeros(num_steps, dtype=noise.dtype, device=noise.device, requires_grad=True)
    opt = torch.optim.Adam([logits], lr=lr)
    best, best_logits = float("inf"), logits.detach().clone()
    for _ in range(iterations + 1):
        loss = (euler_on_grid(velocity, noise, grid_from_logits(logits)) - reference).square().mean()
        if loss.item() < best:  # the loss of the logits before this step
            best, best_logits = loss.item(), logits.detach().clone()
        opt.zero_grad()
        loss.backward()
        opt.step()
    grid = grid_from_logits(best_logits).tolist()
    grid[0], grid[-1] = 1.0, 0.0
    return grid
