"""CurveFlowHead: loss terms, reductions, reproducible sampling, bad inputs, training lowers the loss."""

import pytest
import torch

from lerobot_curveflow.flow.head import CurveFlowHead
from lerobot_curveflow.flow.solver import integrate

SMALL = dict(
    action_dim=3, horizon=8, cond_dim=5, down_dims=(16, 32), kernel_size=3, n_groups=4, time_embed_dim=16
)


def make_head(**kw):
    torch.manual_seed(0)
    return CurveFlowHead(**{**SMALL, **kw})


def batch(b=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, 8, 3, generator=g), torch.randn(b, 5, generator=g)


def test_default_head_accepts_horizon_16():
    head = CurveFlowHead(action_dim=10, horizon=16, cond_dim=7, down_dims=(16, 32, 64), time_embed_dim=16)
    loss, terms = head.compute_loss(torch.randn(2, 16, 10), torch.randn(2, 7))
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert head.sample(torch.randn(2, 7), num_steps=2).shape == (2, 16, 10)


def test_horizon_must_be_a_power_of_two_multiple():
    with pytest.raises(ValueError, match="horizon 6"):
        CurveFlowHead(action_dim=10, horizon=6, cond_dim=7, down_dims=(16, 32, 64), time_embed_dim=16)


def test_reductions_agree_and_generator_reproduces():
    head = make_head(curvature_weight=0.5, init_std=1.0)
    x, c = batch()
    total, terms = head.compute_loss(x, c, generator=torch.Generator().manual_seed(1))
    per, terms_none = head.compute_loss(x, c, generator=torch.Generator().manual_seed(1), reduction="none")
    assert per.shape == (6,) and terms_none["flow_loss"].shape == (6,)
    assert terms["curvature_loss"].item() > 0
    torch.testing.assert_close(per.mean(), total)
    torch.testing.assert_close(terms_none["flow_loss"].mean(), terms["flow_loss"])
    torch.testing.assert_close(total, terms["flow_loss"] + terms["curvature_loss"])


def test_linear_head_loss_is_rectified_flow_and_has_no_curvature_term():
    head = make_head(schedule="linear", curvature_weight=1.0)
    x, c = batch()
    g = torch.Generator().manual_seed(2)
    total, terms = head.compute_loss(x, c, generator=g)
    assert terms["curvature_loss"].item() == 0.0
    g = torch.Generator().manual_seed(2)
    t = torch.rand(6, generator=g)
    eps = torch.randn(x.shape, generator=g)
    z = (1 - t)[:, None, None] * x + t[:, None, None] * eps
    expected = (head.unet(z, t, c) - (eps - x)).square().mean()
    torch.testing.assert_close(total, expected)


def test_zero_lambda_curved_has_zero_curvature_term_but_learnable_schedule():
    head = make_head(curvature_weight=0.0)
    x, c = batch()
    total, terms = head.compute_loss(x, c)
    assert terms["curvature_loss"].item() == 0.0
    total.backward()
    assert head.schedule.warp_a.logits.grad is not None


def test_sample_is_reproducible_and_matches_plain_integration():
    head = make_head(init_std=1.0).eval()
    _, c = batch(4)
    s1 = head.sample(c, generator=torch.Generator().manual_seed(5), num_steps=3, method="rk4")
    s2 = head.sample(c, generator=torch.Generator().manual_seed(5), num_steps=3, method="rk4")
    assert torch.equal(s1, s2)
    noise = torch.randn(4, 8, 3, generator=torch.Generator().manual_seed(5))
    s3 = head.sample(c, noise=noise, num_steps=3, method="rk4")
    assert torch.equal(s1, s3)
    with torch.no_grad():
        ref = integrate(lambda z, t: head.unet(z, torch.tensor(t), c), noise, num_steps=3, method="rk4")
    torch.testing.assert_close(s1, ref)


def test_sample_is_batch_independent():
    head = make_head().eval()
    _, c = batch(4)
    noise = torch.randn(4, 8, 3)
    full = head.sample(c, noise=noise, num_steps=2, method="heun")
    torch.testing.assert_close(head.sample(c[1:2], noise=noise[1:2], num_steps=2, method="heun"), full[1:2])


def test_trajectory_output():
    head = make_head().eval()
    out, traj = head.sample(torch.randn(2, 5), num_steps=4, return_trajectory=True)
    assert traj.shape == (5, 2, 8, 3) and torch.equal(traj[-1], out)


@pytest.mark.parametrize("schedule", ["linear", "curved"])
def test_a_few_training_steps_lower_the_loss(schedule):
    head = make_head(schedule=schedule, curvature_weight=0.1)
    x, c = batch(32, seed=3)
    x = x.cumsum(dim=1) * 0.3  # smooth chunks
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)

    def eval_loss():
        with torch.no_grad():
            return head.compute_loss(x, c, generator=torch.Generator().manual_seed(0))[0].item()

    before = eval_loss()
    g = torch.Generator().manual_seed(1)
    for _ in range(40):
        loss, _ = head.compute_loss(x, c, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert eval_loss() < 0.8 * before


def test_bad_inputs_raise():
    head = make_head()
    x, c = batch()
    with pytest.raises(ValueError, match=r"actions must be \(B, H, A\)"):
        head.compute_loss(x[:, :4], c)
    with pytest.raises(ValueError, match="cond must be"):
        head.compute_loss(x, c[:, :3])
    with pytest.raises(ValueError, match="noise must be"):
        head.sample(c, noise=torch.zeros(6, 8, 4))
    with pytest.raises(ValueError, match="reduction"):
        head.compute_loss(x, c, reduction="sum")
    for kw, match in [
        ({"solver": "ab2"}, "solver"),
        ({"time_sampling": "beta"}, "time_sampling"),
        ({"curvature_weight": -1.0}, "curvature_weight"),
        ({"schedule": "cosine"}, "schedule"),
    ]:
        with pytest.raises(ValueError, match=match):
            make_head(**kw)
    with pytest.raises(ValueError, match=r"curvature_method 'spline'.*\('finite_difference', 'analytic'\)"):
        make_head(curvature_method="spline")


def test_values_are_not_scanned_inside_the_head():
    """Only shapes are checked here: NaN scans happen once where data enters (``validation.py``)."""
    head = make_head()
    x, c = batch()
    bad = x.clone()
    bad[0, 0, 0] = float("nan")
    loss, _ = head.compute_loss(bad, c, reduction="none")
    assert torch.isnan(loss[0]) and torch.isfinite(loss[1:]).all()
    badc = c.clone()
    badc[1, 2] = float("inf")
    assert head.sample(badc, num_steps=1).shape == (6, 8, 3)


def test_from_config_passes_every_head_field():
    from types import SimpleNamespace

    from lerobot_curveflow.flow.unet import SinusoidalTimeEmbedding
    from lerobot_curveflow.modeling_curveflow import _head_from_config

    cfg = SimpleNamespace(
        horizon=8, flow_schedule="curved", curvature_weight=0.3, curvature_grid_size=16,
        curvature_method="analytic", time_sampling="stratified", num_inference_steps=4, solver="heun",
        down_dims=[16, 32], kernel_size=3, n_groups=4, time_embed_dim=16, head_objective="mean_velocity",
        mean_fraction=0.5, schedule_degree=4, schedule_max_warp=0.2, schedule_init_std=0.5, loss_power=0.5,
        time_scale=10.0, inference_time_grid=None, shortcut_levels=3, inference_dtype="bfloat16",
        inference_graph="traced",
    )  # fmt: skip
    head = _head_from_config(cfg, action_dim=3, cond_dim=5)
    assert (
        head.time_grid is None
    )  # a grid is for Euler steps of the velocity head (passed: test_configuration)
    assert (head.horizon, head.action_dim, head.cond_dim) == (8, 3, 5)
    assert (head.curvature_weight, head.curvature_grid_size, head.curvature_method) == (0.3, 16, "analytic")
    assert (head.time_sampling, head.num_inference_steps, head.solver) == ("stratified", 4, "heun")
    assert (head.objective, head.mean_fraction, head.loss_power) == ("mean_velocity", 0.5, 0.5)
    assert (head.shortcut_levels, head.inference_dtype, head.inference_graph) == (3, "bfloat16", "traced")
    scales = {m.scale for m in head.unet.modules() if isinstance(m, SinusoidalTimeEmbedding)}
    assert scales == {10.0}
    assert head.schedule.learnable
    for warp in (head.schedule.warp_a, head.schedule.warp_b):
        assert (warp.degree, warp.max_warp) == (4, 0.2) and warp.logits.shape == (4,)
        assert warp.logits.abs().sum() > 0  # init_std > 0: a random start, not the linear path
    # The same numbers as the keyword constructor (same modules, same order, same initialisation).
    torch.manual_seed(0)
    a = _head_from_config(cfg, action_dim=3, cond_dim=5)
    torch.manual_seed(0)
    b = CurveFlowHead(
        action_dim=3, horizon=8, cond_dim=5, curvature_weight=0.3, curvature_grid_size=16,
        curvature_method="analytic", time_sampling="stratified", num_inference_steps=4, solver="heun",
        down_dims=(16, 32), kernel_size=3, n_groups=4, time_embed_dim=16, objective="mean_velocity",
        mean_fraction=0.5, degree=4, max_warp=0.2, init_std=0.5, loss_power=0.5, time_scale=10.0,
        shortcut_levels=3, inference_dtype="bfloat16", inference_graph="traced",
    )  # fmt: skip
    sa, sb = a.state_dict(), b.state_dict()
    assert list(sa) == list(sb) and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_the_heads_time_grid_is_used_at_its_own_step_count_only():
    grid = [1.0, 0.3, 0.0]
    head = make_head(num_inference_steps=2, time_grid=grid)
    plain = make_head(num_inference_steps=2)
    _, c = batch()
    noise = torch.randn(6, 8, 3, generator=torch.Generator().manual_seed(3))
    default = head.sample(c, noise=noise)
    assert torch.equal(default, plain.sample(c, noise=noise, grid=grid))
    assert not torch.allclose(default, plain.sample(c, noise=noise))  # the uniform grid differs
    assert torch.equal(head.sample(c, noise=noise, num_steps=4), plain.sample(c, noise=noise, num_steps=4))
    assert torch.equal(head.sample(c, noise=noise, grid=[1.0, 0.5, 0.0]), plain.sample(c, noise=noise))
    assert torch.equal(
        head.sample(c, noise=noise, method="heun"), plain.sample(c, noise=noise, method="heun")
    )
    with pytest.raises(ValueError, match="Euler steps of the velocity head"):
        make_head(num_inference_steps=2, time_grid=grid, solver="heun")
    with pytest.raises(ValueError, match="Euler steps of the velocity head"):
        make_head(num_inference_steps=2, time_grid=grid, objective="mean_velocity")
    with pytest.raises(ValueError, match="num_steps \\+ 1 = 3"):
        make_head(num_inference_steps=2, time_grid=[1.0, 0.0])
    with pytest.raises(ValueError, match="strictly monotone"):
        make_head(num_inference_steps=2, time_grid=[1.0, 1.0, 0.0])


@pytest.mark.parametrize("schedule", ["linear", "curved"])
@pytest.mark.parametrize("objective", ["mean_velocity", "shortcut"])
def test_one_step_training_lowers_the_loss_and_composes_with_the_schedule(objective, schedule):
    torch.manual_seed(0)
    head = CurveFlowHead(**SMALL, objective=objective, schedule=schedule, mean_fraction=0.5)
    g = torch.Generator().manual_seed(1)
    x = torch.randn(16, 8, 3, generator=g) * 0.5 + 1.0
    c = torch.randn(16, 5, generator=g)
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    losses = []
    for i in range(40):
        loss, terms = head.compute_loss(x, c, generator=torch.Generator().manual_seed(0))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        if schedule == "curved" and i == 0:  # the schedule gets gradients (through v and z_t), eq. 23 is on
            grads = [p.grad for p in head.schedule.parameters()]
            assert any(gr is not None and gr.abs().max() > 0 for gr in grads)
    assert sum(losses[-5:]) / 5 < 0.6 * sum(losses[:5]) / 5
    if (
        schedule == "curved"
    ):  # straight at the start (eq. 23 = 0 there); trained, the path bends and eq. 23 acts
        assert terms["curvature_loss"] > 0


@pytest.mark.parametrize("objective", ["mean_velocity", "shortcut"])
def test_interval_rows_alone_send_gradient_to_the_schedule(objective):
    torch.manual_seed(0)
    head = CurveFlowHead(
        **SMALL, objective=objective, schedule="curved", mean_fraction=1.0, curvature_weight=0.0
    )
    loss, _ = head.compute_loss(
        torch.randn(8, 8, 3), torch.randn(8, 5), generator=torch.Generator().manual_seed(0)
    )
    loss.backward()
    assert any(p.grad is not None and p.grad.abs().max() > 0 for p in head.schedule.parameters())


@pytest.mark.parametrize("objective", ["mean_velocity", "shortcut"])
def test_a_one_step_head_with_no_interval_rows_is_eq_24(objective):
    torch.manual_seed(0)
    head = CurveFlowHead(**SMALL, objective=objective, mean_fraction=0.0, schedule="linear")
    x, c = torch.randn(4, 8, 3), torch.randn(4, 5)
    loss, _ = head.compute_loss(x, c, generator=torch.Generator().manual_seed(3))
    g = torch.Generator().manual_seed(3)  # the head's first two draws: t, eps
    t = torch.rand(4, generator=g)
    eps = torch.randn(4, 8, 3, generator=g)
    z = (1 - t).reshape(-1, 1, 1) * x + t.reshape(-1, 1, 1) * eps
    pred = head.unet(z, t, c, torch.zeros(4))
    torch.testing.assert_close(loss, (pred - (eps - x)).square().mean(), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("objective", ["mean_velocity", "shortcut"])
def test_one_step_sampling_is_the_jump_from_noise_and_is_deterministic_given_the_noise(objective):
    torch.manual_seed(0)
    head = CurveFlowHead(**SMALL, objective=objective)
    c = torch.randn(3, 5)
    noise = torch.randn(3, 8, 3)
    x = head.sample(c, num_steps=1, noise=noise)
    with torch.no_grad():
        expected = noise - head.unet(noise, torch.ones(3), c, torch.ones(3))
    torch.testing.assert_close(x, expected, rtol=1e-6, atol=1e-6)
    assert torch.equal(head.sample(c, num_steps=1, noise=noise), x)
    assert not torch.equal(head.sample(c, num_steps=1, noise=torch.randn(3, 8, 3)), x)
    two = head.sample(c, num_steps=2, noise=noise, return_trajectory=True)[1]
    with torch.no_grad():
        half = torch.full((3,), 0.5)
        mid = noise - 0.5 * head.unet(noise, torch.ones(3), c, half)
        end = mid - 0.5 * head.unet(mid, half, c, half)
    torch.testing.assert_close(two[1], mid, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(two[2], end, rtol=1e-6, atol=1e-6)
