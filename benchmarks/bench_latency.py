"""End-to-end chunk latency at B = 1: points and state in, actions out, the policy's processors included.

For the main job's configuration (N = 256, reduced widths, the state-defined frame), the config's defaults
(N = 512: the DP3-style encoder behind the VN frame network, U-Net 256-512-1024) and the defaults with the
main job's U-Net widths, for each head objective ("velocity", eq. 24; "mean_velocity", the one-step
MeanFlow head; "shortcut", the same network as MeanFlow's trained by self-consistency) at NFE 1, 2, 4 and
10: the median time of preprocessor -> select_action right after reset (so a whole chunk is sampled) ->
postprocessor, measured side by side in one run, under ``torch.inference_mode`` and ``torch.no_grad``, with
``--policy.inference_dtype=bfloat16`` (the solver steps on a bfloat16 copy of the U-Net, ``flow/lowp.py``;
the copy is built in the warm-up call), with ``--policy.inference_graph=traced`` (float32: the solver steps
run a TorchScript graph of the U-Net's matrix-product copy, traced in the warm-up call) and, with
``--compile``, with the encoder and the U-Net's solver step under ``torch.compile`` (float32,
inference_mode; compilation happens in the warm-up call), with the ratio to the velocity head at NFE 10, of
bfloat16 to float32 and of traced to eager. Untrained weights (latency does not depend on them).

Run: ``uv run python benchmarks/bench_latency.py [--threads 2 --repeats 20 --compile]``.
"""

from __future__ import annotations

import argparse

import torch
from bench_sampler import median_ms  # run as a script: benchmarks/ is on sys.path
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_curveflow.configuration_curveflow import CurveFlowConfig
from lerobot_curveflow.envs import fetch_schema, metaworld_schema
from lerobot_curveflow.modeling_curveflow import CurveFlowPolicy
from lerobot_curveflow.processor_curveflow import make_curveflow_pre_post_processors

MAIN_JOB = dict(
    num_points=256,
    down_dims=(64, 128, 256),
    dp3_channels=(32, 64, 128),
    encoder_num_layers=1,
    time_embed_dim=64,
    canonical_network="state",
)
SIZES = {
    "main job (N=256)": MAIN_JOB,
    "defaults (N=512)": dict(num_points=512),
    "defaults (N=512), main job's U-Net widths": dict(
        num_points=512, down_dims=(64, 128, 256), time_embed_dim=64
    ),
    # examples/metaworld_benchmark.py's CurveFlow: the main job's widths, N = 512, Meta-World's 9-D state.
    "Meta-World benchmark (N=512)": dict(MAIN_JOB, num_points=512, schema="metaworld"),
}
SCHEMAS = {"fetch": fetch_schema, "metaworld": metaworld_schema}
# A plausible state of each schema (positions in metres), what lerobot-eval hands the preprocessor.
STATES = {
    "fetch": [1.34, 0.75, 0.53, 1.2, 0.8, 0.42, 0.02, 0.02],
    "metaworld": [0.0, 0.6, 0.15, 0.005, 0.55, 0.15, -0.005, 0.65, 0.15],
}


def compiled(policy: CurveFlowPolicy) -> CurveFlowPolicy:
    """The same policy with its encoder and the U-Net's solver step compiled (shapes fixed at B = 1)."""
    torch._dynamo.reset()  # each policy compiles afresh (no recompile limit shared across the rows)
    model = policy._inference_model()
    model.encoder.forward = torch.compile(model.encoder.forward, dynamic=False)
    model.head.unet.forward_with_film = torch.compile(model.head.unet.forward_with_film, dynamic=False)
    return policy


NFES = (1, 2, 4, 10)


def build(size: dict, objective: str, nfe: int):
    size = dict(size)
    schema = SCHEMAS[size.pop("schema", "fetch")]
    n = size.get("num_points", 512)
    config = CurveFlowConfig(
        device="cpu",
        input_features={
            "observation.points": PolicyFeature(type=FeatureType.STATE, shape=(n, 3)),
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(schema.STATE_DIM,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(schema.ACTION_DIM,))},
        state_layout=list(schema.STATE_LAYOUT),
        action_layout=list(schema.ACTION_LAYOUT),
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
    p.add_argument("--compile", action="store_true", help="also time the torch.compile'd policy")
    p.add_argument("--sizes", nargs="*", default=list(SIZES), choices=list(SIZES))
    p.add_argument(
        "--nfes", type=int, nargs="*", default=list(NFES), help="must include 10 (the ratio's base)"
    )
    args = p.parse_args(argv)
    if 10 not in args.nfes:
        p.error("--nfes must include 10 (the ratio's base)")
    torch.set_num_threads(args.threads)
    print(f"threads={torch.get_num_threads()}, repeats={args.repeats}, B=1, one chunk per call")
    for size_name in args.sizes:
        size = SIZES[size_name]
        rows = []
        for objective in ("velocity", "mean_velocity", "shortcut"):
            for nfe in args.nfes:
                policy, pre, post, n = build(size, objective, nfe)
                g = torch.Generator().manual_seed(0)
                obs = {  # what lerobot-eval hands the preprocessor: a batch of 1
                    "observation.points": torch.rand(1, n, 3, generator=g) * 0.5
                    + torch.tensor([1.1, 0.5, 0.4]),
                    "observation.state": torch.tensor([STATES[size.get("schema", "fetch")]]),
                }

                def chunk(policy=policy, pre=pre, post=post, obs=obs):
                    policy.reset()
                    return post(policy.select_action(pre(dict(obs))))

                times = {}
                for mode, ctx in (("inference_mode", torch.inference_mode), ("no_grad", torch.no_grad)):
                    with ctx():
                        times[mode] = median_ms(chunk, args.repeats)
                head = policy._inference_model().head
                head.inference_dtype = "bfloat16"  # the same weights; the copy is made in the warm-up call
                with torch.inference_mode():
                    times["bfloat16"] = median_ms(chunk, args.repeats)
                head.inference_dtype = "float32"
                head.inference_graph = "traced"  # traced in the warm-up call
                with torch.inference_mode():
                    times["traced"] = median_ms(chunk, args.repeats)
                if not head._solver_network()[0].traced:
                    raise SystemExit("the traced column ran untraced (see the warning above)")
                head.inference_graph = "eager"
                if args.compile:
                    compiled(policy)
                    with torch.inference_mode():
                        times["compiled"] = median_ms(chunk, args.repeats)
                rows.append((objective, nfe, times))
        base = next(t for o, nfe, t in rows if o == "velocity" and nfe == 10)["inference_mode"]
        print(f"\n{size_name}: ms per chunk (ratio to the velocity head at NFE 10, inference_mode)")
        extra = " compiled ms | compiled / inference_mode |" if args.compile else ""
        print(
            "| head | NFE | inference_mode ms | no_grad ms | ratio | bfloat16 ms | bfloat16 / float32 "
            "| traced ms | traced / eager |" + extra
        )
        print("|---|---|---|---|---|---|---|---|---|" + ("---|---|" if args.compile else ""))
        for objective, nfe, t in rows:
            line = (
                f"| {objective} | {nfe} | {t['inference_mode']:.1f} | {t['no_grad']:.1f} | "
                f"{t['inference_mode'] / base:.2f} | {t['bfloat16']:.1f} | "
                f"{t['bfloat16'] / t['inference_mode']:.2f} | {t['traced']:.1f} | "
                f"{t['traced'] / t['inference_mode']:.2f} |"
            )
            if args.compile:
                line += f" {t['compiled']:.1f} | {t['compiled'] / t['inference_mode']:.2f} |"
            print(line)


if __name__ == "__main__":
    main()
