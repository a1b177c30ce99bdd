"""curveflow-fit-grid: a checkpoint's Euler time grid fitted to its NFE on its own dataset's conditions."""

import json

import pytest
import torch
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

from lerobot_curveflow.configuration_curveflow import CurveFlowConfig
from lerobot_curveflow.flow.solver import integrate
from lerobot_curveflow.flow.time_grid import euler_on_grid
from lerobot_curveflow.modeling_curveflow import CurveFlowPolicy
from lerobot_curveflow.sampler_grid import dataset_conditions, fit_checkpoint, main

TINY = dict(
    device="cpu", down_dims=(16, 32), horizon=8, n_action_steps=4, drop_n_last_frames=3, num_points=64,
    dp3_channels=(16, 32), dp3_out_channels=16, time_embed_dim=16, use_ema=False,
    schedule_init_std=1.0,  # a curved start: the learned field is not straight, so the grid has work to do
)  # fmt: skip


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, make_tiny_dataset):
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    base = tmp_path_factory.mktemp("grid")
    root = base / "fetch_push"
    make_tiny_dataset(root, num_points=64)
    meta = LeRobotDatasetMetadata("local/fetch_push", root=root)
    cfg = CurveFlowConfig(**TINY)
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    ckpt = base / "ckpt"
    for part in (policy, pre, post):
        part.save_pretrained(ckpt)
    return root, ckpt


def _euler_error(head, cond, noise, grid):
    def velocity(z, t):
        return head.unet(z, t, cond)

    with torch.no_grad():
        fine = integrate(lambda z, t: velocity(z, torch.full((z.shape[0],), t)), noise, num_steps=64, method="rk4")
        return float((euler_on_grid(velocity, noise, torch.tensor(grid)) - fine).square().mean())


def test_the_fitted_grid_is_saved_used_and_closer_to_the_fine_solve(checkpoint, tmp_path):
    root, ckpt = checkpoint
    out = tmp_path / "fitted"
    grid = fit_checkpoint(ckpt, dataset_root=root, nfe=2, output=out, windows=16, seed=0)
    assert len(grid) == 3 and (grid[0], grid[-1]) == (1.0, 0.0) and 0.0 < grid[1] < 1.0 and grid[1] != 0.5
    saved = json.loads((out / "config.json").read_text())
    assert (saved["num_inference_steps"], saved["inference_time_grid"]) == (2, grid)
    assert json.loads((ckpt / "config.json").read_text())["inference_time_grid"] is None  # original kept
    assert (out / "policy_preprocessor.json").exists() and (out / "model.safetensors").exists()

    policy = CurveFlowPolicy.from_pretrained(out)
    head = policy._inference_model().head
    assert head.time_grid == grid
    orig = CurveFlowPolicy.from_pretrained(ckpt)._inference_model().head
    sd, sd0 = head.state_dict(), orig.state_dict()
    assert all(torch.equal(sd[k], sd0[k]) for k in sd)  # same weights, only the sampler changed

    from lerobot.policies.factory import make_pre_post_processors

    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(out))
    cond = dataset_conditions(policy, pre, root, windows=16, seed=0)
    assert cond.shape == (16, head.cond_dim)
    noise = torch.randn((16, head.horizon, head.action_dim), generator=torch.Generator().manual_seed(1))
    assert torch.equal(head.sample(cond, noise=noise), head.sample(cond, noise=noise, grid=grid))
    # On the conditions and noise it was fitted on, the fitted grid's Euler error is below the uniform one's.
    assert _euler_error(head, cond, noise, grid) < _euler_error(head, cond, noise, [1.0, 0.5, 0.0])


def test_bad_requests_are_named(checkpoint, tmp_path, capsys):
    root, ckpt = checkpoint
    with pytest.raises(ValueError, match="--output must differ"):
        fit_checkpoint(ckpt, dataset_root=root, nfe=2, output=ckpt)
    main(["--checkpoint", str(ckpt), "--dataset-root", str(root), "--nfe", "1", "--output", str(tmp_path / "o")])
    assert "time grid for NFE 1: [1.0, 0.0]" in capsys.readouterr().out
