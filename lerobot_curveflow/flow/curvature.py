"""Curvature kappa(t) of the path (a(t), b(t)) (eq. 22) and the curvature regulariser (eq. 23).

Discretisation of eq. 23 (paper Sec. IV-C: "finite difference approximation over a discretised temporal
grid"): the uniform grid t_i = i / G, i = 0..G (G + 1 nodes, both ends included). a and b are evaluated on
the grid; a', a'', b', b'' are second-order finite differences (central in the interior, second-order
one-sided at t = 0 and t = 1); the integral over [0, 1] is the trapezoid rule. The error is O(1 / G^2) for
smooth schedules, the discrete value is exactly 0 for a straight path (up to rounding) and it is
differentiable in the schedule parameters through the grid values. ``method="analytic"`` uses the
schedule's exact derivatives on the same grid instead of finite differences.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

# How a', a'', b', b'' are obtained on the grid (``--policy.curvature_method``).
CURVATURE_METHODS = ("finite_difference", "analytic")


def twist(a_dot: Tensor, b_dot: Tensor, a_ddot: Tensor, b_ddot: Tensor) -> Tensor:
    """a' b'' - b' a'', the integrand of eq. 23 before squaring; all shaped alike."""
    return a_dot * b_ddot - b_dot * a_ddot


def curvature(a_dot: Tensor, b_dot: Tensor, a_ddot: Tensor, b_ddot: Tensor) -> Tensor:
    """Eq. (22): kappa = |a' b'' - b' a''| / (a'^2 + b'^2)^(3/2); raises where the speed is 0."""
    speed_sq = a_dot.square() + b_dot.square()
    if bool((speed_sq == 0).any()):
        raise ValueError("curvature is undefined where a' = b' = 0 (the path stops)")
    return twist(a_dot, b_dot, a_ddot, b_ddot).abs() / speed_sq.pow(1.5)


def time_grid(grid_size: int, *, dtype: torch.dtype = torch.float32, device=None) -> Tensor:
    """Uniform grid t_i = i / G, i = 0..G; (G + 1,)."""
    if grid_size < 3:
        raise ValueError(
            f"curvature grid_size must be >= 3 (second-order one-sided stencils), got {grid_size}"
        )
    return torch.arange(grid_size + 1, dtype=dtype, device=device) / grid_size


def finite_difference_derivatives(values: Tensor, spacing: float) -> tuple[Tensor, Tensor]:
    """First and second derivatives of samples on a uniform grid along the last dim; (..., G + 1) each.

    Second order everywhere: central differences inside, one-sided 3- and 4-point stencils at the ends.
    """
    n = values.shape[-1]
    if n < 4:
        raise ValueError(f"need at least 4 grid values for second-order differences, got {n}")
    h = spacing
    f = values
    first_inner = (f[..., 2:] - f[..., :-2]) / (2.0 * h)
    first_start = (-3.0 * f[..., 0] + 4.0 * f[..., 1] - f[..., 2]) / (2.0 * h)
    first_end = (3.0 * f[..., -1] - 4.0 * f[..., -2] + f[..., -3]) / (2.0 * h)
    first = torch.cat([first_start.unsqueeze(-1), first_inner, first_end.unsqueeze(-1)], dim=-1)
    second_inner = (f[..., 2:] - 2.0 * f[..., 1:-1] + f[..., :-2]) / h**2
    second_start = (2.0 * f[..., 0] - 5.0 * f[..., 1] + 4.0 * f[..., 2] - f[..., 3]) / h**2
    second_end = (2.0 * f[..., -1] - 5.0 * f[..., -2] + 4.0 * f[..., -3] - f[..., -4]) / h**2
    second = torch.cat([second_start.unsqueeze(-1), second_inner, second_end.unsqueeze(-1)], dim=-1)
    return first, second


def path_derivatives_on_grid(
    schedule: Callable[[Tensor], tuple[Tensor, Tensor]],
    *,
    grid_size: int = 64,
    method: str = "finite_difference",
    dtype: torch.dtype = torch.float32,
    device=None,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """(t, a', b', a'', b'') on the grid of ``time_grid(grid_size)``, each (G + 1,).

    ``schedule(t) -> (a, b)``; ``method="analytic"`` needs ``schedule.derivatives(t)`` as well.
    """
    t = time_grid(grid_size, dtype=dtype, device=device)
    if method == "finite_difference":
        a, b = schedule(t)
        (a_dot, b_dot), (a_ddot, b_ddot) = zip(
            *(finite_difference_derivatives(x, 1.0 / grid_size) for x in (a, b)), strict=True
        )
    elif method == "analytic":
        if not hasattr(schedule, "derivatives"):
            raise ValueError("method='analytic' needs a schedule with a derivatives(t) method")
        values = schedule.derivatives(t)
        a_dot, b_dot, a_ddot, b_ddot = values.a_dot, values.b_dot, values.a_ddot, values.b_ddot
    else:
        raise ValueError(f"unknown curvature method {method!r}; expected one of {CURVATURE_METHODS}")
    return t, a_dot, b_dot, a_ddot, b_ddot


def curvature_regulariser(
    schedule: Callable[[Tensor], tuple[Tensor, Tensor]],
    *,
    grid_size: int = 64,
    method: str = "finite_difference",
    dtype: torch.dtype = torch.float32,
    device=None,
) -> Tensor:
    """Eq. (23) without lambda: int_0^1 (a' b'' - b' a'')^2 dt by the trapezoid rule on the grid; scalar."""
    t, a_dot, b_dot, a_ddot, b_ddot = path_derivatives_on_grid(
        schedule, grid_size=grid_size, method=method, dtype=dtype, device=device
    )
    return torch.trapezoid(twist(a_dot, b_dot, a_ddot, b_ddot).square(), t)


def curvature_profile(
    schedule: Callable[[Tensor], tuple[Tensor, Tensor]],
    *,
    grid_size: int = 64,
    method: str = "finite_difference",
    dtype: torch.dtype = torch.float32,
    device=None,
) -> tuple[Tensor, Tensor]:
    """(t, kappa(t)) on the grid, eq. (22); each (G + 1,)."""
    t, a_dot, b_dot, a_ddot, b_ddot = path_derivatives_on_grid(
        schedule, grid_size=grid_size, method=method, dtype=dtype, device=device
    )
    return t, curvature(a_dot, b_dot, a_ddot, b_ddot)
