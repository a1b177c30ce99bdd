"""Learnable interpolation coefficients a(t), b(t) of the curved path z_t = a(t) x0 + b(t) eps (eq. 20).

Time convention: t = 0 is data, t = 1 is noise, so eq. 21 reads a(0) = 1, b(0) = 0, a(1) = 0, b(1) = 1.

Parameterisation (the paper's appendix with the curvature network is not available; these are t-only
functions, the reading consistent with eq. 23 not depending on the samples):

    a(t) = 1 - g_a(t),   b(t) = g_b(t),
    g(t) = t + s * (h(t) - t),          s = max_warp * sigmoid(scale_logit) in (0, max_warp),
    h(t) = sum_j c_j B_{j,K}(t),        c_0 = 0, c_K = 1, c_{j+1} - c_j = softmax(logits)_j > 0,

with B_{j,K} the Bernstein basis of degree K. h is a strictly increasing polynomial bijection of [0, 1]
(positive Bernstein increments), so g is a convex combination of two such bijections. It is evaluated as
``t + s * sum_{j=1}^{K-1} d_j B_{j,K}(t)`` with d_j = c_j - j/K, which gives:

* Eq. 21 exactly for every parameter value: B_{j,K}(0) = 0 for j >= 1 and B_{j,K}(1) = 0 for j <= K-1 are
  exact zeros in floating point, so the deviation term is exactly 0 at both ends.
* The linear rectified-flow path a = 1 - t, b = t exactly (bit for bit) when all logits are 0, because then
  every d_j is an exact 0. ``learnable=False`` freezes that setting: "linear" is a switch of this code.
* Closed-form first and second derivatives (Bernstein derivative formulas), no autograd needed.

Why constrain the schedule at all. Eq. 24 alone is minimised by degenerate schedules, not only by a
better velocity field. Writing (a, b) = rho (cos theta, sin theta), the target velocity splits into
(rho'/rho) z_t, which the network predicts exactly from z_t (zero loss), and rho theta' (-sin theta x0 +
cos theta eps), whose unpredictable part costs rho^2 theta'^2 Var(.). A free schedule therefore lowers the
loss by shrinking rho, i.e. by routing the path towards z = 0 (a and b both small) and then blowing it up
again, which makes the ODE stiff (v ~ (rho'/rho) z) and breaks few-step sampling; it can also drive a', b'
to 0 on most of [0, 1] (a "trivial", piecewise-constant path). This parameterisation rules both out:

* monotone and bounded: a is strictly decreasing, b strictly increasing, both in [0, 1];
* speeds bounded away from 0: |a'| >= 1 - s_a and b' >= 1 - s_b, so a' and b' are never 0;
* |g(t) - t| < s, hence a + b > 1 - 2 max_warp and a^2 + b^2 > (1 - 2 max_warp)^2 / 2 (needs max_warp < 1/2).

Within these bounds the curvature regulariser (eq. 23) is the paper's guard against twisting. Note that
eq. 23 vanishes for any g_a = g_b (a straight path with non-uniform speed): it penalises bending only.

What a learnable a(t), b(t) can and cannot do. Because a and b depend on t only, the marginal velocity
fields of two such schedules are one field seen through a change of time (matching b/a) and a scaling
(Lipman et al. 2024, "Flow Matching Guide and Code", on changing the scheduler): integrated exactly, both
ODEs carry the same noise to the same sample. A learned schedule therefore cannot move trajectories away
from low-density regions in continuous time; what it changes is the learning problem (which z_t the
network sees at which t, with which target scale) and, at a fixed NFE, the discretisation, like a learned
time grid. ``tests/flow/test_schedule_equivalence.py`` checks this on a Gaussian mixture with the exact
velocity (``mixture.py``): endpoints of a strongly curved and the linear schedule agree to RK4's
tolerance, and their 2-step Euler samples do not.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor, nn

SCHEDULES = ("curved", "linear")  # ``make_schedule`` names (``--policy.flow_schedule``)


class ScheduleValues(NamedTuple):
    """a(t), b(t) and their exact first and second time derivatives, each shaped like t."""

    a: Tensor
    b: Tensor
    a_dot: Tensor
    b_dot: Tensor
    a_ddot: Tensor
    b_ddot: Tensor


def bernstein_basis(t: Tensor, degree: int) -> Tensor:
    """Bernstein basis B_{j,n}(t) = C(n, j) t^j (1 - t)^(n - j) for j = 0..n; (...,) -> (..., n + 1).

    Exact zeros at the ends: B_{j,n}(0) = 0 for j >= 1 and B_{j,n}(1) = 0 for j <= n - 1.
    """
    if degree < 0:
        raise ValueError(f"Bernstein degree must be >= 0, got {degree}")
    j = torch.arange(degree + 1, dtype=t.dtype, device=t.device)
    binom = torch.tensor([math.comb(degree, k) for k in range(degree + 1)], dtype=t.dtype, device=t.device)
    t_ = t.unsqueeze(-1)
    return binom * t_.pow(j) * (1.0 - t_).pow(degree - j)


def _bernstein_sum(coefficients: Tensor, t: Tensor) -> Tensor:
    """sum_j coefficients_j B_{j,n}(t) with n = len(coefficients) - 1; t (...,) -> (...,)."""
    return bernstein_basis(t, coefficients.shape[-1] - 1) @ coefficients


class MonotoneWarp(nn.Module):
    """g(t) = t + s (h(t) - t): a strictly increasing bijection of [0, 1] with g(0) = 0, g(1) = 1 exactly.

    ``logits`` (K,) set the Bernstein increments of h, ``scale_logit`` () the blend s in (0, max_warp).
    All logits 0 gives g(t) = t exactly.
    """

    def __init__(self, *, degree: int, max_warp: float, learnable: bool, init_std: float = 0.0):
        super().__init__()
        if degree < 2:
            raise ValueError(f"schedule degree must be >= 2 (degree 1 can only be linear), got {degree}")
        if not 0.0 < max_warp < 0.5:
            raise ValueError(
                f"max_warp must be in (0, 0.5) so that a^2 + b^2 stays bounded away from 0, got {max_warp}"
            )
        self.degree = degree
        self.max_warp = max_warp
        logits = torch.randn(degree) * init_std if init_std > 0 else torch.zeros(degree)
        scale_logit = torch.zeros(())
        if learnable:
            self.logits = nn.Parameter(logits)
            self.scale_logit = nn.Parameter(scale_logit)
        else:
            self.register_buffer("logits", logits)
            self.register_buffer("scale_logit", scale_logit)

    def deviation_coefficients(self, dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor]:
        """(s, d) with d = (0, d_1, ..., d_{K-1}, 0) (K + 1,): Bernstein coefficients of h(t) - t."""
        logits = self.logits.to(dtype=dtype, device=device)
        increments = torch.softmax(logits, dim=0)
        # softmax of zeros is computed by the same op, so a zero-logit warp is bit-exactly linear.
        uniform = torch.softmax(torch.zeros_like(logits), dim=0)
        inner = torch.cumsum(increments - uniform, dim=0)[:-1]
        zero = torch.zeros(1, dtype=dtype, device=device)
        d = torch.cat([zero, inner, zero])
        s = self.max_warp * torch.sigmoid(self.scale_logit.to(dtype=dtype, device=device))
        return s, d

    def forward(self, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(g, g', g'') at t (...,), each (...,)."""
        s, d = self.deviation_coefficients(t.dtype, t.device)
        k = self.degree
        first = k * (d[1:] - d[:-1])
        second = k * (k - 1) * (d[2:] - 2.0 * d[1:-1] + d[:-2])
        g = t + s * _bernstein_sum(d, t)
        g_dot = 1.0 + s * _bernstein_sum(first, t)
        g_ddot = s * _bernstein_sum(second, t)
        return g, g_dot, g_ddot


class CurvedSchedule(nn.Module):
    """a(t) = 1 - g_a(t), b(t) = g_b(t) (eqs. 20-21) with two independent monotone warps.

    Args:
        degree: Bernstein degree K of each warp (K logits each; >= 2).
        max_warp: bound s_max < 1/2 on |g(t) - t|; guarantees a + b > 1 - 2 s_max and |a'|, b' >= 1 - s_max.
        learnable: False freezes all logits at 0, which is exactly the linear path a = 1 - t, b = t.
        init_std: std of a random initialisation of the increment logits (0: start at the linear path).
    """

    def __init__(
        self, *, degree: int = 6, max_warp: float = 0.3, learnable: bool = True, init_std: float = 0.0
    ):
        super().__init__()
        self.learnable = learnable
        self.warp_a = MonotoneWarp(degree=degree, max_warp=max_warp, learnable=learnable, init_std=init_std)
        self.warp_b = MonotoneWarp(degree=degree, max_warp=max_warp, learnable=learnable, init_std=init_std)

    @property
    def is_linear(self) -> bool:
        """True when the schedule is frozen at the exact linear rectified-flow path."""
        return not self.learnable and bool(
            (self.warp_a.logits == 0).all() and (self.warp_b.logits == 0).all()
        )

    def forward(self, t: Tensor) -> tuple[Tensor, Tensor]:
        """(a(t), b(t)) for t (...,) in [0, 1]."""
        values = self.derivatives(t)
        return values.a, values.b

    def derivatives(self, t: Tensor) -> ScheduleValues:
        """a, b and exact a', b', a'', b'' at t (...,)."""
        g_a, g_a_dot, g_a_ddot = self.warp_a(t)
        g_b, g_b_dot, g_b_ddot = self.warp_b(t)
        return ScheduleValues(
            a=1.0 - g_a, b=g_b, a_dot=-g_a_dot, b_dot=g_b_dot, a_ddot=-g_a_ddot, b_ddot=g_b_ddot
        )


def make_schedule(name: str, **options) -> CurvedSchedule:
    """``"curved"``: learnable a, b; ``"linear"``: the same code frozen at a = 1 - t, b = t."""
    if name == "curved":
        return CurvedSchedule(learnable=True, **options)
    if name == "linear":
        options.pop("init_std", None)
        return CurvedSchedule(learnable=False, **options)
    raise ValueError(f"unknown schedule {name!r}; expected one of {SCHEDULES}")
