"""The U-Net's sampling copies (bfloat16; a traced graph): convolutions as matrix products, the cache, the
head options."""

import copy
import pickle

import pytest
import torch
from torch import nn

from lerobot_curveflow.flow.head import CurveFlowHead
from lerobot_curveflow.flow.lowp import (
    MAX_TRACED_SHAPES,
    MatmulConv1d,
    MatmulConvTranspose1d,
    TracedSolverStep,
    low_precision_copy,
)
from lerobot_curveflow.flow.unet import ConditionalUnet1d

SMALL = dict(
    action_dim=3, horizon=8, cond_dim=5, down_dims=(16, 32), kernel_size=3, n_groups=4, time_embed_dim=16
)


@pytest.mark.parametrize(
    ("c_in", "c_out", "k", "stride", "padding", "length", "bias"),
    [(6, 5, 5, 1, 2, 8, True), (6, 6, 3, 2, 1, 8, True), (6, 4, 1, 1, 0, 7, True), (3, 4, 3, 2, 1, 5, False)],
)
def test_the_matrix_product_is_the_convolution(c_in, c_out, k, stride, padding, length, bias):
    torch.manual_seed(0)
    conv = nn.Conv1d(c_in, c_out, k, stride=stride, padding=padding, bias=bias).double()
    x = torch.randn(3, c_in, length, dtype=torch.float64)
    torch.testing.assert_close(MatmulConv1d(conv, dtype=torch.float64)(x), conv(x), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(
    ("k", "stride", "padding", "bias"), [(4, 2, 1, True), (3, 1, 1, True), (5, 3, 0, False)]
)
def test_the_product_and_overlap_add_is_the_transposed_convolution(k, stride, padding, bias):
    torch.manual_seed(0)
    conv = nn.ConvTranspose1d(6, 5, k, stride=stride, padding=padding, bias=bias).double()
    x = torch.randn(2, 6, 4, dtype=torch.float64)
    out = MatmulConvTranspose1d(conv, dtype=torch.float64)(x)
    assert out.shape == conv(x).shape
    torch.testing.assert_close(out, conv(x), rtol=1e-12, atol=1e-12)


def test_unsupported_convolutions_are_refused_by_name():
    with pytest.raises(ValueError, match="groups=1"):
        MatmulConv1d(nn.Conv1d(4, 4, 3, groups=2), dtype=torch.float32)
    with pytest.raises(ValueError, match="output_padding"):
        MatmulConvTranspose1d(nn.ConvTranspose1d(4, 4, 3, stride=2, output_padding=1), dtype=torch.float32)


def test_a_float64_copy_is_the_unet_and_a_bfloat16_copy_is_close():
    torch.manual_seed(0)
    unet = ConditionalUnet1d(input_dim=3, cond_dim=5, down_dims=(16, 32), kernel_size=3, n_groups=4,
                             time_embed_dim=16).double()  # fmt: skip
    z, c = torch.randn(2, 8, 3, dtype=torch.float64), torch.randn(2, 5, dtype=torch.float64)
    film = unet.film(torch.tensor([0.3, 0.9], dtype=torch.float64), c)
    with torch.no_grad():
        ref = unet.forward_with_film(z, film)
        same = low_precision_copy(unet, torch.float64)
        torch.testing.assert_close(same.forward_with_film(z, film), ref, rtol=1e-12, atol=1e-12)
        low = low_precision_copy(unet, torch.bfloat16)
        out = low.forward_with_film(z.bfloat16(), [f.bfloat16() for f in film]).double()
    assert all(p.dtype == torch.bfloat16 for p in low.state_dict().values())
    assert not any(isinstance(m, nn.Conv1d | nn.ConvTranspose1d) for m in low.modules())
    rel = ((out - ref).norm() / ref.norm()).item()
    assert 0 < rel < 0.05  # bfloat16 (8 mantissa bits) is not float64, and not far from it


@pytest.mark.parametrize("objective", ["velocity", "shortcut"])
def test_bfloat16_sampling_is_close_deterministic_and_follows_weight_changes(objective):
    torch.manual_seed(0)
    head = CurveFlowHead(**SMALL, objective=objective, inference_dtype="bfloat16")
    torch.manual_seed(0)
    ref = CurveFlowHead(**SMALL, objective=objective)
    c, noise = torch.randn(4, 5), torch.randn(4, 8, 3)
    for steps in (1, 4):
        low, full = head.sample(c, num_steps=steps, noise=noise), ref.sample(c, num_steps=steps, noise=noise)
        assert low.dtype == torch.float32 and torch.equal(head.sample(c, num_steps=steps, noise=noise), low)
        assert 0 < ((low - full).norm() / full.norm()).item() < 0.05
    assert head.state_dict().keys() == ref.state_dict().keys()  # the copy is not saved
    copy_before = head._solver_network()[0]
    assert head._solver_network()[0] is copy_before  # cached while the weights stay
    with torch.no_grad():  # an in-place update (as the EMA's lerp_ or load_state_dict's copy_) rebuilds it
        for p, q in zip(head.unet.parameters(), ref.unet.parameters(), strict=True):
            p.mul_(0.5)
            q.mul_(0.5)
    assert head._solver_network()[0] is not copy_before
    low, full = head.sample(c, num_steps=1, noise=noise), ref.sample(c, num_steps=1, noise=noise)
    assert ((low - full).norm() / full.norm()).item() < 0.05


def test_an_unknown_inference_dtype_raises():
    with pytest.raises(ValueError, match="inference_dtype"):
        CurveFlowHead(**SMALL, inference_dtype="float16")


def test_the_copy_is_rebuilt_on_load_moves_and_by_hand_kept_across_mode_switches_and_never_pickled():
    torch.manual_seed(0)
    head = CurveFlowHead(**SMALL, inference_dtype="bfloat16")
    other = CurveFlowHead(**SMALL)  # other weights
    c, noise = torch.randn(2, 5), torch.randn(2, 8, 3)
    head.sample(c, num_steps=1, noise=noise)
    built = head._solver_network()[0]
    head.load_state_dict(other.state_dict())  # copy_ bumps every version
    assert head._solver_network()[0] is not built
    low, full = head.sample(c, num_steps=1, noise=noise), other.sample(c, num_steps=1, noise=noise)
    assert ((low - full).norm() / full.norm()).item() < 0.05
    for switch in (lambda: head.to("cpu"), lambda: head.double().float()):
        built = head._solver_network()[0]
        switch()
        assert head._solver_network()[0] is not built
    built = head._solver_network()[0]
    head.train()
    head.eval()
    assert head._solver_network()[0] is built  # the same weights: the same copy
    built = head._solver_network()[0]
    with torch.no_grad():  # a write through .data bumps no version: clear_inference_cache() is the way
        for p in head.unet.parameters():
            p.data.mul_(0.5)
    assert head._solver_network()[0] is built
    head.clear_inference_cache()
    with torch.no_grad():
        for p in other.unet.parameters():
            p.mul_(0.5)
    low, full = head.sample(c, num_steps=1, noise=noise), other.sample(c, num_steps=1, noise=noise)
    assert ((low - full).norm() / full.norm()).item() < 0.05
    assert head._lowp_cache is not None
    assert copy.deepcopy(head)._lowp_cache is None
    assert pickle.loads(pickle.dumps(head))._lowp_cache is None


def test_a_head_built_under_inference_mode_samples_in_bfloat16_and_follows_a_load():
    c, noise = torch.randn(2, 5), torch.randn(2, 8, 3)
    torch.manual_seed(1)
    other = CurveFlowHead(**SMALL)
    with torch.inference_mode():
        torch.manual_seed(0)
        head = CurveFlowHead(**SMALL, inference_dtype="bfloat16")
        torch.manual_seed(0)
        ref = CurveFlowHead(**SMALL)
        for _ in range(2):
            low, full = head.sample(c, num_steps=2, noise=noise), ref.sample(c, num_steps=2, noise=noise)
            assert low.dtype == torch.float32
            assert 0 < ((low - full).norm() / full.norm()).item() < 0.05
            head.load_state_dict(other.state_dict())  # in place, no version counter: the hook drops the copy
            ref.load_state_dict(other.state_dict())


def test_a_compiled_module_is_copied_and_a_compiled_head_pickles():
    torch.manual_seed(0)
    head = CurveFlowHead(**SMALL, inference_dtype="bfloat16")
    head.unet.compile()  # stores _compiled_call_impl on the instance; nothing is compiled until called
    assert not any(isinstance(m, nn.Conv1d) for m in low_precision_copy(head.unet, torch.bfloat16).modules())
    head.compile()
    assert pickle.loads(pickle.dumps(head))._lowp_cache is None


def test_a_module_with_a_replaced_method_is_refused_by_name():
    unet = ConditionalUnet1d(input_dim=3, cond_dim=5, down_dims=(16, 32), kernel_size=3, n_groups=4,
                             time_embed_dim=16)  # fmt: skip
    unet.forward_with_film = lambda z, film: z  # as torch.compile(unet.forward_with_film) would be bound
    with pytest.raises(ValueError, match="forward_with_film"):
        low_precision_copy(unet, torch.bfloat16)


@pytest.mark.parametrize("objective", ["velocity", "shortcut"])
def test_traced_sampling_is_eager_sampling_in_float64_at_every_batch_size(objective, caplog):
    torch.manual_seed(0)
    head = CurveFlowHead(**SMALL, objective=objective, inference_graph="traced").double().eval()
    torch.manual_seed(0)
    ref = CurveFlowHead(**SMALL, objective=objective).double()
    for batch in (4, 1, 4):
        c, noise = torch.randn(batch, 5, dtype=torch.float64), torch.randn(batch, 8, 3, dtype=torch.float64)
        for steps in (1, 3):
            out = head.sample(c, num_steps=steps, noise=noise)
            assert out.dtype == torch.float64
            torch.testing.assert_close(
                out, ref.sample(c, num_steps=steps, noise=noise), rtol=1e-10, atol=1e-10
            )
    step = head._solver_network()[0]
    assert isinstance(step, TracedSolverStep) and step.traced  # graphs, not the untraced fallback
    assert len(step._graphs) == 2  # one per batch size, reused
    assert all(isinstance(g, torch.jit.ScriptModule) for g in step._graphs.values())
    assert "could not trace" not in caplog.text
    assert head.state_dict().keys() == ref.state_dict().keys()  # nothing of the graphs is saved


def test_traced_sampling_follows_updates_loads_and_mode_switches_without_tracing_again():
    torch.manual_seed(0)
    head = CurveFlowHead(**SMALL, inference_graph="traced").eval()
    torch.manual_seed(0)
    ref = CurveFlowHead(**SMALL)
    c, noise = torch.randn(2, 5), torch.randn(2, 8, 3)

    def same():
        torch.testing.assert_close(
            head.sample(c, num_steps=2, noise=noise), ref.sample(c, num_steps=2, noise=noise)
        )

    same()
    step = head._solver_network()[0]
    graph = next(iter(step._graphs.values()))
    assert isinstance(graph, torch.jit.ScriptModule)
    with torch.no_grad():  # as an optimiser step or the EMA's lerp_
        for p, q in zip(head.unet.parameters(), ref.unet.parameters(), strict=True):
            p.mul_(0.5)
            q.mul_(0.5)
    same()
    head.train()  # sampled in training mode too (the same graph), and across eval() calls
    same()
    head.eval()
    torch.manual_seed(3)
    other = CurveFlowHead(**SMALL)
    ref.load_state_dict(other.state_dict())
    head.load_state_dict(other.state_dict())  # the head's own load
    same()
    ref.load_state_dict(CurveFlowHead(**SMALL).state_dict())
    head.unet.load_state_dict(ref.unet.state_dict(), assign=True)  # new tensors, not copied into
    same()
    assert head._solver_network()[0] is step and list(step._graphs.values()) == [graph]  # never traced again
    assert pickle.loads(pickle.dumps(head))._lowp_cache is None


def test_a_head_made_under_inference_mode_follows_loads_into_its_inference_tensors():
    c, noise = torch.randn(2, 5), torch.randn(2, 8, 3)
    with torch.inference_mode():  # every weight an inference tensor: no version to bump
        torch.manual_seed(0)
        head = CurveFlowHead(**SMALL, inference_graph="traced").eval()
        head.sample(c, num_steps=2, noise=noise)
        step = head._solver_network()[0]
        for seed, into_unet in ((5, False), (6, True)):
            torch.manual_seed(seed)
            other = CurveFlowHead(**SMALL)
            if into_unet:
                head.unet.load_state_dict(other.unet.state_dict())
            else:
                head.load_state_dict(other.state_dict())
            torch.testing.assert_close(
                head.sample(c, num_steps=2, noise=noise), other.sample(c, num_steps=2, noise=noise)
            )
        assert head._solver_network()[0] is step and step.traced


def test_a_new_unet_gets_its_own_traced_step():
    torch.manual_seed(0)
    head = CurveFlowHead(**SMALL, inference_graph="traced").eval()
    c, noise = torch.randn(2, 5), torch.randn(2, 8, 3)
    head.sample(c, num_steps=2, noise=noise)
    step = head._solver_network()[0]
    for widths in ((16, 32), (8, 16)):  # the same structure, then another one
        torch.manual_seed(1)
        ref = CurveFlowHead(**dict(SMALL, down_dims=widths))
        head.unet = copy.deepcopy(ref.unet)
        torch.testing.assert_close(
            head.sample(c, num_steps=2, noise=noise), ref.sample(c, num_steps=2, noise=noise)
        )
        assert head._solver_network()[0] is not step
        step = head._solver_network()[0]


def test_the_eager_option_drops_the_copy():
    torch.manual_seed(0)
    head = CurveFlowHead(**SMALL, inference_graph="traced")
    assert isinstance(head._solver_network()[0], TracedSolverStep)
    head.inference_graph = "eager"
    assert head._solver_network()[0] is head.unet and head._lowp_cache is None


def test_traced_bfloat16_sampling_is_the_bfloat16_copy():
    torch.manual_seed(0)
    head = CurveFlowHead(**SMALL, inference_dtype="bfloat16", inference_graph="traced").eval()
    torch.manual_seed(0)
    ref = CurveFlowHead(**SMALL, inference_dtype="bfloat16")
    c, noise = torch.randn(2, 5), torch.randn(2, 8, 3)
    out = head.sample(c, num_steps=2, noise=noise)
    assert out.dtype == torch.float32 and head._solver_network()[0].traced
    torch.testing.assert_close(out, ref.sample(c, num_steps=2, noise=noise), rtol=1e-2, atol=1e-2)


def test_a_traced_step_checks_its_inputs_and_traces_a_few_shapes(caplog):
    unet = ConditionalUnet1d(input_dim=3, cond_dim=5, down_dims=(16, 32), kernel_size=3, n_groups=4,
                             time_embed_dim=16)  # fmt: skip
    step = TracedSolverStep(low_precision_copy(unet, torch.float32))
    film = unet.film(torch.tensor([0.5]), torch.randn(1, 5))
    with pytest.raises(ValueError, match="horizon 5"):
        step.forward_with_film(torch.randn(1, 5, 3), film)
    assert not step._graphs and not step.traced
    with caplog.at_level("WARNING", logger="lerobot_curveflow.flow.lowp"):
        for batch in range(1, MAX_TRACED_SHAPES + 3):  # further shapes run untraced, with one warning
            x = torch.randn(batch, 8, 3)
            film_b = unet.film(torch.full((batch,), 0.5), torch.randn(batch, 5))
            with torch.no_grad():
                torch.testing.assert_close(
                    step.forward_with_film(x, film_b), unet.forward_with_film(x, film_b)
                )
    assert len(step._graphs) == MAX_TRACED_SHAPES and step.traced
    assert caplog.text.count("input shapes traced") == 1
    assert not step.can_refresh(low_precision_copy(unet, torch.float64))
    with pytest.raises(ValueError, match="same U-Net"):
        step.refresh(low_precision_copy(unet, torch.float64))
    with pytest.raises(ValueError, match="inference_graph"):
        CurveFlowHead(**SMALL, inference_graph="frozen")


def test_a_step_that_cannot_be_traced_warns_and_samples_untraced(monkeypatch, caplog):
    torch.manual_seed(0)
    head = CurveFlowHead(**SMALL, inference_graph="traced").eval()
    torch.manual_seed(0)
    ref = CurveFlowHead(**SMALL)

    def no_torchscript(*args, **kwargs):
        raise RuntimeError("TorchScript is not available")

    monkeypatch.setattr(torch.jit, "trace", no_torchscript)
    c, noise = torch.randn(2, 5), torch.randn(2, 8, 3)
    with caplog.at_level("WARNING", logger="lerobot_curveflow.flow.lowp"):
        out = head.sample(c, num_steps=2, noise=noise)
    assert "could not trace" in caplog.text and "TorchScript is not available" in caplog.text
    assert not head._solver_network()[0].traced
    torch.testing.assert_close(out, ref.sample(c, num_steps=2, noise=noise))
    caplog.clear()
    step = head._solver_network()[0]
    with pytest.raises(RuntimeError), caplog.at_level("WARNING", logger="lerobot_curveflow.flow.lowp"):
        step.forward_with_film(torch.randn(2, 8, 4), head.unet.film(torch.ones(2), c))  # a bad input
    assert "could not trace" not in caplog.text and len(step._graphs) == 1  # its own error, nothing cached
