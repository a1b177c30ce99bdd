"""Look at an episode of a curveflow dataset: point clouds, the gripper path and the actions.

    python -m lerobot_curveflow.data.view --root <dataset> --episode 0 --out episode0.png [--rerun ep0.rrd]

LeRobot's dataset viewer shows images, not point clouds. This renders, with matplotlib, a 3-D scatter of
the cloud at a few frames of the episode (coloured by height), the whole gripper path from
`observation.state[:3]` with the current gripper position, the goal (`observation.state[3:6]` when the
dataset's state layout starts with two positions, as Fetch's does) and the actions as arrows along the
path, plus the action components over time. `--rerun` also writes a Rerun recording (rerun-sdk ships with
LeRobot): one cloud, gripper position and action arrow per frame on a `frame` timeline, and the path.

Clouds come from the dataset's layout: `observation.points` / `observation.points_flat` as stored, or depth
(image or video) turned into points by the `curveflow_depth_to_points` step rebuilt from
`meta/curveflow_pointcloud.json`, the same conversion the policy's preprocessor runs.

Action arrows: a `vector:3` first action slice (Fetch: world-frame delta, 0.05 m per unit) is drawn as
`action_scale * a[:3]` from the gripper; a `position:3` first slice (a target) as the segment from the
gripper to the target.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_curveflow.constants import OBS_POINTS
from lerobot_curveflow.data.layouts import dataset_layouts
from lerobot_curveflow.envs import fetch_schema
from lerobot_curveflow.pointcloud.processor import (
    DATASET_POINTCLOUD_META,
    depth_to_points_step_from_dataset_meta,
)
from lerobot_curveflow.validation import check_finite

POINTS_KEYS = (OBS_POINTS, "observation.points_flat")
FETCH_ACTION_SCALE = fetch_schema.ACTION_SCALE  # metres of mocap motion per unit of a Fetch action's xyz


@dataclass
class EpisodeClouds:
    """One episode, ready to draw. points (T, N, 3), state (T, S), action (T, A), all float32 numpy."""

    episode: int
    points: np.ndarray
    state: np.ndarray
    action: np.ndarray
    fps: float
    source: str
    task: str = ""
    state_layout: list[str] = field(default_factory=list)
    action_layout: list[str] = field(default_factory=list)
    action_names: list[str] = field(default_factory=list)

    @property
    def gripper(self) -> np.ndarray:
        """Gripper path (T, 3) from observation.state[:3]."""
        return self.state[:, :3]

    @property
    def goal(self) -> np.ndarray | None:
        """Goal position (T, 3) when the state layout is [position:3, position:3, ...] (Fetch), else None."""
        if self.state_layout[:2] == ["position:3", "position:3"] and self.state.shape[1] >= 6:
            return self.state[:, 3:6]
        return None

    def arrows(self, *, action_scale: float | None = None) -> np.ndarray | None:
        """Action arrows (T, 3) starting at the gripper, or None when the action has no 3-D first slice."""
        first = self.action_layout[0] if self.action_layout else None
        if self.action.shape[1] < 3:
            return None
        if first == "vector:3":
            scale = FETCH_ACTION_SCALE if action_scale is None else action_scale
            return self.action[:, :3] * scale
        if first == "position:3":
            return self.action[:, :3] - self.gripper
        return None


def _layouts(root: Path) -> tuple[dict, list[str], list[str]]:
    path = root / DATASET_POINTCLOUD_META
    payload = json.loads(path.read_text()) if path.is_file() else {}
    found = dataset_layouts(root)
    return payload, list(found["state_layout"] or []), list(found["action_layout"] or [])


def load_episode(
    *, root: str | Path, episode: int, num_points: int | None = None, repo_id: str = "local/view"
) -> EpisodeClouds:
    """Load one episode's clouds (T, N, 3), state and action from the LeRobotDataset at `root`.

    Raises FileNotFoundError for a missing dataset, IndexError for an episode index out of range and
    ValueError when the dataset has neither points nor depth with camera parameters.
    """
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"{root} is not a LeRobotDataset (no meta/info.json)")
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    n_ep = meta.total_episodes
    if not isinstance(episode, (int, np.integer)) or not 0 <= int(episode) < n_ep:
        raise IndexError(
            f"episode {episode} is out of range: the dataset at {root} has episodes 0..{n_ep - 1}"
        )
    episode = int(episode)
    for key in (OBS_STATE, ACTION):
        if key not in meta.features:
            raise ValueError(f"dataset at {root} has no '{key}' feature (features: {sorted(meta.features)})")
    payload, state_layout, action_layout = _layouts(root)

    points_key = next((k for k in POINTS_KEYS if k in meta.features), None)
    step = None
    if points_key is None:
        step = depth_to_points_step_from_dataset_meta(root, num_points=num_points)
        if step is None or not any(k in meta.features for k in step.camera_keys):
            raise ValueError(
                f"dataset at {root} has no point cloud ({list(POINTS_KEYS)}) and no depth camera described in "
                f"'{DATASET_POINTCLOUD_META}' (features: {sorted(meta.features)})"
            )
        missing = [k for k in step.camera_keys if k not in meta.features]
        if missing:
            raise ValueError(
                f"depth key(s) {missing} of '{DATASET_POINTCLOUD_META}' are not dataset features"
            )

    ds = LeRobotDataset(repo_id, root=root, episodes=[episode])
    frames = [ds[i] for i in range(len(ds))]
    if not frames:
        raise ValueError(f"episode {episode} of {root} has no frames")
    state = torch.stack([f[OBS_STATE] for f in frames]).float().numpy()
    action = torch.stack([f[ACTION] for f in frames]).float().numpy()
    if points_key is not None:
        pts = torch.stack([f[points_key] for f in frames]).float().reshape(len(frames), -1, 3)
        source = points_key
    else:
        depths = {k: torch.stack([f[k] for f in frames]) for k in step.camera_keys}
        joints_state = torch.stack([f[step.state_key] for f in frames]) if step.state_key else None
        pts = step.points_from_depth(depths, state=joints_state)
        source = f"{', '.join(step.camera_keys)} -> {step.num_points} points"
    check_finite(pts, points_key or OBS_POINTS, context=f"episode {episode}, clouds from {source}")
    return EpisodeClouds(
        episode=episode,
        points=pts.numpy(),
        state=state,
        action=action,
        fps=float(meta.fps),
        source=source,
        task=str(frames[0].get("task", "")),
        state_layout=state_layout,
        action_layout=action_layout,
        action_names=list(meta.features[ACTION].get("names") or []),
    )


def pick_frames(*, num_frames: int, count: int = 4) -> list[int]:
    """`count` frame indices spread evenly over [0, num_frames - 1] (first and last included)."""
    if num_frames <= 0:
        raise ValueError("an episode needs at least one frame")
    count = max(1, min(count, num_frames))
    return sorted({int(round(x)) for x in np.linspace(0, num_frames - 1, count)})


def render_png(
    ep: EpisodeClouds,
    *,
    out: str | Path,
    frames: list[int] | None = None,
    action_scale: float | None = None,
    dpi: int = 110,
) -> Path:
    """Draw `frames` (default 4 spread over the episode) of `ep` and the actions over time to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    T = len(ep.points)
    frames = pick_frames(num_frames=T) if frames is None else list(frames)
    bad = [f for f in frames if not 0 <= f < T]
    if bad or not frames:
        raise IndexError(
            f"frames {bad or frames} are out of range: episode {ep.episode} has frames 0..{T - 1}"
        )
    arrows = ep.arrows(action_scale=action_scale)
    goal = ep.goal
    all_xyz = np.concatenate([ep.points.reshape(-1, 3), ep.gripper] + ([goal] if goal is not None else []))
    lo, hi = all_xyz.min(0), all_xyz.max(0)
    centre, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-3) * 1.05
    zlo, zhi = float(ep.points[..., 2].min()), float(ep.points[..., 2].max())

    n = len(frames)
    fig = plt.figure(figsize=(4.2 * n, 7.2))
    grid = fig.add_gridspec(2, n, height_ratios=[3, 1.3])
    for j, t in enumerate(frames):
        ax = fig.add_subplot(grid[0, j], projection="3d")
        p = ep.points[t]
        ax.scatter(p[:, 0], p[:, 1], p[:, 2], c=p[:, 2], cmap="viridis", vmin=zlo, vmax=zhi, s=2, alpha=0.8)
        g = ep.gripper
        ax.plot(g[:, 0], g[:, 1], g[:, 2], color="tab:red", lw=1.2, label="gripper path")
        if goal is not None:
            ax.scatter(
                *goal[t], color="gold", edgecolor="k", s=90, marker="*", depthshade=False, label="goal"
            )
        ax.scatter(*g[t], color="tab:red", edgecolor="k", s=40, marker="o", depthshade=False, label="gripper")
        if arrows is not None:
            ax.quiver(g[:, 0], g[:, 1], g[:, 2], arrows[:, 0], arrows[:, 1], arrows[:, 2], color="tab:blue",
                      lw=0.8, arrow_length_ratio=0.25, alpha=0.6, label="action")  # fmt: skip
            ax.quiver(*g[t], *arrows[t], color="navy", lw=2.0, arrow_length_ratio=0.3)
        for set_lim, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre, strict=True):
            set_lim(c - half, c + half)
        ax.set_box_aspect((1, 1, 1))
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_zlabel("z [m]")
        ax.set_title(f"frame {t} (t = {t / ep.fps:.2f} s)", fontsize=10)
        if j == 0:
            ax.legend(loc="upper left", fontsize=7)
    ax = fig.add_subplot(grid[1, :])
    time = np.arange(T) / ep.fps
    names = ep.action_names if len(ep.action_names) == ep.action.shape[1] else []
    for k in range(ep.action.shape[1]):
        ax.plot(time, ep.action[:, k], lw=1.2, label=names[k] if names else f"action[{k}]")
    for t in frames:
        ax.axvline(t / ep.fps, color="0.6", lw=0.8, ls="--")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("action")
    ax.legend(loc="upper right", fontsize=8, ncol=min(6, ep.action.shape[1]))
    ax.grid(alpha=0.3)
    fig.suptitle(
        f"episode {ep.episode}: {ep.task}  ({T} frames, {ep.points.shape[1]} points from {ep.source})",
        fontsize=11,
    )
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out


def write_rerun(ep: EpisodeClouds, *, out: str | Path, action_scale: float | None = None) -> Path:
    """Write a Rerun recording (.rrd) of the episode: per-frame cloud, gripper, goal and action arrow."""
    import rerun as rr

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(application_id="curveflow_episode_view")
    rec.save(str(out))
    arrows = ep.arrows(action_scale=action_scale)
    rec.log("world/gripper_path", rr.LineStrips3D([ep.gripper], colors=[(220, 50, 50)]), static=True)
    zlo, zhi = float(ep.points[..., 2].min()), float(ep.points[..., 2].max())
    goal = ep.goal
    for t in range(len(ep.points)):
        rec.set_time("frame", sequence=t)
        p = ep.points[t]
        h = (p[:, 2] - zlo) / max(zhi - zlo, 1e-9)
        colors = np.stack([0.2 + 0.6 * h, 0.3 + 0.5 * h, 0.9 - 0.6 * h], axis=-1)
        rec.log("world/cloud", rr.Points3D(p, colors=(colors * 255).astype(np.uint8), radii=0.002))
        rec.log("world/gripper", rr.Points3D(ep.gripper[t : t + 1], colors=[(220, 50, 50)], radii=0.01))
        if goal is not None:
            rec.log("world/goal", rr.Points3D(goal[t : t + 1], colors=[(250, 200, 0)], radii=0.012))
        if arrows is not None:
            rec.log("world/action", rr.Arrows3D(origins=ep.gripper[t : t + 1], vectors=arrows[t : t + 1]))
        for k in range(ep.action.shape[1]):
            rec.log(f"action/a{k}", rr.Scalars(float(ep.action[t, k])))
    rec.flush()
    rec.disconnect()
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description="Render an episode's point clouds, gripper path and actions.")
    p.add_argument(
        "--root", required=True, help="LeRobotDataset root written by lerobot_curveflow's collectors"
    )
    p.add_argument("--episode", type=int, default=0)
    p.add_argument("--out", default=None, help="PNG to write (default: <root>/view/episode_<k>.png)")
    p.add_argument(
        "--frames", type=int, nargs="+", default=None, help="frame indices (default: 4 spread out)"
    )
    p.add_argument("--num-points", type=int, default=None, help="points per cloud for depth datasets")
    p.add_argument("--action-scale", type=float, default=None, help="metres per unit of a vector:3 action")
    p.add_argument("--rerun", default=None, help="also write a Rerun recording to this .rrd file")
    a = p.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)  # torchcodec fallback notice
    ep = load_episode(root=a.root, episode=a.episode, num_points=a.num_points)
    out = a.out or Path(a.root) / "view" / f"episode_{a.episode}.png"
    print(f"wrote {render_png(ep, out=out, frames=a.frames, action_scale=a.action_scale)}")
    if a.rerun:
        print(f"wrote {write_rerun(ep, out=a.rerun, action_scale=a.action_scale)}")


if __name__ == "__main__":
    main()
