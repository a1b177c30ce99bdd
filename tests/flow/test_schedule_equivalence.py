"""What a t-only schedule can and cannot do: the exact ODEs of two schedules carry noise to the same samples.

For affine Gaussian paths z_t = a(t) x0 + b(t) eps, the marginal velocity fields of two schedules are the
same field after a change of time (matching b/a) and a scaling (Lipman et al. 2024, "Flow Matching Guide
and Code", changing the scheduler). Integrated exactly from the same noise, they end at the same sample;
only the discretisation at a given NFE differs. Checked on a Gaussian mixture, whose marginal velocity is
known in closed form, in float64.
"""

import pytest
import torch

from lerobot_curveflow.flow.mixture import mixture_velocity
from lerobot_curveflow.flow.schedule import CurvedSchedule
from lerobot_curveflow.flow.solver import integrate

MEANS = torch.tensor([[1.5, 0.0], [-1.0, 1.0], [0.0, -1.2]], dtype=torch.float64)
STDS = torch.tensor([0.1, 0.2, 0.15], dtype=torch.float64)
WEIGHTS = torch.tensor([0.5, 0.3, 0.2], dtype=torch.float64)


def _curved(seed: int) -> CurvedSchedule:
    """A strongly curved schedule: a and b warped in opposite directions, by a seed-dependent amount."""
    schedule = CurvedSchedule(learnable=True, max_warp=0.45).double()
    g = torch.Generator().manual_seed(seed)
    ramp = torch.linspace(-1.0, 1.0, schedule.warp_a.degree, dtype=torch.float64)
    with torch.no_grad():
        schedule.warp_a.logits.copy_((1.5 + seed) * ramp + 0.3 * torch.randn(ramp.shape, generator=g))
        schedule.warp_b.logits.copy_(-(1.0 + seed) * ramp + 0.3 * torch.randn(ramp.shape, generator=g))
        schedule.warp_a.scale_logit.fill_(2.0)
        schedule.warp_b.scale_logit.fill_(1.0)
    return schedule


def _sample(schedule, noise, *, steps, method="rk4"):
    def velocity(z, t):
        return mixture_velocity(z, t, schedule=schedule, means=MEANS, stds=STDS, weights=WEIGHTS)

    with torch.no_grad():
        return integrate(velocity, noise, num_steps=steps, method=method)


def test_the_exact_velocity_carries_noise_to_the_mixture():
    noise = torch.randn(4000, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    x = _sample(CurvedSchedule(learnable=False).double(), noise, steps=200)
    nearest = torch.cdist(x, MEANS).argmin(dim=1)
    share = torch.bincount(nearest, minlength=3).double() / len(x)
    torch.testing.assert_close(share, WEIGHTS, atol=0.03, rtol=0)
    for k in range(3):
        spread = (x[nearest == k] - MEANS[k]).std(dim=0)
        torch.testing.assert_close(spread, STDS[k].expand(2), atol=0.03, rtol=0.15)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_curved_and_linear_schedules_end_at_the_same_samples(seed):
    noise = torch.randn(256, 2, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    linear, curved = CurvedSchedule(learnable=False).double(), _curved(seed)
    t = torch.linspace(0, 1, 11, dtype=torch.float64)
    a, b = curved(t)
    assert (a - (1 - t)).abs().max() > 0.05 and (b - t).abs().max() > 0.05  # the schedules really differ
    gaps = [
        (_sample(linear, noise, steps=n) - _sample(curved, noise, steps=n)).abs().max().item()
        for n in (50, 200, 800)
    ]
    assert gaps[-1] < 1e-7  # same endpoints to solver tolerance ...
    assert gaps[0] / gaps[1] > 50 and gaps[1] / gaps[2] > 50  # ... and the gap is RK4's O(h^4) error
    # At a few steps the schedule acts as a time grid: the samples differ by far more than the tolerance.
    coarse = _sample(linear, noise, steps=2, method="euler") - _sample(curved, noise, steps=2, method="euler")
    assert coarse.abs().max() > 0.05


def test_trajectories_match_after_the_time_and_scale_map():
    """z_curved(r) = (a_c(r) / a_l(t)) z_linear(t) where b_c(r) / a_c(r) = b_l(t) / a_l(t)."""
    noise = torch.randn(64, 2, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    linear, curved = CurvedSchedule(learnable=False).double(), _curved(0)
    steps = 400
    _, lin_path = _velocity_path(linear, noise, steps)
    _, cur_path = _velocity_path(curved, noise, steps)
    grid = torch.linspace(1, 0, steps + 1, dtype=torch.float64)
    with torch.no_grad():
        a_c, b_c = curved(grid)
    ratio_c = b_c / a_c.clamp_min(1e-300)
    for k in (steps // 4, steps // 2, 3 * steps // 4):  # linear time t = 0.75, 0.5, 0.25
        t = grid[k]
        target = t / (1 - t)  # b/a of the linear path
        j = int(torch.argmin((ratio_c - target).abs()))
        r = grid[j]
        # Interpolate the curved path between grid nodes around r by matching the ratio exactly.
        lo, hi = (j, j + 1) if ratio_c[j] > target else (j - 1, j)
        w = (ratio_c[lo] - target) / (ratio_c[lo] - ratio_c[hi])
        z_c = (1 - w) * cur_path[lo] + w * cur_path[hi]
        a_r = (1 - w) * a_c[lo] + w * a_c[hi]
        torch.testing.assert_close(z_c, a_r / (1 - t) * lin_path[k], atol=2e-3, rtol=0)
        assert 0 < r < 1


def _velocity_path(schedule, noise, steps):
    def velocity(z, t):
        return mixture_velocity(z, t, schedule=schedule, means=MEANS, stds=STDS, weights=WEIGHTS)

    with torch.no_grad():
        return integrate(velocity, noise, num_steps=steps, method="rk4", return_trajectory=True)
