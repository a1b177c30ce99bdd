"""Training-step cost of the main job's configuration, side by side with the configuration it replaced.

    uv run python benchmarks/bench_train_step.py --root outputs/main_job/data/fetch_push [--steps 40 --rounds 3]

Each row runs what one ``lerobot-train`` step runs (``num_workers=0``): the next batch of 32 from a shuffled
DataLoader over the LeRobotDataset, the policy's preprocessor (depth -> points + FPS for depth inputs), the
forward and backward pass, gradient clipping, the AdamW step and the EMA update. ``data`` is batch + the
preprocessor, ``update`` the rest. Rows are interleaved over rounds; medians over all measured steps of a
row, first steps of each round dropped. Prints a Markdown table with the ratio to the first row.

- ``before``: the previous main job: equivariant transformer (1 layer), SE(3) frame at the latest cloud's
  centroid from a VN-DGCNN, LeRobot's reader (depth video decoded, back-projected and sampled every step).
- ``after``: the main job now: DP3-style encoder on canonical points, SO(2) frame at the gripper whose yaw is
  the state's gripper -> goal direction (``canonical_network="state"``, no network), the opt-in fast reader
  (clouds computed once per dataset frame), AdamW's fused kernel (``optimizer_fused``, ``optim.py``).
- ``after, AdamW loop``: the same with PyTorch's default AdamW (a Python loop over the parameters on CPU), as
  ``before`` is.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")

COMMON = dict(num_points=256, down_dims=(64, 128, 256), time_embed_dim=64, encoder_num_layers=1, device="cpu")
ROWS = {
    "before": (
        dict(
            encoder_type="equivariant",
            canonical_group="se3",
            canonical_origin="centroid",
            canonical_network="dgcnn",
            canonical_window=False,
            canonical_num_points=None,
            encoder_point_coords=False,
            canonical_channels=16,
            optimizer_fused=False,
        ),
        False,
    ),
    "after, AdamW loop": (
        dict(
            encoder_type="dp3", dp3_channels=(32, 64, 128), canonical_network="state", optimizer_fused=False
        ),
        True,
    ),
    "after": (dict(encoder_type="dp3", dp3_channels=(32, 64, 128), canonical_network="state"), True),
}


def build(root: str, overrides: dict):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_curveflow.configuration_curveflow import CurveFlowConfig

    meta = LeRobotDatasetMetadata("local/bench", root=root)
    cfg = CurveFlowConfig(**{**COMMON, **overrides})
    policy = make_policy(cfg, ds_meta=meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    deltas = {}
    for key in meta.features:
        if key == "action":
            deltas[key] = [i / meta.fps for i in cfg.action_delta_indices]
        elif key.startswith("observation."):
            deltas[key] = [i / meta.fps for i in cfg.observation_delta_indices]
    ds = LeRobotDataset("local/bench", root=root, delta_timestamps=deltas)
    opt = cfg.get_optimizer_preset().build(policy.get_optim_params())
    return ds, policy, pre, opt, cfg


def run_row(root: str, overrides: dict, fast: bool, steps: int, seed: int) -> tuple[list[float], list[float]]:
    from lerobot_curveflow.data import fast_reader

    (fast_reader.install if fast else fast_reader.uninstall)()
    torch.manual_seed(seed)
    ds, policy, pre, opt, cfg = build(root, overrides)
    policy.train()
    loader = iter(torch.utils.data.DataLoader(ds, batch_size=32, shuffle=True, num_workers=0, drop_last=True))
    next(loader)  # builds the fast reader's cache (once per process and dataset) outside the timing
    data, update = [], []
    for _ in range(steps):
        t0 = time.perf_counter()
        batch = pre(next(loader))
        t1 = time.perf_counter()
        loss, _ = policy.forward(batch)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.optimizer_grad_clip_norm)
        opt.step()
        opt.zero_grad()
        policy.update()
        t2 = time.perf_counter()
        data.append(t1 - t0)
        update.append(t2 - t1)
    fast_reader.uninstall()
    return data[3:], update[3:]


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", required=True, help="a dataset written by curveflow-collect (--num-points 256)")
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--rounds", type=int, default=3)
    a = p.parse_args(argv)
    import lerobot_curveflow  # noqa: F401

    res: dict[str, tuple[list[float], list[float]]] = {k: ([], []) for k in ROWS}
    for r in range(a.rounds):
        for name, (overrides, fast) in ROWS.items():
            d, u = run_row(a.root, overrides, fast, a.steps, seed=r)
            res[name][0].extend(d)
            res[name][1].extend(u)
            print(
                f"round {r + 1}: {name} step {statistics.median(x + y for x, y in zip(d, u)):.3f} s",
                flush=True,
            )
    print(f"\ntorch threads: {torch.get_num_threads()}, batch 32, {a.rounds} rounds x {a.steps} steps\n")
    print("| configuration | step (s, median) | data (s) | update (s) | data share | x faster than before |")
    print("| --- | --- | --- | --- | --- | --- |")
    base = None
    for name, (d, u) in res.items():
        step = statistics.median(x + y for x, y in zip(d, u))
        base = step if base is None else base
        md, mu = statistics.median(d), statistics.median(u)
        print(f"| {name} | {step:.3f} | {md:.3f} | {mu:.3f} | {md / step:.0%} | {base / step:.1f} |")


if __name__ == "__main__":
    main()
