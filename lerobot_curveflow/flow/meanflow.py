"""Average velocity (MeanFlow, Geng et al. 2025; MP1 for point-cloud policies): the one-step head's target.

For the ODE dz/dt = v(z, t) of the path (eq. 20), integrated from noise (t = 1) towards data (t = 0), the
average velocity over [r, t] (r <= t) is u(z_t, r, t) = 1 / (t - r) int_r^t v(z_s, s) ds, so that one
step z_r = z_t - (t - r) u(z_t, r, t) lands exactly on the trajectory. Differentiating (t - r) u = int v
in t along the trajectory (r fixed) gives the MeanFlow identity

    u(z_t, r, t) = v(z_t, t) - (t - r) d/dt u(z_t, r, t),   d/dt u = v . grad_z u + du/dt,

which needs no integral: the network u_theta regresses v - (t - r) sg(d/dt u_theta), with the total
derivative computed as one Jacobian-vector product along the tangent (v, 1). v is the conditional velocity
a' x0 + b' eps of eq. 24 (as flow matching, averaged over the data it regresses the marginal field), so the
identity holds for the learnable schedule too, and at r = t the loss is exactly eq. 24: the curvature
regulariser (eq. 23) and the schedule's own gradient (through v and z_t) compose unchanged. Only
d/dt u_theta is stopped; v keeps its gradient to a(t), b(t).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

AverageVelocityFn = Callable[[Tensor, Tensor], Tensor]


def total_time_derivative(u_fn: AverageVelocityFn, z: Tensor, t: Tensor, v: Tensor) -> Tensor:
    """d/dt u(z_t, r, t) = v . grad_z u + du/dt (r fixed inside ``u_fn(z, t)``); z, v (B, ...), t (B,).

    One forward-mode Jacobian-vector product with tangent (v, 1); no graph is kept (the target stops it).
    """
    with torch.no_grad():
        _, dudt = torch.func.jvp(u_fn, (z, t), (v, torch.ones_like(t)))
    return dudt


def mean_velocity_target(u_fn: AverageVelocityFn, z: Tensor, t: Tensor, r: Tensor, v: Tensor) -> Tensor:
    """The regression target v - (t - r) sg(d/dt u) of the identity above; z, v (B, ...), t, r (B,)."""
    if t.shape != r.shape or t.ndim != 1 or t.shape[0] != z.shape[0]:
        raise ValueError(f"t and r must be (B,) = ({z.shape[0]},), got {tuple(t.shape)}, {tuple(r.shape)}")
    gap = (t - r).reshape(-1, *([1] * (z.ndim - 1)))
    return v - gap * total_time_derivative(u_fn, z, t, v)


def adaptive_weighted(error: Tensor, *, power: float, c: float = 1e-3) -> Tensor:
    """Per-sample squared errors (B,) reweighted as error / sg(error + c) ** power (MeanFlow's adaptive loss).

    The weight carries no gradient, so the gradient is grad(error) / (error + c) ** power: ``power`` 0 is the
    squared error itself, 0.5 behaves like the error's norm (Pseudo-Huber-like), 1 like log(error + c)
    (MeanFlow's default); samples with a large (noisy) target count less.
    """
    if power == 0.0:
        return error
    return error / (error.detach() + c) ** power


def sample_interval(t: Tensor, other: Tensor, coin: Tensor, *, mean_fraction: float) -> tuple[Tensor, Tensor]:
    """Training times (t, r) with r <= t, each (B,), from two draws t, other and a uniform ``coin`` (B,).

    Where coin < mean_fraction: t = max of the two draws, r = min (an interval); elsewhere r = t (the
    instantaneous velocity, eq. 24).
    """
    use = coin < mean_fraction
    return torch.where(use, torch.maximum(t, other), t), torch.where(use, torch.minimum(t, other), t)
