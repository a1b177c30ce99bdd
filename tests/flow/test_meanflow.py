"""The average-velocity (MeanFlow) objective: the identity, its JVP, one-step sampling, the head option."""

import math

import pytest
import torch

from lerobot_curveflow.flow.head import CurveFlowHead
from lerobot_curveflow.flow.meanflow import mean_velocity_target, sample_interval, total_time_derivative
from lerobot_curveflow.flow.unet import ConditionalUnet1d

SMALL = dict(
    action_dim=3, horizon=8, cond_dim=5, down_dims=(16, 32), kernel_size=3, n_groups=4, time_embed_dim=16
)


def test_the_identity_is_exact_for_a_flow_with_known_average_velocity():
    """dz/dt = k z (z(s) = z_t e^{k(s - t)}): u(z_t, r, t) = z_t (1 - e^{k(r - t)}) / (t - r) exactly."""
    k = 1.7
    z = torch.randn(5, 4, 3, dtype=torch.float64)
    t = torch.rand(5, dtype=torch.float64) * 0.8 + 0.2
    r = t * torch.rand(5, dtype=torch.float64) * 0.9

    def u_exact(z_, t_, r_=r):
        gap = (t_ - r_).reshape(-1, 1, 1)
        return z_ * (1 - torch.exp(-k * gap)) / gap

    target = mean_velocity_target(u_exact, z, t, r, k * z)
    torch.testing.assert_close(target, u_exact(z, t), rtol=1e-12, atol=1e-12)
    # and the one-step jump lands on the trajectory: z_r = z_t - (t - r) u
    gap = (t - r).reshape(-1, 1, 1)
    torch.testing.assert_close(z - gap * u_exact(z, t), z * torch.exp(-k * gap), rtol=1e-12, atol=1e-12)


def test_the_total_derivative_of_the_unet_matches_central_differences():
    torch.manual_seed(0)
    unet = ConditionalUnet1d(
        input_dim=3,
        cond_dim=5,
        down_dims=(16, 32),
        kernel_size=3,
        n_groups=4,
        time_embed_dim=16,
        interval_input=True,
    ).double()
    z = torch.randn(4, 8, 3, dtype=torch.float64)
    v = torch.randn(4, 8, 3, dtype=torch.float64)
    t = torch.tensor([0.9, 0.6, 0.4, 0.2], dtype=torch.float64)
    r = t / 3
    c = torch.randn(4, 5, dtype=torch.float64)

    def u_fn(z_, t_):
        return unet(z_, t_, c, t_ - r)

    jvp = total_time_derivative(u_fn, z, t, v)
    h = 1e-6
    with torch.no_grad():
        fd = (u_fn(z + h * v, t + h) - u_fn(z - h * v, t - h)) / (2 * h)
    torch.testing.assert_close(jvp, fd, rtol=1e-5, atol=1e-7)
    assert jvp.abs().max() > 1e-3  # not trivially zero


def test_sample_interval_keeps_r_le_t_and_the_fraction():
    g = torch.Generator().manual_seed(0)
    t, other, coin = (torch.rand(20000, generator=g) for _ in range(3))
    t2, r = sample_interval(t, other, coin, mean_fraction=0.25)
    assert bool((r <= t2).all())
    assert abs((r < t2).double().mean().item() - 0.25) < 0.01
    keep = coin >= 0.25
    assert torch.equal(t2[keep], t[keep]) and torch.equal(r[keep], t[keep])


def test_unknown_objective_and_interval_mismatch_raise():
    with pytest.raises(ValueError, match="unknown objective"):
        CurveFlowHead(**SMALL, objective="consistency")
    unet = ConditionalUnet1d(input_dim=3, cond_dim=5, down_dims=(16,), n_groups=4, time_embed_dim=16)
    with pytest.raises(ValueError, match="takes no interval"):
        unet(torch.randn(1, 8, 3), torch.ones(1), torch.randn(1, 5), torch.ones(1))
    assert math.isfinite(float(unet(torch.randn(1, 8, 3), torch.ones(1), torch.randn(1, 5)).sum()))


def test_adaptive_weight_exact_values_and_no_gradient_through_the_weight():
    from lerobot_curveflow.flow.meanflow import adaptive_weighted

    err = torch.tensor([0.0, 1e-3, 1.0, 4.0], dtype=torch.float64, requires_grad=True)
    assert adaptive_weighted(err, power=0.0) is err
    out = adaptive_weighted(err, power=1.0)
    torch.testing.assert_close(out.detach(), err.detach() / (err.detach() + 1e-3), rtol=0, atol=0)
    out.sum().backward()  # d/de [e / sg(e + c)] = 1 / (e + c): the weight itself is not differentiated
    torch.testing.assert_close(err.grad, 1.0 / (err.detach() + 1e-3), rtol=1e-15, atol=0)
    half = adaptive_weighted(err.detach(), power=0.5)
    torch.testing.assert_close(half, err.detach() / (err.detach() + 1e-3).sqrt(), rtol=1e-15, atol=0)


def test_head_loss_power_reweights_the_flow_loss_and_zero_keeps_eq_24():
    from lerobot_curveflow.flow.head import CurveFlowHead

    def loss(power):
        torch.manual_seed(0)
        head = CurveFlowHead(action_dim=2, horizon=4, cond_dim=3, down_dims=(8,), time_embed_dim=8,
                             curvature_weight=0.0, loss_power=power)  # fmt: skip
        x = torch.randn(5, 4, 2, generator=torch.Generator().manual_seed(1))
        c = torch.randn(5, 3, generator=torch.Generator().manual_seed(2))
        return head.compute_loss(x, c, generator=torch.Generator().manual_seed(3), reduction="none")

    (total0, parts0), (total1, parts1) = loss(0.0), loss(1.0)
    plain = parts0["flow_loss"]
    torch.testing.assert_close(total0, plain, rtol=0, atol=0)  # lambda = 0: the total is eq. 24
    torch.testing.assert_close(parts1["flow_loss"], plain, rtol=0, atol=0)  # logged unweighted
    torch.testing.assert_close(total1, plain / (plain + 1e-3), rtol=1e-6, atol=0)
    with pytest.raises(ValueError, match="loss_power"):
        CurveFlowHead(action_dim=2, horizon=4, cond_dim=3, down_dims=(8,), loss_power=-1.0)
