"""Eq. 20 path, eq. 24 target and training-time sampling."""

import pytest
import torch

from lerobot_curveflow.flow.path import interpolate, sample_time, target_velocity
from lerobot_curveflow.flow.schedule import CurvedSchedule


def test_path_ends_are_data_and_noise():
    torch.manual_seed(0)
    s = CurvedSchedule(init_std=2.0).double()
    x0, eps = torch.randn(3, 16, 10, dtype=torch.float64), torch.randn(3, 16, 10, dtype=torch.float64)
    a, b = s(torch.zeros(3, dtype=torch.float64))
    assert torch.equal(interpolate(x0, eps, a, b), x0)
    a, b = s(torch.ones(3, dtype=torch.float64))
    assert torch.equal(interpolate(x0, eps, a, b), eps)


def test_target_is_time_derivative_of_path():
    torch.manual_seed(1)
    s = CurvedSchedule(init_std=2.0).double()
    x0, eps = torch.randn(5, 4, 2, dtype=torch.float64), torch.randn(5, 4, 2, dtype=torch.float64)
    t = torch.rand(5, dtype=torch.float64) * 0.9 + 0.05
    h = 1e-6
    zp = interpolate(x0, eps, *s(t + h))
    zm = interpolate(x0, eps, *s(t - h))
    v = s.derivatives(t)
    torch.testing.assert_close(
        target_velocity(x0, eps, v.a_dot, v.b_dot), (zp - zm) / (2 * h), atol=1e-8, rtol=0
    )


def test_linear_target_is_rectified_flow():
    x0, eps = torch.randn(4, 3), torch.randn(4, 3)
    ones = torch.ones(4)
    assert torch.equal(target_velocity(x0, eps, -ones, ones), eps - x0)


@pytest.mark.parametrize("method", ["uniform", "stratified", "logit_normal"])
def test_time_sampling_range_and_reproducibility(method):
    t1 = sample_time(4096, method=method, generator=torch.Generator().manual_seed(3))
    t2 = sample_time(4096, method=method, generator=torch.Generator().manual_seed(3))
    assert torch.equal(t1, t2)
    assert t1.shape == (4096,) and (t1 >= 0).all() and (t1 <= 1).all()
    assert abs(t1.mean().item() - 0.5) < 0.03


def test_stratified_has_one_sample_per_bin():
    t = sample_time(50, method="stratified", generator=torch.Generator().manual_seed(0))
    assert torch.equal(torch.sort((t * 50).floor().long()).values, torch.arange(50))


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="time_sampling"):
        sample_time(4, method="beta")
    with pytest.raises(ValueError, match="batch_size"):
        sample_time(0)
    with pytest.raises(ValueError, match="same shape"):
        interpolate(torch.zeros(2, 3), torch.zeros(2, 4), torch.zeros(2), torch.zeros(2))
    with pytest.raises(ValueError, match=r"\(B,\)"):
        interpolate(torch.zeros(2, 3), torch.zeros(2, 3), torch.zeros(3), torch.zeros(3))
