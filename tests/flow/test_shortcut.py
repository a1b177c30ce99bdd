"""The shortcut (self-consistency) objective: exact on a known flow, its draws, one-step sampling, the head."""

import pytest
import torch

from lerobot_curveflow.flow.head import CurveFlowHead
from lerobot_curveflow.flow.shortcut import sample_jump, shortcut_target

SMALL = dict(
    action_dim=3, horizon=8, cond_dim=5, down_dims=(16, 32), kernel_size=3, n_groups=4, time_embed_dim=16
)
K, W = 1.7, -0.9  # dz/dt = (K + W t) z: z(s) = z_t exp(G(s) - G(t)), G(t) = K t + W t^2 / 2


def rate(t):
    return K + W * t


def grow(t):
    return K * t + W * t**2 / 2


def u_exact(z, t, h):
    """The exact average velocity of dz/dt = (K + W t) z over [t - h, t] ((K + W t) z at h = 0); z (B, ...),
    t, h (B,). It depends on t, so a half jump started at the wrong time misses it."""
    shape = (-1, *([1] * (z.ndim - 1)))
    gap, t = h.reshape(shape), t.reshape(shape)
    safe = torch.where(gap > 0, gap, torch.ones_like(gap))
    whole = z * (1 - torch.exp(grow(t - gap) - grow(t))) / safe
    return torch.where(gap > 0, whole, rate(t) * z)


def test_two_half_jumps_of_the_exact_average_velocity_are_the_whole_jump():
    z = torch.randn(6, 4, 3, dtype=torch.float64)
    h = torch.tensor([1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125], dtype=torch.float64)
    t = h + (1 - h) * torch.rand(6, dtype=torch.float64)
    target = shortcut_target(u_exact, z, t, h, min_jump=h.min().item() / 2)
    torch.testing.assert_close(target, u_exact(z, t, h), rtol=1e-13, atol=1e-13)
    # and the one jump lands on the trajectory
    end = z - h.reshape(-1, 1, 1) * target
    landed = z * torch.exp(grow(t - h) - grow(t)).reshape(-1, 1, 1)
    torch.testing.assert_close(end, landed, rtol=1e-13, atol=1e-13)


def test_the_shortest_jumps_bootstrap_from_two_euler_steps_of_the_velocity():
    z = torch.randn(3, 4, 3, dtype=torch.float64)
    h = torch.tensor([0.25, 1 / 64, 1 / 64], dtype=torch.float64)
    t = torch.tensor([0.9, 0.5, 1.0], dtype=torch.float64)
    target = shortcut_target(u_exact, z, t, h, min_jump=1 / 64)
    step, t_ = (h / 2).reshape(-1, 1, 1), t.reshape(-1, 1, 1)
    z_m = z - step * rate(t_) * z  # one Euler half step from t
    euler = (rate(t_) * z + rate(t_ - step) * z_m) / 2  # v(z_t, t) and v(z_m, t - h/2)
    torch.testing.assert_close(target[1:], euler[1:], rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(target[:1], u_exact(z, t, h)[:1], rtol=1e-13, atol=1e-13)
    assert not torch.allclose(target[1:], u_exact(z, t, h)[1:], rtol=1e-12, atol=0)  # Euler is not exact


def test_sample_jump_powers_of_two_and_ends_inside_the_interval():
    g = torch.Generator().manual_seed(0)
    level = torch.randint(7, (5000,), generator=g)
    u = torch.rand(5000, generator=g, dtype=torch.float64)
    t, h = sample_jump(level, u, levels=7)
    torch.testing.assert_close(h, 2.0 ** -level.double(), rtol=0, atol=0)
    assert bool((t <= 1).all()) and bool((t - h >= 0).all())
    assert bool((t[level == 0] == 1).all())  # the whole jump always starts at pure noise
    assert set(level.tolist()) == set(range(7))
    with pytest.raises(ValueError, match=r"levels must lie in \[0, 3\)"):
        sample_jump(torch.tensor([0, 3]), torch.rand(2), levels=3)
    with pytest.raises(ValueError, match="must be \\(B,\\)"):
        sample_jump(torch.tensor([0]), torch.rand(2), levels=3)
    with pytest.raises(ValueError, match="must be \\(B,\\)"):
        shortcut_target(u_exact, torch.randn(2, 4, 3), torch.rand(3), torch.rand(3), min_jump=0.1)


def test_the_heads_loss_is_the_shortcut_target_on_jump_rows_and_eq_24_elsewhere():
    torch.manual_seed(0)
    head = CurveFlowHead(
        **SMALL, objective="shortcut", schedule="linear", mean_fraction=0.5, shortcut_levels=3
    )
    x, c = torch.randn(8, 8, 3), torch.randn(8, 5)
    loss, parts = head.compute_loss(x, c, generator=torch.Generator().manual_seed(3), reduction="none")
    # the same draws, in the head's order: t, eps, level, start, coin
    g = torch.Generator().manual_seed(3)
    t = torch.rand(8, generator=g)
    eps = torch.randn(8, 8, 3, generator=g)
    level = torch.randint(3, (8,), generator=g)
    start = torch.rand(8, generator=g)
    coin = torch.rand(8, generator=g)
    jump_t, jump = sample_jump(level, start, levels=3)
    use = coin < 0.5
    assert 0 < int(use.sum()) < 8  # both kinds of rows are in this batch
    t = torch.where(use, jump_t, t)
    gap = torch.where(use, jump, torch.zeros_like(jump))
    z = (1 - t).reshape(-1, 1, 1) * x + t.reshape(-1, 1, 1) * eps
    with torch.no_grad():
        pred = head.unet(z, t, c, gap)
        target = eps - x  # eq. 24 (linear schedule)
        sc = shortcut_target(
            lambda z_, t_, h_: head.unet(z_, t_, c[use], h_), z[use], t[use], gap[use], min_jump=0.25
        )
    target[use] = sc
    torch.testing.assert_close(
        parts["flow_loss"], (pred - target).square().mean(dim=(1, 2)), rtol=1e-5, atol=1e-7
    )
    torch.testing.assert_close(loss, parts["flow_loss"], rtol=0, atol=0)  # linear: no curvature term


def test_multi_step_shortcut_sampling_chains_jumps_of_one_over_k():
    torch.manual_seed(0)
    head = CurveFlowHead(**SMALL, objective="shortcut", schedule="linear")
    c, noise = torch.randn(2, 5), torch.randn(2, 8, 3)
    z = noise
    with torch.no_grad():
        for t in (1.0, 0.75, 0.5, 0.25):  # four jumps of 1/4 from noise (t = 1) to data (t = 0)
            z = z - 0.25 * head.unet(z, torch.full((2,), t), c, torch.full((2,), 0.25))
    torch.testing.assert_close(head.sample(c, num_steps=4, noise=noise), z, rtol=1e-6, atol=1e-6)


def test_bad_shortcut_levels_raise():
    with pytest.raises(ValueError, match="shortcut_levels"):
        CurveFlowHead(**SMALL, objective="shortcut", shortcut_levels=0)
    from lerobot_curveflow.configuration_curveflow import CurveFlowConfig

    with pytest.raises(ValueError, match="shortcut_levels"):
        CurveFlowHead(**SMALL, objective="shortcut", shortcut_levels=17)
    with pytest.raises(ValueError, match="shortcut_levels"):
        CurveFlowConfig(device="cpu", head_objective="shortcut", shortcut_levels=0)
