"""How steady is the canonical frame along expert episodes? Per-step rotation change, drift and gravity spread.

    uv run python benchmarks/frame_stability.py [--episodes 5] [--checkpoint DIR ...]
    uv run python benchmarks/frame_stability.py --dataset outputs/kinova/data/kinova_sort_shapes \
        [--episodes 5] [--checkpoint DIR ...]

By default it records expert episodes of Fetch Push and PickAndPlace (the env's own clouds, 256 points, and
states); with ``--dataset`` it reads the first episodes of a dataset this package's collectors wrote (e.g. the
Kinova twin's demonstrations: every frame's cloud, farthest-point sampled to ``--num-points`` as the policy's
preprocessor does, and its state). Then, for several canonical-frame configurations at initialisation (3
network seeds) and for trained checkpoints, it reports the angle by which R turns between consecutive
windows (median, p90, max, in degrees), the episode's drift (the largest angle between a window's R and the
episode's first, the median over episodes) and the spread of the gravity direction in the canonical frame
(largest angle between R^T(-z) of a frame and its mean over the episode). Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import math
import os

import numpy as np
import torch

os.environ.setdefault("MUJOCO_GL", "egl")

CONFIGS = {
    "paper: se3, centroid, dgcnn, latest frame": dict(
        canonical_group="se3",
        canonical_origin="centroid",
        canonical_network="dgcnn",
        canonical_window=False,
        canonical_num_points=None,
    ),
    "so2, centroid, dgcnn, latest frame": dict(
        canonical_group="so2",
        canonical_origin="centroid",
        canonical_network="dgcnn",
        canonical_window=False,
        canonical_num_points=None,
    ),
    "so2, gripper, pointnet, window, 64 pts by distance": dict(
        canonical_group="so2",
        canonical_origin="state",
        canonical_network="pointnet",
        canonical_window=True,
        canonical_num_points=64,
    ),
    "se3, gripper, pointnet, latest frame": dict(
        canonical_group="se3",
        canonical_origin="state",
        canonical_network="pointnet",
        canonical_window=False,
        canonical_num_points=None,
    ),
    "so2, gripper, pointnet, latest frame: config default": dict(
        canonical_group="so2",
        canonical_origin="state",
        canonical_network="pointnet",
        canonical_window=False,
        canonical_num_points=None,
    ),
    "so2, gripper, state (gripper -> goal yaw): main job": dict(
        canonical_group="so2",
        canonical_origin="state",
        canonical_network="state",
        canonical_window=False,
        canonical_num_points=None,
    ),
}

# The Kinova twin (state: tool position, its rotation6d, gripper, 7 joints): the VN frame at the tool, the same
# network about the robot base and at the cloud's centroid, and the gripper's own yaw (no network).
KINOVA_LAYOUT = ["position:3", "rotation6d:6", "scalar:1", "scalar:7"]
KINOVA_CONFIGS = {
    f"so2, {origin_name}, pointnet, latest frame{note}": dict(
        canonical_group="so2",
        canonical_origin=origin,
        canonical_network="pointnet",
        canonical_window=False,
        canonical_num_points=None,
    )
    for origin, origin_name, note in (
        ("state", "tool", ": cf_vn"),
        ("base", "robot base", ""),
        ("centroid", "centroid", ""),
    )
}
KINOVA_CONFIGS["so2, tool, state (the gripper's yaw)"] = dict(
    canonical_group="so2",
    canonical_origin="state",
    canonical_network="state",
    canonical_window=False,
    canonical_num_points=None,
)


def read_dataset(root: str, episodes: int, num_points: int) -> list[dict[str, np.ndarray]]:
    """The first ``episodes`` episodes of a dataset with clouds: per episode ``points`` (T, N, 3), ``state``."""
    from pathlib import Path

    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    from lerobot_curveflow.data import fast_reader
    from lerobot_curveflow.pointcloud.sampling import fps_numpy

    fast_reader.install()
    ds = LeRobotDataset(f"local/{Path(root).name}", root=root, episodes=list(range(episodes)))
    bounds = zip(
        ds.meta.episodes["dataset_from_index"][:episodes], ds.meta.episodes["dataset_to_index"][:episodes]
    )
    out = []
    for lo, hi in tqdm(list(bounds), desc="episodes"):
        pts, st = [], []
        for i in range(int(lo), int(hi)):
            item = ds[i]
            if "observation.points" not in item:
                raise SystemExit(f"{root} has no clouds the fast reader can compute (observation.points)")
            cloud = item["observation.points"].numpy().astype(np.float64)
            pts.append(cloud[fps_numpy(points=cloud, num_points=num_points)])
            st.append(item["observation.state"].numpy().astype(np.float64))
        out.append({"points": np.stack(pts), "state": np.stack(st)})
    return out


def record(task: str, episodes: int, num_points: int = 256, seed: int = 500) -> list[dict[str, np.ndarray]]:
    """Expert episodes: per episode ``points`` (T, N, 3) and ``state`` (T, 8), float64."""
    from lerobot_curveflow.envs.experts import make_expert
    from lerobot_curveflow.envs.fetch import FetchPointCloudEnv

    env = FetchPointCloudEnv(task=task, num_points=num_points, render_mode=None)
    expert = make_expert(task)
    out = []
    try:
        for ep in range(episodes):
            obs, _ = env.reset(seed=seed + ep)
            expert.reset()
            pts, st = [], []
            for _ in range(40):
                pts.append(obs["points"].astype(np.float64))
                st.append(obs["agent_pos"].astype(np.float64))
                obs, *_ = env.step(expert(env.privileged_obs()))
            out.append({"points": np.stack(pts), "state": np.stack(st)})
    finally:
        env.close()
    return out


def frames_of(encoder, episode: dict[str, np.ndarray]) -> torch.Tensor:
    """R (T-1, 3, 3) of each window (frames t-1, t) of an episode."""
    pts = torch.from_numpy(episode["points"])
    st = torch.from_numpy(episode["state"])
    win_p = torch.stack([pts[:-1], pts[1:]], dim=1)  # (T-1, 2, N, 3)
    win_s = torch.stack([st[:-1], st[1:]], dim=1)
    with torch.no_grad():
        return encoder.canonical_frame(win_p.to(torch.float64), win_s.to(torch.float64)).rotation


def stats(rotations: list[torch.Tensor]) -> dict[str, float]:
    steps, spreads, drifts = [], [], []
    down = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
    for r in rotations:
        steps.append(_angles(r[:-1], r[1:]))
        drifts.append(_angles(r[:1], r).max())
        g = r.transpose(-1, -2) @ down  # gravity in the canonical frame, (T, 3)
        mean = g.mean(0)
        mean = mean / mean.norm().clamp_min(1e-12)
        spreads.append(torch.rad2deg(torch.arccos((g @ mean).clamp(-1, 1))).max())
    s = torch.cat(steps)
    return {
        "median": float(s.median()),
        "p90": float(torch.quantile(s, 0.9)),
        "max": float(s.max()),
        "drift": float(np.median(torch.stack(drifts).numpy())),
        "gravity": float(torch.stack(spreads).max()),
    }


def _angles(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Degrees of the rotation between ``a`` and ``b`` (..., 3, 3), broadcast."""
    rel = a.transpose(-1, -2) @ b
    cos = ((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    return torch.rad2deg(torch.arccos(cos))


def _span(per: list[dict[str, float]], key: str) -> str:
    vals = [d[key] for d in per]
    lo, hi = min(vals), max(vals)
    return f"{lo:.2f}" if math.isclose(lo, hi, abs_tol=5e-3) else f"{lo:.2f}-{hi:.2f}"


def encoder_for(config: dict, seed: int, state_layout: list[str] | None = None):
    from lerobot_curveflow.geometry.encoder import CurveFlowEncoder

    layout = state_layout or ["position:3", "position:3", "scalar:2"]
    torch.manual_seed(seed)
    return CurveFlowEncoder(
        n_obs_steps=2,
        state_dim=sum(int(entry.split(":")[1]) for entry in layout),
        state_layout=layout,
        encoder_type="dp3",
        position_scale=0.1,
        canonical_channels=8,
        **config,
    ).double()


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--checkpoint", nargs="*", default=[], help="trained checkpoints (pretrained_model dirs)")
    p.add_argument("--dataset", help="a dataset root with clouds (default: record Fetch expert episodes)")
    p.add_argument("--num-points", type=int, default=256, help="points per cloud read from --dataset")
    a = p.parse_args(argv)
    if a.dataset:
        from pathlib import Path

        from lerobot_curveflow.data.layouts import dataset_layouts

        layout = dataset_layouts(a.dataset)["state_layout"]  # what its collector wrote
        if layout is None:
            raise SystemExit(
                f"{a.dataset}: no state layout in meta/curveflow_pointcloud.json (not a collector's)"
            )
        if [e.replace(" ", "") for e in layout] != KINOVA_LAYOUT:
            raise SystemExit(
                f"{a.dataset}: state layout {layout}, not the Kinova twin's {KINOVA_LAYOUT}; the frames of "
                "--dataset are the Kinova ones (without --dataset: the Fetch episodes)"
            )
        data = {Path(a.dataset).name: read_dataset(a.dataset, a.episodes, a.num_points)}
        configs = KINOVA_CONFIGS
    else:
        data = {task: record(task, a.episodes) for task in ("push", "pick_and_place")}
        configs, layout = CONFIGS, None
    rows = []
    for name, cfg in configs.items():
        for task, eps in data.items():
            per_seed = [stats([frames_of(encoder_for(cfg, s, layout), e) for e in eps]) for s in range(3)]
            rows.append((f"{name} (init, 3 seeds)", task, per_seed))
    for ck in a.checkpoint:
        import lerobot_curveflow  # noqa: F401  (registers the policy type)
        from lerobot_curveflow.modeling_curveflow import CurveFlowPolicy

        policy = CurveFlowPolicy.from_pretrained(ck).double()
        enc = policy._inference_model().encoder
        for task, eps in data.items():
            rows.append((f"trained: {ck}", task, [stats([frames_of(enc, e) for e in eps])]))
    print(
        "| frame | task | per-step change median / p90 / max (deg) | drift over an episode (deg) "
        "| gravity spread (deg) |"
    )
    print("| --- | --- | --- | --- | --- |")
    for name, task, per in rows:
        m, p90, mx, dr, gr = (_span(per, key) for key in ("median", "p90", "max", "drift", "gravity"))
        print(f"| {name} | {task} | {m} / {p90} / {mx} | {dr} | {gr} |")


if __name__ == "__main__":
    main()
