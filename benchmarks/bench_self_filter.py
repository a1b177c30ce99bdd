"""What the self filter costs and what it leaves: the Kinova twin's depth -> points step with and without it.

    uv run python benchmarks/bench_self_filter.py [--task battery_slot] [--camera 160x120 640x480]
        [--frames 40] [--repeats 5] [--output results/bench_self_filter.json]

Frames of one scripted-expert episode (every few control steps, so the arm is seen in many poses) go
through the two steps side by side, interleaved, one torch thread, on the live-frame path the robot loop
uses (one frame a call). Per camera size it prints the median milliseconds of each and their ratio (the
only number comparable across machines), and how many distinct points of the 256 each cloud holds and
how many of them lie within 2 cm of the arm's link capsules.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import torch


def _frames(
    *, task: str, camera: tuple[int, int], frames: int
) -> tuple[dict, list[tuple[np.ndarray, np.ndarray]]]:
    """The twin camera's spec and (depth (H, W) as the robot gives it, state (17,)) of ``frames`` moments of
    the expert's episode on seed 0."""
    from lerobot_curveflow.robots.kinova_gen3 import STATE_KEYS
    from lerobot_curveflow.robots.kinova_gen3.collect import run_expert_episode, twin_collect_config
    from lerobot_curveflow.robots.kinova_gen3.kinova_gen3 import KinovaGen3

    config = twin_collect_config(camera_width=camera[0], camera_height=camera[1])
    config.task = task
    robot = KinovaGen3(config)
    robot.connect()
    seen: list[tuple[np.ndarray, np.ndarray]] = []
    try:

        def on_frame(obs, sent, env_state):
            depth = obs[f"{config.camera.name}_depth"][..., 0]
            seen.append((np.asarray(depth).copy(), np.array([obs[k] for k in STATE_KEYS], np.float32)))

        run_expert_episode(robot, seed=0, on_frame=on_frame)
        spec = {**robot.depth_to_points_camera_spec(), "key": "depth"}
    finally:
        robot.disconnect()
    every = max(1, len(seen) // frames)
    return spec, seen[::every][:frames]


def _near_arm(points: torch.Tensor, state: torch.Tensor, *, within: float) -> int:
    """How many distinct points (N, 3) lie within ``within`` m of the arm's capsules, placed by ``state`` (S,)."""
    from lerobot_curveflow.pointcloud.self_filter import SelfFilter

    pts = torch.unique(points, dim=0).double()
    arm = SelfFilter(robot="kinova_gen3", margin=within)
    joints, _ = arm.joints(state[None], lead=(1,))
    off = arm.keep(points=pts, cloud=torch.zeros(len(pts), dtype=torch.long), joints=joints)
    return int((~off).sum())


def measure(*, task: str, camera: tuple[int, int], frames: int, repeats: int, margin: float) -> dict:
    from lerobot_curveflow.pointcloud.processor import DepthToPointsStep
    from lerobot_curveflow.robots.kinova_gen3.collect import CROP_MAX, CROP_MIN, PLANE_Z

    spec, frames_seen = _frames(task=task, camera=camera, frames=frames)
    common = dict(
        cameras=[spec], crop_min=list(CROP_MIN), crop_max=list(CROP_MAX), plane_z=PLANE_Z, num_points=256
    )
    steps = {
        "plain": DepthToPointsStep(**common),
        "self_filter": DepthToPointsStep(**common, self_filter={"robot": "kinova_gen3", "margin": margin}),
    }
    times: dict[str, list[float]] = {name: [] for name in steps}
    distinct: dict[str, list[int]] = {name: [] for name in steps}
    near: dict[str, list[int]] = {name: [] for name in steps}
    for depth, state in frames_seen:
        d = torch.from_numpy(depth.astype(np.int32))[None, None]  # (1, 1, H, W), as the robot gives it
        s = torch.from_numpy(state)[None]
        for r in range(repeats):
            order = list(steps.items()) if r % 2 == 0 else list(steps.items())[::-1]
            for name, step in order:  # interleaved, each first in turn: both see the same load
                t = time.perf_counter()
                pts, _ = step.points_and_empty({"depth": d}, state=s)
                times[name].append((time.perf_counter() - t) * 1e3)
        for name, step in steps.items():
            pts, _ = step.points_and_empty({"depth": d}, state=s)
            distinct[name].append(len(torch.unique(pts[0], dim=0)))
            near[name].append(_near_arm(pts[0], s[0], within=0.02))
    median = {name: statistics.median(v) for name, v in times.items()}
    return {
        "camera": list(camera),
        "frames": len(distinct["plain"]),
        "repeats": repeats,
        "margin_m": margin,
        "median_ms": median,
        "ratio": median["self_filter"] / median["plain"],
        "distinct_points_median": {n: statistics.median(v) for n, v in distinct.items()},
        "within_2cm_of_the_arm_median": {n: statistics.median(v) for n, v in near.items()},
    }


def _size(text: str) -> tuple[int, int]:
    w, h = text.lower().split("x")
    return int(w), int(h)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="battery_slot")
    p.add_argument("--camera", type=_size, nargs="+", default=[(160, 120), (640, 480)])
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--margin", type=float, default=0.01)
    p.add_argument("--output", type=Path, default=None, help="JSON of the rows (default: print only)")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    print(
        f"{'camera':>9s} {'plain ms':>9s} {'filtered ms':>11s} {'ratio':>6s} {'distinct pts':>14s} {'near arm':>10s}"
    )
    for camera in a.camera:
        r = measure(task=a.task, camera=camera, frames=a.frames, repeats=a.repeats, margin=a.margin)
        rows.append(r)
        d, n = r["distinct_points_median"], r["within_2cm_of_the_arm_median"]
        print(
            f"{camera[0]:>4d}x{camera[1]:<4d} {r['median_ms']['plain']:9.2f} {r['median_ms']['self_filter']:11.2f} "
            f"{r['ratio']:6.2f} {d['plain']:>6.0f} -> {d['self_filter']:<5.0f} {n['plain']:>4.0f} -> {n['self_filter']:<4.0f}"
        )
    if a.output is not None:
        from lerobot_curveflow.provenance import git_commit

        a.output.write_text(
            json.dumps(
                {"task": a.task, "git_commit": git_commit(Path(__file__).parent.parent), "rows": rows},
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
