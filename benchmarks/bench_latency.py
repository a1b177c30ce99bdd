"""End-to-end chunk latency at B = 1: points and state in, actions out, the policy's processors included.

For the main job's sizes (N = 256, reduced widths) and the config's defaults (N = 512), for each head
objective ("velocity", eq. 24; "mean_velocity", the one-step MeanFlow head) at NFE 1, 2, 4 and 10: the
median time of preprocessor -> select_action right after reset (so a whole chunk is sampled) ->
postprocessor, measured side by side in one run, under ``torch.inference_mode`` and ``torch.no_grad``,
with the ratio to the velocity head at NFE 10. Untrained weights (latency does not depend on them).

Run: ``uv run python benchmarks/bench_latency.py [--threads 2 --repeats 20]``.
"""

from __future__ import annotations

import argparse

import torch
from bench_sampler import median_ms  # run as a script: benchmarks/ is on sys.path
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_curveflow.configuration_curveflow import CurveFlowConfig
from lerobot_curveflow.envs import fetch_schema
from lerobot_curveflow.modeling_curveflow import CurveFlowPolicy
from lerobot_curveflow.processor_curveflow import make_curveflow_pre_post_processors

MAIN_JOB = dict(
    num_points=256,
    down_dims=(64, 128, 256),
    dp3_channels=(32, 64, 128),
    encoder_num_layers=1,
    time_embed_dim=64,
)
SIZES = {"main job (N=256)": MAIN_JOB, "defaults (N=512)": dict(num_points=512)}
NFES = (1, 2, 4, 10)


def build(size: dict, objective: str, nfe: int):
    n = size.get("num_points", 512)
    config = CurveFlowConfig(
        device="cpu",
        input_features={
            "observation.points": PolicyFeature(type=FeatureType.STATE, shape=(n, 3)),
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(8,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(4,))},
        state_layout=list(fetch_schema.STATE_LAYOUT),
        action_layout=list(fetch_schema.ACTION_LAYOUT),
        head_objective=objective,
        num_inference_steps=nfe,
        **size,
    )
    torch.manual_seed(0)
    policy = CurveFlowPolicy(config).eval()
    pre, post = make_curveflow_pre_post_processors(config)
    return policy, pre, post, n


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=20)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"threads={torch.get_num_threads()}, repeats={args.repeats}, B=1, one chunk per call")
    for size_name, size in SIZES.items():
        rows = []
        for objective in ("velocity", "mean_velocity"):
            for nfe in NFES:
                policy, pre, post, n = build(size, objective, nfe)
                g = torch.Generator().manual_seed(0)
                obs = {  # what lerobot-eval hands the preprocessor: a batch of 1
                    "observation.points": torch.rand(1, n, 3, generator=g) * 0.5
                    + torch.tensor([1.1, 0.5, 0.4]),
                    "observation.state": torch.tensor([[1.34, 0.75, 0.53, 1.2, 0.8, 0.42, 0.02, 0.02]]),
                }

                def chunk(policy=policy, pre=pre, post=post, obs=obs):
                    policy.reset()
                    return post(policy.select_action(pre(dict(obs))))

                times = {}
                for mode, ctx in (("inference_mode", torch.inference_mode), ("no_grad", torch.no_grad)):
                    with ctx():
                        times[mode] = median_ms(chunk, args.repeats)
                rows.append((objective, nfe, times))
        base = next(t for o, nfe, t in rows if o == "velocity" and nfe == 10)["inference_mode"]
        print(f"\n{size_name}: ms per chunk (ratio to the velocity head at NFE 10, inference_mode)")
        print("| head | NFE | inference_mode ms | no_grad ms | ratio |")
        print("|---|---|---|---|---|")
        for objective, nfe, t in rows:
            print(
                f"| {objective} | {nfe} | {t['inference_mode']:.1f} | {t['no_grad']:.1f} | "
                f"{t['inference_mode'] / base:.2f} |"
            )


if __name__ == "__main__":
    main()
