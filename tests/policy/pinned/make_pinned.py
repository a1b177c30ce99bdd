"""Regenerate the pinned tiny checkpoint and its outputs (run only when a change of outputs is intended).

    uv run python tests/policy/pinned/make_pinned.py

Writes ``tests/policy/pinned/checkpoint/`` (weights, config, processors, as ``save_pretrained`` writes
them) and ``io.safetensors``: fixed inputs, the sampling noise, and what the checkpoint gave for them
(the action chunk through the processors, the encoder condition and the training loss).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from safetensors.torch import save_file

HERE = Path(__file__).parent
N, STATE, ACT = 32, 8, 4


def tiny_config():
    from lerobot_curveflow.configuration_curveflow import CurveFlowConfig
    from lerobot_curveflow.envs import fetch_schema

    return CurveFlowConfig(
        device="cpu",
        state_layout=list(fetch_schema.STATE_LAYOUT),
        action_layout=list(fetch_schema.ACTION_LAYOUT),
        input_features={
            "observation.points": PolicyFeature(type=FeatureType.STATE, shape=(N, 3)),
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACT,))},
        num_points=N,
        horizon=8,
        n_action_steps=4,
        drop_n_last_frames=3,
        down_dims=(16, 32),
        dp3_channels=(16, 32),
        dp3_out_channels=16,
        time_embed_dim=16,
        canonical_channels=4,
        num_inference_steps=3,
        use_ema=False,
    )


def inputs() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    points = torch.rand(2, 2, N, 3, generator=g) * torch.tensor([0.6, 0.8, 0.3]) + torch.tensor(
        [1.0, 0.4, 0.4]
    )
    state = torch.cat([points[..., 0, :], points[..., 1, :], torch.rand(2, 2, 2, generator=g) * 0.05], dim=-1)
    return {
        "observation.points": points,
        "observation.state": state,
        "action": torch.randn(2, 8, ACT, generator=g) * 0.3,
        "noise": torch.randn(2, 8, ACT, generator=g),
    }


def outputs(policy, pre, post, io: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    batch = pre({k: io[k].clone() for k in ("observation.points", "observation.state", "action")})
    with torch.no_grad():
        chunk = policy.predict_action_chunk(batch, noise=io["noise"])
        enc = policy.model.encoder(batch["observation.points"], batch["observation.state"])
        rng = policy.train_rng_state.clone()
        loss, _ = policy.forward(batch)
        policy.train_rng_state.copy_(rng)
    return {"chunk": post(chunk), "cond": enc.cond, "loss": loss.reshape(1)}


def main() -> None:
    from lerobot_curveflow.modeling_curveflow import CurveFlowPolicy
    from lerobot_curveflow.processor_curveflow import make_curveflow_pre_post_processors

    torch.manual_seed(0)
    config = tiny_config()
    policy = CurveFlowPolicy(config).eval()
    g = torch.Generator().manual_seed(1)
    stats = {
        "observation.state": {"mean": torch.rand(STATE, generator=g), "std": torch.rand(STATE, generator=g) + 0.1,
                              "min": torch.zeros(STATE), "max": torch.ones(STATE) * 1.5},
        "action": {"mean": torch.zeros(ACT), "std": torch.full((ACT,), 0.3), "min": -torch.ones(ACT),
                   "max": torch.ones(ACT)},
    }  # fmt: skip
    pre, post = make_curveflow_pre_post_processors(config, dataset_stats=stats)
    out = HERE / "checkpoint"
    shutil.rmtree(out, ignore_errors=True)
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    io = inputs()
    io.update({f"expected.{k}": v for k, v in outputs(policy, pre, post, io).items()})
    save_file({k: v.contiguous() for k, v in io.items()}, HERE / "io.safetensors")
    print(f"wrote {out} and {HERE / 'io.safetensors'}")


if __name__ == "__main__":
    main()
