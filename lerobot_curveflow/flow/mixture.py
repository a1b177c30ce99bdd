"""Exact marginal velocity of the path z_t = a(t) x0 + b(t) eps (eq. 20) for Gaussian-mixture data.

For x0 ~ sum_k w_k N(mu_k, sigma_k^2 I) and eps ~ N(0, I), given component k the pair (x0, z_t) is jointly
Gaussian with z_t ~ N(a mu_k, (a^2 sigma_k^2 + b^2) I), so the velocity that flow matching regresses
(eq. 24 averaged over everything that gives the same z_t) has the closed form

    v(z, t) = sum_k p(k | z) [a' E[x0 | z, k] + b' E[eps | z, k]],
    E[x0 | z, k] = mu_k + a sigma_k^2 / s_k (z - a mu_k),   E[eps | z, k] = b / s_k (z - a mu_k),
    s_k = a^2 sigma_k^2 + b^2,   p(k | z) proportional to w_k N(z; a mu_k, s_k I).

It is the field a perfectly trained head would learn, which makes it the reference for what a schedule
can and cannot change (``tests/flow/test_schedule_equivalence.py``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from lerobot_curveflow.flow.schedule import CurvedSchedule


def mixture_velocity(
    z: Tensor, t: float | Tensor, *, schedule: CurvedSchedule, means: Tensor, stds: Tensor, weights: Tensor
) -> Tensor:
    """v(z, t) (B, D) for z (B, D) at one time t; means (K, D), stds (K,) > 0, weights (K,) summing to 1."""
    if z.ndim != 2 or means.ndim != 2 or z.shape[1] != means.shape[1]:
        raise ValueError(f"z must be (B, D) and means (K, D), got {tuple(z.shape)} and {tuple(means.shape)}")
    if stds.shape != means.shape[:1] or weights.shape != means.shape[:1]:
        raise ValueError(f"stds and weights must be (K,) = ({means.shape[0]},)")
    time = torch.as_tensor(t, dtype=z.dtype, device=z.device).reshape(1)
    s = schedule.derivatives(time)
    a, b, a_dot, b_dot = s.a[0], s.b[0], s.a_dot[0], s.b_dot[0]
    var = a.square() * stds.square() + b.square()  # (K,)
    diff = z[:, None, :] - a * means[None]  # (B, K, D)
    log_post = weights.log() - 0.5 * diff.square().sum(-1) / var - 0.5 * z.shape[1] * var.log()
    post = torch.softmax(log_post, dim=1)  # (B, K)
    x0 = means[None] + (a * stds.square() / var)[None, :, None] * diff
    eps = (b / var)[None, :, None] * diff
    return (post[..., None] * (a_dot * x0 + b_dot * eps)).sum(dim=1)
