"""Curvature (eq. 22) and regulariser (eq. 23): zero on straight paths, closed forms on a circle."""

import math

import pytest
import torch

from lerobot_curveflow.flow.curvature import (
    CURVATURE_METHODS,
    curvature,
    curvature_profile,
    curvature_regulariser,
    finite_difference_derivatives,
    time_grid,
)
from lerobot_curveflow.flow.schedule import CurvedSchedule, ScheduleValues, make_schedule


class QuarterCircle:
    """a = cos(pi t / 2), b = sin(pi t / 2): unit speed-scaled circle, kappa = 1, twist = (pi/2)^3."""

    def __call__(self, t):
        w = math.pi / 2
        return torch.cos(w * t), torch.sin(w * t)

    def derivatives(self, t):
        w = math.pi / 2
        c, s = torch.cos(w * t), torch.sin(w * t)
        return ScheduleValues(c, s, -w * s, w * c, -(w**2) * c, -(w**2) * s)


class Parabola:
    """a = 1 - t, b = t^2: twist a' b'' - b' a'' = -2, kappa = 2 / (1 + 4 t^2)^(3/2)."""

    def __call__(self, t):
        return 1 - t, t**2


@pytest.mark.parametrize("method", ["finite_difference", "analytic"])
def test_linear_path_has_zero_curvature_and_regulariser(method):
    lin = make_schedule("linear").double()
    reg = curvature_regulariser(lin, grid_size=64, method=method, dtype=torch.float64)
    _, kappa = curvature_profile(lin, grid_size=64, method=method, dtype=torch.float64)
    assert reg.item() < 1e-18
    assert kappa.abs().max().item() < 1e-9
    if method == "analytic":
        assert reg.item() == 0.0 and kappa.abs().max().item() == 0.0


def test_straight_path_with_nonuniform_speed_has_zero_twist():
    s = CurvedSchedule(degree=5).double()
    with torch.no_grad():
        s.warp_a.logits.copy_(torch.tensor([2.0, -1.0, 0.5, 0.0, 1.0], dtype=torch.float64))
        s.warp_b.load_state_dict(s.warp_a.state_dict())
    reg = curvature_regulariser(s, grid_size=64, method="analytic", dtype=torch.float64)
    assert reg.item() < 1e-24


@pytest.mark.parametrize("method", ["finite_difference", "analytic"])
def test_quarter_circle_closed_form(method):
    reg = curvature_regulariser(QuarterCircle(), grid_size=512, method=method, dtype=torch.float64)
    assert reg.item() == pytest.approx((math.pi / 2) ** 6, rel=1e-4)
    _, kappa = curvature_profile(QuarterCircle(), grid_size=512, method=method, dtype=torch.float64)
    torch.testing.assert_close(kappa, torch.ones_like(kappa), rtol=0, atol=1e-4)


def test_parabola_closed_form():
    t, kappa = curvature_profile(Parabola(), grid_size=128, dtype=torch.float64)
    torch.testing.assert_close(kappa, 2 / (1 + 4 * t**2) ** 1.5, rtol=0, atol=1e-10)
    reg = curvature_regulariser(Parabola(), grid_size=128, dtype=torch.float64)
    assert reg.item() == pytest.approx(4.0, abs=1e-10)


def test_finite_difference_error_is_second_order():
    errs = []
    for g in (32, 64, 128):
        fd = curvature_regulariser(QuarterCircle(), grid_size=g, dtype=torch.float64)
        errs.append(abs(fd.item() - (math.pi / 2) ** 6))
    assert 3.0 < errs[0] / errs[1] < 5.0 and 3.0 < errs[1] / errs[2] < 5.0


def test_finite_difference_matches_analytic_on_learned_schedule():
    torch.manual_seed(0)
    s = CurvedSchedule(degree=6, init_std=1.5).double()
    exact = curvature_regulariser(s, grid_size=4096, method="analytic", dtype=torch.float64)
    fd = curvature_regulariser(s, grid_size=256, dtype=torch.float64)
    assert exact.item() > 1e-3
    assert fd.item() == pytest.approx(exact.item(), rel=1e-3)


def test_regulariser_is_differentiable():
    torch.manual_seed(1)
    s = CurvedSchedule(degree=4, init_std=1.0)
    curvature_regulariser(s, grid_size=32).backward()
    assert s.warp_a.logits.grad.abs().sum() > 0 and s.warp_b.logits.grad.abs().sum() > 0


def test_finite_differences_exact_on_quadratics():
    t = time_grid(10, dtype=torch.float64)
    d1, d2 = finite_difference_derivatives(3 * t**2 - t + 2, 0.1)
    torch.testing.assert_close(d1, 6 * t - 1)
    torch.testing.assert_close(d2, torch.full_like(t, 6.0))


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="grid_size"):
        time_grid(2)
    with pytest.raises(ValueError, match="a' = b' = 0"):
        curvature(torch.zeros(3), torch.zeros(3), torch.ones(3), torch.ones(3))
    with pytest.raises(
        ValueError, match=r"unknown curvature method 'spline'.*\('finite_difference', 'analytic'\)"
    ):
        curvature_regulariser(QuarterCircle(), method="spline")
    with pytest.raises(ValueError, match="derivatives"):
        curvature_regulariser(Parabola(), method="analytic")


@pytest.mark.parametrize("method", CURVATURE_METHODS)
def test_every_listed_method_is_accepted(method):
    """The config validates ``curvature_method`` against this tuple, so each entry must run."""
    reg = curvature_regulariser(CurvedSchedule(init_std=1.0), grid_size=16, method=method)
    assert reg.ndim == 0 and float(reg.detach()) > 0
