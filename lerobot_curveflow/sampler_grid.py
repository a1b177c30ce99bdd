"""Fit a trained checkpoint's sampler time grid to the NFE it will run at, and save it as a new checkpoint.

    curveflow-fit-grid --checkpoint CKPT --dataset-root ROOT --nfe 2 --output OUT [--windows 256]

The conditions are those of ``--windows`` random observation windows of the training dataset (through the
checkpoint's own preprocessor and encoder, EMA weights as at inference); the noise is drawn from ``--seed``.
``flow.time_grid.fit_time_grid`` places the NFE + 1 Euler boundaries so that the NFE-step endpoint matches a
fine solve (RK4, 64 steps) of the same learned velocity field from the same noise: what a t-only schedule
can still change once trained (``flow/schedule.py``). OUT is a copy of CKPT whose ``config.json`` sets
``num_inference_steps`` to the NFE and ``inference_time_grid`` to the grid; evaluate it with
``lerobot-eval --policy.path=OUT``; its model card is rewritten (the original's evaluation results are
dropped: they were measured with another sampler). Velocity head with the Euler solver only. The grid
belongs to these weights: training on from OUT keeps it unless ``--policy.inference_time_grid=null``.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import torch
from torch import Tensor

from lerobot_curveflow.flow.time_grid import fit_time_grid


def dataset_windows(
    policy,
    dataset_root: str | Path,
    *,
    windows: int,
    seed: int,
    repo_id: str | None = None,
    batch_size: int = 64,
) -> torch.utils.data.DataLoader:
    """``windows`` random observation windows (with the policy's delta timestamps) of a LeRobotDataset."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    repo_id = repo_id or f"local/{Path(dataset_root).name}"
    meta = LeRobotDatasetMetadata(repo_id, root=dataset_root)
    dataset = LeRobotDataset(
        repo_id, root=dataset_root, delta_timestamps=resolve_delta_timestamps(policy.config, meta)
    )
    if len(dataset) == 0:
        raise ValueError(f"the dataset at {dataset_root} has no frames")
    order = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(seed))[:windows]
    return torch.utils.data.DataLoader(
        torch.utils.data.Subset(dataset, order.tolist()), batch_size=batch_size
    )


def dataset_conditions(
    policy, preprocessor, dataset_root: str | Path, *, windows: int, seed: int, repo_id: str | None = None
) -> Tensor:
    """Encoder conditions (W, C) of ``windows`` random observation windows of a LeRobotDataset."""
    loader = dataset_windows(policy, dataset_root, windows=windows, seed=seed, repo_id=repo_id)
    model = policy._inference_model()
    conds = []
    with torch.no_grad():
        for batch in loader:
            points, state = policy._inputs(preprocessor(batch))
            conds.append(model.encoder(points, state).cond)
    return torch.cat(conds)


def fit_checkpoint(
    checkpoint: str | Path,
    *,
    dataset_root: str | Path,
    nfe: int,
    output: str | Path,
    windows: int = 256,
    seed: int = 0,
    repo_id: str | None = None,
) -> list[float]:
    """Fit the grid for ``nfe`` Euler steps and write OUT (a copy of ``checkpoint`` using it); returns it."""
    from lerobot.policies.factory import make_pre_post_processors

    import lerobot_curveflow  # noqa: F401  (registers the policy type and processor steps)
    from lerobot_curveflow.modeling_curveflow import CurveFlowPolicy

    checkpoint, output = Path(checkpoint), Path(output)
    if nfe < 1:
        raise ValueError(f"--nfe must be >= 1, got {nfe}")
    if output.resolve() == checkpoint.resolve():
        raise ValueError(f"--output must differ from --checkpoint ({checkpoint}): the original is kept")
    if output.exists() and any(output.iterdir()):
        raise ValueError(f"--output {output} exists and is not empty; give a new directory")
    if not (checkpoint / "config.json").exists():
        raise FileNotFoundError(f"{checkpoint} has no config.json: give a pretrained_model directory")
    policy = CurveFlowPolicy.from_pretrained(checkpoint).eval()
    config = policy.config
    if config.head_objective != "velocity" or config.solver != "euler":
        raise ValueError(
            f"a fitted grid is for Euler steps of the velocity head; {checkpoint} has head_objective="
            f"{config.head_objective!r}, solver={config.solver!r}"
        )
    preprocessor, _ = make_pre_post_processors(
        config,
        pretrained_path=str(checkpoint),
        preprocessor_overrides={"device_processor": {"device": config.device}},  # as lerobot-eval does
    )
    cond = dataset_conditions(policy, preprocessor, dataset_root, windows=windows, seed=seed, repo_id=repo_id)
    head = policy._inference_model().head
    noise = torch.randn(
        (cond.shape[0], head.horizon, head.action_dim), generator=torch.Generator().manual_seed(seed + 1)
    ).to(cond)
    for p in head.parameters():
        p.requires_grad_(False)  # only the grid's logits are fitted
    grid = fit_time_grid(lambda z, t: head.unet(z, t, cond), noise, num_steps=nfe)

    shutil.copytree(checkpoint, output, dirs_exist_ok=True)
    _set_sampler(output / "config.json", nfe, grid)
    if (output / "train_config.json").exists():  # its policy section is what a resumed run would use
        _set_sampler(output / "train_config.json", nfe, grid, section="policy")
    card = output / "curveflow_card.json"
    if card.exists():
        meta = json.loads(card.read_text())
        meta.pop("eval_results", None)
        card.write_text(json.dumps(meta, indent=2))
    from lerobot_curveflow import hub

    hub.write_model_card(output)
    return grid


def _set_sampler(path: Path, nfe: int, grid: list[float], *, section: str | None = None) -> None:
    saved = json.loads(path.read_text())
    target = saved if section is None else saved.get(section)
    if target is None:
        return
    target["num_inference_steps"] = nfe
    target["inference_time_grid"] = grid
    path.write_text(json.dumps(saved, indent=4))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, help="a pretrained_model directory")
    p.add_argument("--dataset-root", required=True, help="the LeRobotDataset the checkpoint was trained on")
    p.add_argument("--repo-id", default=None)
    p.add_argument("--nfe", type=int, required=True, help="Euler steps the grid is for (>= 1)")
    p.add_argument("--output", required=True, help="where the checkpoint with the grid is written")
    p.add_argument("--windows", type=int, default=256, help="observation windows whose conditions are used")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    grid = fit_checkpoint(
        a.checkpoint,
        dataset_root=a.dataset_root,
        nfe=a.nfe,
        output=a.output,
        windows=a.windows,
        seed=a.seed,
        repo_id=a.repo_id,
    )
    print(f"time grid for NFE {a.nfe}: {[round(t, 4) for t in grid]} -> {a.output}")


if __name__ == "__main__":
    main()
