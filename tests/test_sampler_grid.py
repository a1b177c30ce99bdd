"""curveflow-fit-grid: a checkpoint's Euler time grid fitted to its NFE on its own dataset's conditions."""

import json

import pytest
import torch
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

from lerobot_curveflow import sampler_grid
from lerobot_curveflow.configuration_curveflow import CurveFlowConfig
from lerobot_curveflow.flow.solver import integrate
from lerobot_curveflow.flow.time_grid import euler_on_grid
from lerobot_curveflow.modeling_curveflow import CurveFlowPolicy

TINY = dict(
    device="cpu", down_dims=(16, 32), horizon=8, n_action_steps=4, drop_n_last_frames=3, num_points=64,
    dp3_channels=(16, 32), dp3_out_channels=16, time_embed_dim=16,
    schedule_init_std=1.0,  # a curved start: the learned field is not straight, so the grid has work to do
)  # fmt: skip


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, make_tiny_dataset):
    """A checkpoint (with an EMA copy whose head differs from the raw one) and its tiny dataset."""
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_curveflow import hub

    base = tmp_path_factory.mktemp("grid")
    root = base / "fetch_push"
    make_tiny_dataset(root, num_points=64)
    meta = LeRobotDatasetMetadata("local/fetch_push", root=root)
    cfg = CurveFlowConfig(**TINY)
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=meta)
    with torch.no_grad():
        for p in policy.ema_model.head.unet.parameters():
            p.add_(0.05 * torch.randn_like(p))
    pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    ckpt = base / "ckpt"
    for part in (policy, pre, post):
        part.save_pretrained(ckpt)
    hub.write_model_card(ckpt, eval_results={"push": {"n_episodes": 50, "pc_success": 96.0}})
    policy_section = json.loads((ckpt / "config.json").read_text())
    (ckpt / "train_config.json").write_text(
        json.dumps({"policy": policy_section, "steps": 10})
    )  # as lerobot-train
    return root, ckpt


def _euler_error(head, cond, noise, grid):
    def velocity(z, t):
        return head.unet(z, t, cond)

    with torch.no_grad():
        fine = integrate(
            lambda z, t: velocity(z, torch.full((z.shape[0],), t)), noise, num_steps=64, method="rk4"
        )
        return float((euler_on_grid(velocity, noise, torch.tensor(grid)) - fine).square().mean())


def test_the_fitted_grid_is_saved_used_and_closer_to_the_fine_solve(checkpoint, tmp_path):
    root, ckpt = checkpoint
    out = tmp_path / "fitted"
    grid = sampler_grid.fit_checkpoint(ckpt, dataset_root=root, nfe=2, output=out, windows=16, seed=0)
    assert len(grid) == 3 and (grid[0], grid[-1]) == (1.0, 0.0) and 0.0 < grid[1] < 1.0 and grid[1] != 0.5
    saved = json.loads((out / "config.json").read_text())
    assert (saved["num_inference_steps"], saved["inference_time_grid"]) == (2, grid)
    train = json.loads((out / "train_config.json").read_text())
    assert (
        train["policy"]["num_inference_steps"],
        train["policy"]["inference_time_grid"],
        train["steps"],
    ) == (2, grid, 10)
    assert json.loads((ckpt / "config.json").read_text())["inference_time_grid"] is None  # original kept
    assert (out / "policy_preprocessor.json").exists() and (out / "model.safetensors").exists()
    card = (out / "README.md").read_text()
    assert "inference_time_grid" in card and "96.0" not in card  # the original's results are not carried over
    assert "96.0" in (ckpt / "README.md").read_text()

    policy = CurveFlowPolicy.from_pretrained(out)
    head = policy._inference_model().head
    assert head is policy.ema_model.head and head.time_grid == grid
    orig = CurveFlowPolicy.from_pretrained(ckpt)._inference_model().head
    sd, sd0 = head.state_dict(), orig.state_dict()
    assert all(torch.equal(sd[k], sd0[k]) for k in sd)  # same weights, only the sampler changed

    from lerobot.policies.factory import make_pre_post_processors

    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(out))
    cond = sampler_grid.dataset_conditions(policy, pre, root, windows=16, seed=0)
    assert cond.shape == (16, head.cond_dim)
    held_out = torch.randn((64, head.horizon, head.action_dim), generator=torch.Generator().manual_seed(7))
    cond = cond.repeat(4, 1)
    assert torch.equal(head.sample(cond, noise=held_out), head.sample(cond, noise=held_out, grid=grid))
    # On noise the fit did not see, the fitted grid's Euler error is below the uniform grid's.
    assert _euler_error(head, cond, held_out, grid) < _euler_error(head, cond, held_out, [1.0, 0.5, 0.0])


def test_the_grid_is_fitted_on_the_ema_weights(checkpoint, tmp_path, monkeypatch):
    root, ckpt = checkpoint
    seen = {}

    def fake_fit(velocity, noise, *, num_steps):
        t = torch.full((noise.shape[0],), 0.5)
        seen["out"] = velocity(noise, t)
        seen["noise"], seen["t"] = noise, t
        return [1.0, 0.4, 0.0]

    monkeypatch.setattr(sampler_grid, "fit_time_grid", fake_fit)
    sampler_grid.fit_checkpoint(ckpt, dataset_root=root, nfe=2, output=tmp_path / "o", windows=8)
    from lerobot.policies.factory import make_pre_post_processors

    loaded = CurveFlowPolicy.from_pretrained(ckpt)
    pre, _ = make_pre_post_processors(loaded.config, pretrained_path=str(ckpt))
    cond = sampler_grid.dataset_conditions(loaded, pre, root, windows=8, seed=0)
    with torch.no_grad():
        ema = loaded.ema_model.head.unet(seen["noise"], seen["t"], cond)
        raw = loaded.model.head.unet(seen["noise"], seen["t"], cond)
    torch.testing.assert_close(seen["out"], ema)
    assert not torch.allclose(seen["out"], raw)


def test_bad_requests_are_named_before_any_work(checkpoint, tmp_path, capsys):
    root, ckpt = checkpoint
    with pytest.raises(ValueError, match="--output must differ"):
        sampler_grid.fit_checkpoint(ckpt, dataset_root=root, nfe=2, output=ckpt)
    with pytest.raises(ValueError, match="--nfe must be >= 1"):
        sampler_grid.fit_checkpoint(ckpt, dataset_root=root, nfe=0, output=tmp_path / "a")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("")
    with pytest.raises(ValueError, match="not empty"):
        sampler_grid.fit_checkpoint(ckpt, dataset_root=root, nfe=2, output=tmp_path / "full")
    with pytest.raises(FileNotFoundError, match="pretrained_model"):
        sampler_grid.fit_checkpoint(root, dataset_root=root, nfe=2, output=tmp_path / "b")
    args = [
        "--checkpoint",
        str(ckpt),
        "--dataset-root",
        str(root),
        "--nfe",
        "1",
        "--output",
        str(tmp_path / "o"),
    ]
    sampler_grid.main(args)
    assert "time grid for NFE 1: [1.0, 0.0]" in capsys.readouterr().out
