"""Fixed-step ODE solvers for dz/dt = v(z, t), integrated from t = 1 (noise) to t = 0 (data).

``num_steps`` counts steps; the number of velocity evaluations (NFE) is ``num_steps`` times
``EVALUATIONS_PER_STEP[method]`` (Euler 1, midpoint 2, Heun 2, RK4 4). Everything is batched over the
leading dimension of z; the solvers are deterministic (randomness lives in the initial noise only).
``evaluation_times`` returns the exact floats at which ``integrate`` will call the velocity, so a caller
can precompute everything that depends on t only (e.g. FiLM time embeddings) before the loop.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor

EVALUATIONS_PER_STEP = {"euler": 1, "midpoint": 2, "heun": 2, "rk4": 4}

VelocityFn = Callable[[Tensor, float], Tensor]


def _check(method: str, num_steps: int) -> None:
    if method not in EVALUATIONS_PER_STEP:
        raise ValueError(f"unknown solver {method!r}; expected one of {tuple(EVALUATIONS_PER_STEP)}")
    if not isinstance(num_steps, int) or num_steps < 1:
        raise ValueError(f"num_steps must be a positive int, got {num_steps!r}")


def step_bounds(
    num_steps: int, t_start: float, t_end: float, grid: Sequence[float] | None = None
) -> list[tuple[float, float]]:
    """(t_k, t_{k+1}) per step: on ``grid`` (num_steps + 1 times from t_start to t_end, e.g. one fitted to
    the NFE, ``time_grid.py``) or the uniform grid; the last step ends exactly at t_end."""
    if grid is None:
        grid = [t_start + (t_end - t_start) * k / num_steps for k in range(num_steps)] + [t_end]
    else:
        grid = [float(x) for x in grid]
        if len(grid) != num_steps + 1 or grid[0] != t_start or grid[-1] != t_end:
            raise ValueError(
                f"grid must hold num_steps + 1 = {num_steps + 1} times from {t_start} to {t_end}, got {grid}"
            )
        if any((b - a) * (t_end - t_start) <= 0 for a, b in zip(grid[:-1], grid[1:], strict=True)):
            raise ValueError(f"grid must be strictly monotone from {t_start} to {t_end}, got {grid}")
    return list(zip(grid[:-1], grid[1:], strict=True))


def _stage_times(t0: float, t1: float, method: str) -> tuple[float, ...]:
    if method == "euler":
        return (t0,)
    if method == "midpoint":
        return (t0, 0.5 * (t0 + t1))
    if method == "heun":
        return (t0, t1)
    return (t0, 0.5 * (t0 + t1), t1)  # rk4: the midpoint time is used twice


def evaluation_times(
    num_steps: int,
    method: str = "euler",
    *,
    t_start: float = 1.0,
    t_end: float = 0.0,
    grid: Sequence[float] | None = None,
):
    """Distinct times (in call order) at which ``integrate`` evaluates the velocity; list of floats."""
    _check(method, num_steps)
    seen: dict[float, None] = {}
    for t0, t1 in step_bounds(num_steps, t_start, t_end, grid):
        for s in _stage_times(t0, t1, method):
            seen.setdefault(s, None)
    return list(seen)


def integrate(
    velocity_fn: VelocityFn,
    x_init: Tensor,
    *,
    num_steps: int,
    method: str = "euler",
    t_start: float = 1.0,
    t_end: float = 0.0,
    return_trajectory: bool = False,
    grid: Sequence[float] | None = None,
) -> Tensor | tuple[Tensor, Tensor]:
    """Integrate dz/dt = velocity_fn(z, t) from t_start to t_end; x_init (B, ...) -> (B, ...).

    ``grid``: the num_steps + 1 step boundaries (default uniform). With ``return_trajectory`` also returns
    the states at the step boundaries, (num_steps + 1, B, ...).
    """
    _check(method, num_steps)
    z = x_init
    states = [z] if return_trajectory else None
    for t0, t1 in step_bounds(num_steps, t_start, t_end, grid):
        h = t1 - t0
        times = _stage_times(t0, t1, method)
        if method == "euler":
            z = z + h * velocity_fn(z, times[0])
        elif method == "midpoint":
            k1 = velocity_fn(z, times[0])
            z = z + h * velocity_fn(z + (0.5 * h) * k1, times[1])
        elif method == "heun":
            k1 = velocity_fn(z, times[0])
            k2 = velocity_fn(z + h * k1, times[1])
            z = z + (0.5 * h) * (k1 + k2)
        else:
            k1 = velocity_fn(z, times[0])
            k2 = velocity_fn(z + (0.5 * h) * k1, times[1])
            k3 = velocity_fn(z + (0.5 * h) * k2, times[1])
            k4 = velocity_fn(z + h * k3, times[2])
            z = z + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        if states is not None:
            states.append(z)
    if states is not None:
        return z, torch.stack(states)
    return z
