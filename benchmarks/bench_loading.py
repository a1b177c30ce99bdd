"""Samples/s per DataLoader worker for each dataset layout, side by side in one run.

    uv run python benchmarks/bench_loading.py [--episodes 10] [--samples 400]

Each layout is collected with the scripted Push expert (same seeds), then loaded through LeRobot's
`LeRobotDataset` with the policy's windows (2 observation frames, 16 actions) and a DataLoader with
num_workers=0 (the rate of one worker). For the depth layout the policy-side conversion
(`curveflow_depth_to_points`, FPS to N) is also timed on the loaded batches, since it runs in the
training process.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

KEYS = {
    "points": "observation.points",
    "points_flat": "observation.points_flat",
    "depth": "observation.images.external_camera_0_depth",
    "state_only": None,
}


def measure(root: Path, layout: str, *, samples: int, batch_size: int, fps: int = 25) -> tuple[float, list]:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    deltas = {"observation.state": [-1 / fps, 0.0], "action": [i / fps for i in range(16)]}
    if KEYS[layout]:
        deltas[KEYS[layout]] = [-1 / fps, 0.0]
    ds = LeRobotDataset(f"local/bench_{layout}", root=root, delta_timestamps=deltas)
    loader = torch.utils.data.DataLoader(
        ds, batch_size=batch_size, shuffle=True, num_workers=0, generator=torch.Generator().manual_seed(0)
    )
    next(iter(loader))  # warm-up (file open, first decode)
    batches, n, t0 = [], 0, time.perf_counter()
    while n < samples:
        for b in loader:
            batches.append(b)
            n += len(b["action"])
            if n >= samples:
                break
    return n / (time.perf_counter() - t0), batches


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--samples", type=int, default=400)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--num-points", type=int, default=512)
    a = p.parse_args()
    torch.set_num_threads(1)
    from lerobot_curveflow.data.collect import collect
    from lerobot_curveflow.pointcloud.processor import depth_to_points_step_from_dataset_meta

    work = Path(tempfile.mkdtemp(prefix="bench_loading_"))
    rows = []
    for layout in ("points", "points_flat", "depth", "state_only"):
        root = work / layout
        t = time.perf_counter()
        collect(
            task="push",
            episodes=a.episodes,
            root=root,
            repo_id=f"local/bench_{layout}",
            layout=layout,
            num_points=a.num_points,
            progress=False,
        )
        collect_s = time.perf_counter() - t
        rate, batches = measure(root, layout, samples=a.samples, batch_size=a.batch_size)
        size_mb = sum(f.stat().st_size for f in root.rglob("*") if f.is_file()) / 1e6
        rows.append((layout, rate, size_mb, collect_s))
        if layout == "depth":
            step = depth_to_points_step_from_dataset_meta(root, num_points=a.num_points)
            key = KEYS["depth"]
            t = time.perf_counter()
            n = 0
            for b in batches:
                step.observation({key: b[key]})
                n += len(b["action"])
            conv = n / (time.perf_counter() - t)
            rows.append(("depth -> points (step only)", conv, float("nan"), float("nan")))
            rows.append(
                ("depth + step (serial)", 1.0 / (1.0 / rate + 1.0 / conv), float("nan"), float("nan"))
            )
    base = rows[0][1]
    print(f"\n{a.episodes} episodes x 50 frames, windows: 2 obs + 16 actions, batch {a.batch_size}, 1 worker")
    print(f"{'layout':30s} {'samples/s':>10s} {'x points':>9s} {'size MB':>8s} {'collect s':>9s}")
    for name, rate, size, cs in rows:
        print(f"{name:30s} {rate:10.1f} {rate / base:9.2f} {size:8.1f} {cs:9.1f}")
    print(f"(datasets left in {work})")


if __name__ == "__main__":
    main()
