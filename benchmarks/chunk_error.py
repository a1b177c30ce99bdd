"""How far each checkpoint's sampled chunks are from the demonstrated ones, per NFE, on dataset windows.

For ``--windows`` random observation windows of a LeRobotDataset (through each checkpoint's own
preprocessor; EMA weights as at inference) and one noise draw per window (the same noise for every
checkpoint and NFE), the mean squared error between ``predict_action_chunk`` and the dataset's action chunk,
both normalised, over the chunk's unpadded steps and over the executed slice (``n_action_steps`` actions
from the latest observation). It separates what a head learned from how a few-step sampler discretises it:
a head whose error is high at every NFE fits the demonstrations worse; one whose error falls with the NFE
loses to the discretisation. Not a success rate (a multimodal policy can be far from one demonstration
and still succeed).

Run: ``uv run python benchmarks/chunk_error.py --dataset-root ROOT --checkpoint NAME=PATH [NAME=PATH ...]``.
"""

from __future__ import annotations

import argparse

import torch


def chunk_errors(
    path: str, dataset_root: str, *, windows: int, nfes: list[int], seed: int
) -> dict[int, tuple[float, float]]:
    """{NFE: (chunk MSE, executed-actions MSE)} of the checkpoint at ``path``."""
    from lerobot.policies.factory import make_pre_post_processors

    import lerobot_curveflow  # noqa: F401  (registers the policy type and processor steps)
    from lerobot_curveflow.modeling_curveflow import CurveFlowPolicy
    from lerobot_curveflow.sampler_grid import dataset_windows

    policy = CurveFlowPolicy.from_pretrained(path).eval()
    pre, _ = make_pre_post_processors(
        policy.config, pretrained_path=path, preprocessor_overrides={"device_processor": {"device": "cpu"}}
    )
    batches = [pre(b) for b in dataset_windows(policy, dataset_root, windows=windows, seed=seed)]
    start = policy.config.n_obs_steps - 1
    executed_slice = slice(start, start + policy.config.n_action_steps)
    head = policy._inference_model().head
    out = {}
    for nfe in nfes:
        head.num_inference_steps = nfe
        g = torch.Generator().manual_seed(seed + 1)
        total = executed = 0.0
        steps = executed_steps = 0
        with torch.no_grad():
            for batch in batches:
                noise = torch.randn(batch["action"].shape, generator=g)
                err = (policy.predict_action_chunk(batch, noise=noise) - batch["action"]).square().mean(-1)
                keep = ~batch["action_is_pad"]
                total, steps = total + float(err[keep].sum()), steps + int(keep.sum())
                executed += float(err[:, executed_slice][keep[:, executed_slice]].sum())
                executed_steps += int(keep[:, executed_slice].sum())
        out[nfe] = (total / steps, executed / executed_steps)
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset-root", required=True)
    p.add_argument("--checkpoint", nargs="+", required=True, help="NAME=PATH (a pretrained_model directory)")
    p.add_argument("--windows", type=int, default=256)
    p.add_argument("--nfes", type=int, nargs="+", default=[1, 2, 4, 10])
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    rows = []
    for spec in args.checkpoint:
        name, sep, path = spec.partition("=")
        if not sep:
            p.error(f"--checkpoint takes NAME=PATH, got {spec!r}")
        rows.append((name, chunk_errors(path, args.dataset_root, windows=args.windows, nfes=args.nfes,
                                        seed=args.seed)))  # fmt: skip
    base = rows[0][1][max(args.nfes)][0]
    print(f"\n{args.windows} windows of {args.dataset_root}; normalised MSE (ratio: chunk MSE to the first "
          f"checkpoint's at NFE {max(args.nfes)})")  # fmt: skip
    print("| checkpoint | NFE | chunk MSE | executed-actions MSE | ratio |\n|---|---|---|---|---|")
    for name, errors in rows:
        for nfe, (chunk, executed) in errors.items():
            print(f"| {name} | {nfe} | {chunk:.4f} | {executed:.4f} | {chunk / base:.2f} |")


if __name__ == "__main__":
    main()
