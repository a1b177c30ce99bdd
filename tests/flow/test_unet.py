"""1-D conditional U-Net: shapes, horizon rules, FiLM split equals the joint computation."""

import pytest
import torch

from lerobot_curveflow.flow.unet import ConditionalUnet1d


def small_unet(**kw):
    torch.manual_seed(0)
    opts = dict(
        input_dim=10, cond_dim=12, down_dims=(16, 32, 64), kernel_size=5, n_groups=8, time_embed_dim=16
    )
    opts.update(kw)
    return ConditionalUnet1d(**opts).double()


@pytest.mark.parametrize("horizon", [4, 16, 20])
def test_shapes(horizon):
    net = small_unet()
    out = net(
        torch.randn(3, horizon, 10, dtype=torch.float64),
        torch.rand(3, dtype=torch.float64),
        torch.randn(3, 12, dtype=torch.float64),
    )
    assert out.shape == (3, horizon, 10)


def test_single_level_works_for_horizon_one():
    net = small_unet(down_dims=(32,), kernel_size=1, input_dim=2)
    out = net(
        torch.randn(5, 1, 2, dtype=torch.float64),
        torch.rand(5, dtype=torch.float64),
        torch.randn(5, 12, dtype=torch.float64),
    )
    assert out.shape == (5, 1, 2)


def test_precomputed_film_equals_joint_forward():
    net = small_unet()
    x = torch.randn(4, 16, 10, dtype=torch.float64)
    cond = torch.randn(4, 12, dtype=torch.float64)
    times = torch.tensor([1.0, 0.6, 0.1], dtype=torch.float64)
    films = net.precompute_film(cond, times)
    for k, t in enumerate(times):
        torch.testing.assert_close(net.forward_with_film(x, films[k]), net(x, t, cond))


def test_output_depends_on_time_and_condition():
    net = small_unet()
    x = torch.randn(2, 8, 10, dtype=torch.float64)
    c = torch.randn(2, 12, dtype=torch.float64)
    base = net(x, torch.full((2,), 0.3, dtype=torch.float64), c)
    assert (base - net(x, torch.full((2,), 0.7, dtype=torch.float64), c)).abs().max() > 1e-6
    assert (base - net(x, torch.full((2,), 0.3, dtype=torch.float64), c + 1)).abs().max() > 1e-6


def test_bad_configs_and_inputs_raise():
    with pytest.raises(ValueError, match="n_groups"):
        small_unet(down_dims=(12, 32))
    with pytest.raises(ValueError, match="kernel_size"):
        small_unet(kernel_size=4)
    net = small_unet()
    with pytest.raises(ValueError, match=r"horizon 6 must be a positive multiple of .* 4"):
        net(
            torch.randn(1, 6, 10, dtype=torch.float64),
            torch.rand(1, dtype=torch.float64),
            torch.randn(1, 12, dtype=torch.float64),
        )
    with pytest.raises(ValueError, match="cond must be"):
        net(
            torch.randn(1, 8, 10, dtype=torch.float64),
            torch.rand(1, dtype=torch.float64),
            torch.randn(1, 11, dtype=torch.float64),
        )
