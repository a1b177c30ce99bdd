"""The fused AdamW preset: registered for train configs, same update as LeRobot's AdamW, resumable."""

from dataclasses import dataclass

import draccus
import pytest
import torch
from lerobot.optim import AdamWConfig
from lerobot.optim.optimizers import OptimizerConfig, load_optimizer_state, save_optimizer_state

from lerobot_curveflow.configuration_curveflow import CurveFlowConfig
from lerobot_curveflow.optim import FusedAdamWConfig


def _model(seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Linear(5, 7), torch.nn.Mish(), torch.nn.Linear(7, 3)).double()


def _train(opt_cfg: AdamWConfig, steps: int, model: torch.nn.Module | None = None, opt=None, gen=None):
    model = model or _model()
    opt = opt or opt_cfg.build(model.parameters())
    gen = gen or torch.Generator().manual_seed(1)
    for _ in range(steps):
        x = torch.randn(11, 5, generator=gen, dtype=torch.float64)
        model(x).pow(2).mean().backward()
        opt.step()
        opt.zero_grad()
    return model, opt


def test_preset_is_fused_on_cpu_unless_switched_off():
    opt = CurveFlowConfig(device="cpu").get_optimizer_preset()
    assert isinstance(opt, FusedAdamWConfig) and opt.fused is True and opt.type == "curveflow_adamw"
    assert opt.build(_model().parameters()).defaults["fused"] is True
    off = CurveFlowConfig(device="cpu", optimizer_fused=False).get_optimizer_preset()
    assert off.fused is None and off.build(_model().parameters()).defaults["fused"] is None
    on_cuda = CurveFlowConfig(device="cpu")
    on_cuda.device = "cuda:0"  # (no GPU here: __post_init__ would switch it back to cpu)
    assert on_cuda.get_optimizer_preset().fused is None  # PyTorch's multi-tensor default there


def test_fused_false_leaves_pytorchs_default():
    # torch's fused=False would also switch its multi-tensor default off on CUDA.
    built = FusedAdamWConfig(fused=False).build(_model().parameters())
    assert built.defaults["fused"] is None and built.defaults["foreach"] is None


@dataclass
class _TrainConfig:  # the optimizer field of LeRobot's TrainPipelineConfig, as train_config.json stores it
    optimizer: OptimizerConfig | None = None


def test_train_config_round_trip_finds_the_registered_type():
    cfg = _TrainConfig(CurveFlowConfig(device="cpu", optimizer_lr=3e-4).get_optimizer_preset())
    encoded = draccus.encode(cfg)
    assert encoded["optimizer"]["type"] == "curveflow_adamw" and encoded["optimizer"]["fused"] is True
    decoded = draccus.decode(_TrainConfig, encoded)
    assert isinstance(decoded.optimizer, FusedAdamWConfig) and decoded == cfg


def test_fused_update_equals_lerobots_adamw_in_float64():
    kw = dict(lr=1e-2, betas=(0.95, 0.999), eps=1e-8, weight_decay=1e-2, grad_clip_norm=10.0)
    fused, _ = _train(FusedAdamWConfig(**kw), steps=20)
    plain, _ = _train(AdamWConfig(**kw), steps=20)
    start = _model()
    for f, p, s in zip(fused.parameters(), plain.parameters(), start.parameters(), strict=True):
        assert (f - s).abs().max() > 1e-3  # it trained
        torch.testing.assert_close(f, p, rtol=0, atol=1e-12)


@pytest.mark.parametrize("fused", [True, None])
def test_resume_through_lerobots_state_files_continues_the_run(fused, tmp_path):
    cfg = FusedAdamWConfig(fused=fused, lr=1e-2, weight_decay=1e-2)
    gen = torch.Generator().manual_seed(1)
    model, opt = _train(cfg, steps=5, gen=gen)
    save_optimizer_state(opt, tmp_path)
    resumed = load_optimizer_state(cfg.build(model.parameters()), tmp_path)
    assert resumed.defaults["fused"] is fused and resumed.param_groups[0]["fused"] is fused
    model, _ = _train(cfg, steps=5, model=model, opt=resumed, gen=gen)
    reference, _ = _train(cfg, steps=10)
    for m, r in zip(model.parameters(), reference.parameters(), strict=True):
        torch.testing.assert_close(m, r, rtol=0, atol=0)


def test_resume_into_another_fused_setting_is_refused(tmp_path):
    """``fused`` is fixed for a run: LeRobot's loader checks the saved param groups' types."""
    model, opt = _train(FusedAdamWConfig(fused=True), steps=2)
    save_optimizer_state(opt, tmp_path)
    with pytest.raises(TypeError):
        load_optimizer_state(FusedAdamWConfig(fused=None).build(model.parameters()), tmp_path)
