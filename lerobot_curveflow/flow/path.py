"""The probability path z_t = a(t) x0 + b(t) eps (eq. 20), its velocity target (eq. 24) and training times.

Convention: t = 0 is data (x0 = action chunk), t = 1 is noise (eps ~ N(0, I)). For a = 1 - t, b = t the
target a' x0 + b' eps = eps - x0 is the rectified-flow target of eq. 7 (with the roles of the two ends
swapped to match eq. 20).

Letters: here ``x0`` is the DATA (the action chunk) and ``eps`` the NOISE, as in the paper's eq. 20.
facebookresearch/flow_matching uses the opposite letters and direction (``x_0`` the noise / source sample,
``x_1`` the data, t = 1 at the data); LeRobot's pi0 matches this module (t = 1 noise, t = 0 actions).
"""

from __future__ import annotations

import torch
from torch import Tensor

TIME_SAMPLINGS = ("uniform", "stratified", "logit_normal")


def _expand_like(coefficient: Tensor, x: Tensor) -> Tensor:
    """(B,) -> (B, 1, ..., 1) broadcastable against x (B, ...)."""
    if coefficient.ndim != 1 or coefficient.shape[0] != x.shape[0]:
        raise ValueError(
            f"time coefficients must have shape (B,) = ({x.shape[0]},), got {tuple(coefficient.shape)}"
        )
    return coefficient.reshape(-1, *([1] * (x.ndim - 1)))


def interpolate(x0: Tensor, eps: Tensor, a: Tensor, b: Tensor) -> Tensor:
    """Eq. (20): z_t = a x0 + b eps; x0, eps (B, ...), a, b (B,) -> (B, ...)."""
    if x0.shape != eps.shape:
        raise ValueError(f"x0 and eps must have the same shape, got {tuple(x0.shape)} and {tuple(eps.shape)}")
    return _expand_like(a, x0) * x0 + _expand_like(b, x0) * eps


def target_velocity(x0: Tensor, eps: Tensor, a_dot: Tensor, b_dot: Tensor) -> Tensor:
    """Eq. (24) target dz_t/dt = a' x0 + b' eps; x0, eps (B, ...), a', b' (B,) -> (B, ...)."""
    return interpolate(x0, eps, a_dot, b_dot)


def sample_time(
    batch_size: int,
    *,
    method: str = "uniform",
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
    logit_normal_mean: float = 0.0,
    logit_normal_std: float = 1.0,
) -> Tensor:
    """Training times in [0, 1]; (B,).

    ``uniform``: U[0, 1). ``stratified``: one uniform draw in each of B equal bins, shuffled (lower-variance
    estimate of the time integral). ``logit_normal``: sigmoid(N(mean, std)), more mass in the middle.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if method == "uniform":
        return torch.rand(batch_size, generator=generator, device=device, dtype=dtype)
    if method == "stratified":
        u = torch.rand(batch_size, generator=generator, device=device, dtype=dtype)
        bins = torch.randperm(batch_size, generator=generator, device=device).to(dtype)
        return (bins + u) / batch_size
    if method == "logit_normal":
        n = torch.randn(batch_size, generator=generator, device=device, dtype=dtype)
        return torch.sigmoid(logit_normal_mean + logit_normal_std * n)
    raise ValueError(f"unknown time_sampling {method!r}; expected one of {TIME_SAMPLINGS}")
