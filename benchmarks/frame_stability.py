"""How steady is the canonical frame along expert episodes? Per-step rotation change and gravity spread.

    uv run python benchmarks/frame_stability.py [--episodes 5] [--checkpoint DIR ...]

Records expert episodes of Fetch Push and PickAndPlace (the env's own clouds, 256 points, and states), then,
for several canonical-frame configurations at initialisation (3 network seeds) and for trained checkpoints,
reports the angle by which R turns between consecutive frames (40 ms apart: median, p90, max, in degrees) and
the spread of the gravity direction in the canonical frame (largest angle between R^T(-z) of a frame and
its mean over the episode). Prints a Markdown table.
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
    steps, spreads = [], []
    down = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
    for r in rotations:
        rel = r[:-1].transpose(-1, -2) @ r[1:]
        cos = ((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
        steps.append(torch.rad2deg(torch.arccos(cos)))
        g = r.transpose(-1, -2) @ down  # gravity in the canonical frame, (T, 3)
        mean = g.mean(0)
        mean = mean / mean.norm().clamp_min(1e-12)
        spreads.append(torch.rad2deg(torch.arccos((g @ mean).clamp(-1, 1))).max())
    s = torch.cat(steps)
    return {
        "median": float(s.median()),
        "p90": float(torch.quantile(s, 0.9)),
        "max": float(s.max()),
        "gravity": float(torch.stack(spreads).max()),
    }


def _span(per: list[dict[str, float]], key: str) -> str:
    vals = [d[key] for d in per]
    lo, hi = min(vals), max(vals)
    return f"{lo:.2f}" if math.isclose(lo, hi, abs_tol=5e-3) else f"{lo:.2f}-{hi:.2f}"


def encoder_for(config: dict, seed: int):
    from lerobot_curveflow.geometry.encoder import CurveFlowEncoder

    torch.manual_seed(seed)
    return CurveFlowEncoder(
        n_obs_steps=2,
        state_dim=8,
        state_layout=["position:3", "position:3", "scalar:2"],
        encoder_type="dp3",
        position_scale=0.1,
        canonical_channels=8,
        **config,
    ).double()


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--checkpoint", nargs="*", default=[], help="trained checkpoints (pretrained_model dirs)")
    a = p.parse_args(argv)
    data = {task: record(task, a.episodes) for task in ("push", "pick_and_place")}
    rows = []
    for name, cfg in CONFIGS.items():
        for task, eps in data.items():
            per_seed = [stats([frames_of(encoder_for(cfg, s), e) for e in eps]) for s in range(3)]
            rows.append((f"{name} (init, 3 seeds)", task, per_seed))
    for ck in a.checkpoint:
        import lerobot_curveflow  # noqa: F401  (registers the policy type)
        from lerobot_curveflow.modeling_curveflow import CurveFlowPolicy

        policy = CurveFlowPolicy.from_pretrained(ck).double()
        enc = policy._inference_model().encoder
        for task, eps in data.items():
            rows.append((f"trained: {ck}", task, [stats([frames_of(enc, e) for e in eps])]))
    print("| frame | task | per-step change median / p90 / max (deg) | gravity spread (deg) |")
    print("| --- | --- | --- | --- |")
    for name, task, per in rows:
        m, p90, mx, gr = (_span(per, key) for key in ("median", "p90", "max", "gravity"))
        print(f"| {name} | {task} | {m} / {p90} / {mx} | {gr} |")


if __name__ == "__main__":
    main()
