"""Properties of the learnable schedule a(t), b(t) (eq. 21) in float64 for random parameters."""

import pytest
import torch

from lerobot_curveflow.flow.schedule import SCHEDULES, CurvedSchedule, bernstein_basis, make_schedule


def random_schedule(seed: int, *, degree: int = 6, max_warp: float = 0.3) -> CurvedSchedule:
    torch.manual_seed(seed)
    s = CurvedSchedule(degree=degree, max_warp=max_warp).double()
    with torch.no_grad():
        for warp in (s.warp_a, s.warp_b):
            warp.logits.copy_(3.0 * torch.randn(degree))
            warp.scale_logit.copy_(3.0 * torch.randn(()))
    return s


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("degree", [2, 3, 7])
def test_boundary_conditions_exact(seed, degree):
    s = random_schedule(seed, degree=degree)
    v = s.derivatives(torch.tensor([0.0, 1.0], dtype=torch.float64))
    assert v.a[0].item() == 1.0 and v.b[0].item() == 0.0
    assert v.a[1].item() == 0.0 and v.b[1].item() == 1.0


def test_boundary_conditions_exact_float32():
    s = random_schedule(0).float()
    a, b = s(torch.tensor([0.0, 1.0]))
    assert a.tolist() == [1.0, 0.0] and b.tolist() == [0.0, 1.0]


def test_zero_parameters_are_exactly_linear():
    t = torch.rand(1000, dtype=torch.float64)
    for s in (CurvedSchedule().double(), make_schedule("linear").double()):
        v = s.derivatives(t)
        assert torch.equal(v.a, 1.0 - t) and torch.equal(v.b, t)
        assert torch.equal(v.a_dot, -torch.ones_like(t)) and torch.equal(v.b_dot, torch.ones_like(t))
        assert torch.equal(v.a_ddot, torch.zeros_like(t)) and torch.equal(v.b_ddot, torch.zeros_like(t))


def test_linear_switch_has_no_trainable_parameters_but_same_state_keys():
    lin, cur = make_schedule("linear"), make_schedule("curved")
    assert not any(p.requires_grad for p in lin.parameters())
    assert lin.is_linear and not cur.is_linear
    assert set(lin.state_dict()) == set(cur.state_dict())


@pytest.mark.parametrize("seed", range(4))
def test_derivatives_match_finite_differences(seed):
    s = random_schedule(seed, degree=7)
    t = torch.linspace(0.01, 0.99, 101, dtype=torch.float64)
    h = 1e-5
    v, vp, vm = s.derivatives(t), s.derivatives(t + h), s.derivatives(t - h)
    for f, df, ddf in (("a", "a_dot", "a_ddot"), ("b", "b_dot", "b_ddot")):
        fd1 = (getattr(vp, f) - getattr(vm, f)) / (2 * h)
        fd2 = (getattr(vp, f) - 2 * getattr(v, f) + getattr(vm, f)) / h**2
        torch.testing.assert_close(getattr(v, df), fd1, rtol=0, atol=1e-8)
        torch.testing.assert_close(getattr(v, ddf), fd2, rtol=0, atol=1e-4)
        # second derivative from the exact first derivative, tighter
        fd12 = (getattr(vp, df) - getattr(vm, df)) / (2 * h)
        torch.testing.assert_close(getattr(v, ddf), fd12, rtol=0, atol=1e-7)


def test_derivatives_match_autograd():
    s = random_schedule(7)
    t = torch.rand(64, dtype=torch.float64, requires_grad=True)
    v = s.derivatives(t)
    for f, df, ddf in (("a", "a_dot", "a_ddot"), ("b", "b_dot", "b_ddot")):
        (d1,) = torch.autograd.grad(getattr(v, f).sum(), t, create_graph=True)
        (d2,) = torch.autograd.grad(d1.sum(), t, retain_graph=True)
        torch.testing.assert_close(d1, getattr(v, df))
        torch.testing.assert_close(d2, getattr(v, ddf))


@pytest.mark.parametrize("seed", range(6))
def test_valid_interpolation_bounds(seed):
    max_warp = 0.3
    s = random_schedule(seed, max_warp=max_warp)
    t = torch.linspace(0, 1, 2001, dtype=torch.float64)
    v = s.derivatives(t)
    assert (v.a >= 0).all() and (v.a <= 1).all() and (v.b >= 0).all() and (v.b <= 1).all()
    assert (v.a_dot <= -(1 - max_warp)).all() and (v.b_dot >= 1 - max_warp).all()
    assert (v.a + v.b > 1 - 2 * max_warp).all()
    assert (v.a.square() + v.b.square() > (1 - 2 * max_warp) ** 2 / 2).all()


def test_bernstein_basis_partition_of_unity_and_exact_end_zeros():
    t = torch.tensor([0.0, 0.3, 1.0], dtype=torch.float64)
    basis = bernstein_basis(t, 5)
    torch.testing.assert_close(basis.sum(-1), torch.ones(3, dtype=torch.float64))
    assert torch.equal(basis[0], torch.eye(6, dtype=torch.float64)[0])
    assert torch.equal(basis[2], torch.eye(6, dtype=torch.float64)[5])


def test_gradients_reach_schedule_parameters():
    s = random_schedule(3).float()
    v = s.derivatives(torch.rand(32))
    (v.a * v.b_dot).sum().backward()
    assert s.warp_a.logits.grad.abs().sum() > 0 and s.warp_b.scale_logit.grad.abs() > 0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"degree": 1}, "degree"), ({"max_warp": 0.5}, "max_warp"), ({"max_warp": 0.0}, "max_warp")],
)
def test_bad_options_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CurvedSchedule(**kwargs)


def test_unknown_schedule_name_raises():
    with pytest.raises(ValueError, match=r"unknown schedule 'cosine'.*\('curved', 'linear'\)"):
        make_schedule("cosine")


@pytest.mark.parametrize("name", SCHEDULES)
def test_make_schedule_options_reach_the_warps(name):
    """degree, max_warp and init_std (``--policy.schedule_*``) set both warps; "linear" ignores init_std."""
    torch.manual_seed(0)
    s = make_schedule(name, degree=4, max_warp=0.2, init_std=1.0)
    for warp in (s.warp_a, s.warp_b):
        assert (warp.degree, warp.max_warp, warp.logits.shape) == (4, 0.2, (4,))
        assert bool((warp.logits != 0).any()) == (name == "curved")
    assert s.learnable == (name == "curved")
