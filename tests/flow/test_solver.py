"""Fixed-step solvers: exact on constant fields, converge at their order on a smooth field."""

import math

import pytest
import torch

from lerobot_curveflow.flow.solver import EVALUATIONS_PER_STEP, evaluation_times, integrate

ORDERS = {"euler": 1, "midpoint": 2, "heun": 2, "rk4": 4}


@pytest.mark.parametrize("method", list(ORDERS))
@pytest.mark.parametrize("num_steps", [1, 3, 10])
def test_constant_field_is_exact(method, num_steps):
    c = torch.randn(5, 16, 10, dtype=torch.float64)
    x1 = torch.randn(5, 16, 10, dtype=torch.float64)
    out = integrate(lambda z, t: c, x1, num_steps=num_steps, method=method)
    torch.testing.assert_close(out, x1 - c, rtol=0, atol=1e-14)


def smooth_field(z, t):
    """dz/dt = -z cos(t) + sin(3 t): nonlinear in t, linear in z."""
    return -z * math.cos(t) + math.sin(3 * t)


def reference_solution(x1):
    # RK4 with many steps is exact to ~1e-15 here; the test checks orders, not this value.
    return integrate(smooth_field, x1, num_steps=4096, method="rk4")


@pytest.mark.parametrize("method", list(ORDERS))
def test_convergence_order(method):
    x1 = torch.randn(8, 3, dtype=torch.float64)
    ref = reference_solution(x1)
    errors = [
        (integrate(smooth_field, x1, num_steps=n, method=method) - ref).abs().max().item()
        for n in (8, 16, 32)
    ]
    rates = [math.log2(errors[i] / errors[i + 1]) for i in range(2)]
    for r in rates:
        assert abs(r - ORDERS[method]) < 0.3, (method, errors, rates)


@pytest.mark.parametrize("method", list(ORDERS))
def test_evaluation_times_match_calls(method):
    calls = []

    def field(z, t):
        calls.append(t)
        return torch.zeros_like(z)

    integrate(field, torch.zeros(2, 1), num_steps=5, method=method)
    assert len(calls) == 5 * EVALUATIONS_PER_STEP[method]
    assert list(dict.fromkeys(calls)) == evaluation_times(5, method)
    assert calls[0] == 1.0 and min(calls) >= 0.0


def test_trajectory_and_batch_independence():
    x1 = torch.randn(6, 2, dtype=torch.float64)
    out, traj = integrate(smooth_field, x1, num_steps=4, method="heun", return_trajectory=True)
    assert traj.shape == (5, 6, 2) and torch.equal(traj[0], x1) and torch.equal(traj[-1], out)
    torch.testing.assert_close(integrate(smooth_field, x1[2:3], num_steps=4, method="heun"), out[2:3])


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="unknown solver"):
        integrate(smooth_field, torch.zeros(1), num_steps=2, method="dopri5")
    with pytest.raises(ValueError, match="num_steps"):
        integrate(smooth_field, torch.zeros(1), num_steps=0)
