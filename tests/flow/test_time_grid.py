"""A solver time grid fitted to the NFE (what the schedule can still change): exact ends, lower error."""

import pytest
import torch

from lerobot_curveflow.flow.mixture import mixture_velocity
from lerobot_curveflow.flow.schedule import CurvedSchedule
from lerobot_curveflow.flow.solver import integrate
from lerobot_curveflow.flow.time_grid import euler_on_grid, fit_time_grid, grid_from_logits

MEANS = torch.tensor([[1.5, 0.0], [-1.0, 1.0], [0.0, -1.2]], dtype=torch.float64)
STDS = torch.tensor([0.1, 0.2, 0.15], dtype=torch.float64)
WEIGHTS = torch.tensor([0.5, 0.3, 0.2], dtype=torch.float64)
LINEAR = CurvedSchedule(learnable=False).double()


def velocity(z, t):
    return mixture_velocity(z, t[0], schedule=LINEAR, means=MEANS, stds=STDS, weights=WEIGHTS)


def test_grid_from_logits_is_monotone_with_exact_ends_and_uniform_at_zero():
    grid = grid_from_logits(torch.randn(5, dtype=torch.float64))
    assert grid[0] == 1.0 and grid[-1] == 0.0 and bool((grid[1:] < grid[:-1]).all())
    torch.testing.assert_close(
        grid_from_logits(torch.zeros(4, dtype=torch.float64)), torch.linspace(1, 0, 5).double()
    )


def test_an_explicit_uniform_grid_is_the_default_and_bad_grids_raise():
    z = torch.randn(8, 2, dtype=torch.float64)

    def v(x, t):
        return velocity(x, torch.full((1,), t, dtype=x.dtype))

    assert torch.equal(
        integrate(v, z, num_steps=4), integrate(v, z, num_steps=4, grid=[1.0, 0.75, 0.5, 0.25, 0.0])
    )
    with pytest.raises(ValueError, match="strictly monotone"):
        integrate(v, z, num_steps=2, grid=[1.0, 1.0, 0.0])
    with pytest.raises(ValueError, match="num_steps \\+ 1"):
        integrate(v, z, num_steps=2, grid=[1.0, 0.0])


@pytest.mark.parametrize("nfe", [2, 4])
def test_the_fitted_grid_reproduces_the_exact_flow_better_than_the_uniform_one(nfe):
    g = torch.Generator().manual_seed(0)
    fit_noise = torch.randn(256, 2, generator=g, dtype=torch.float64)
    test_noise = torch.randn(256, 2, generator=g, dtype=torch.float64)
    grid = fit_time_grid(velocity, fit_noise, num_steps=nfe, iterations=100)
    assert len(grid) == nfe + 1 and grid[0] == 1.0 and grid[-1] == 0.0
    with torch.no_grad():
        exact = integrate(
            lambda z, t: velocity(z, torch.full((1,), t)), test_noise, num_steps=64, method="rk4"
        )
        uniform = euler_on_grid(velocity, test_noise, torch.linspace(1, 0, nfe + 1, dtype=torch.float64))
        fitted = euler_on_grid(velocity, test_noise, torch.tensor(grid, dtype=torch.float64))
    err_uniform = (uniform - exact).square().mean()
    err_fitted = (fitted - exact).square().mean()
    assert err_fitted < 0.95 * err_uniform  # on held-out noise (measured: -10% at NFE 2, -16% at NFE 4)
