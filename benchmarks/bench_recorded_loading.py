"""Training samples/s per DataLoader worker at a real camera's 640x480, on a dataset recorded with LeRobot's tools.

    uv run python benchmarks/bench_recorded_loading.py [--episodes 4] [--frames 60] [--samples 64]

The dataset is written with LeRobot's own functions only (``hw_to_dataset_features``, ``LeRobotDataset.create``,
its default depth encoder: 12-bit log HEVC), as ``lerobot-record`` writes an SO-101 with a RealSense: uint16
millimetres of a synthetic table scene (a plane 0.8 m below a camera looking down, three moving blocks,
+-2 mm noise, 2% holes), 6 joints. Its camera is given as ``curveflow-camera`` gives it. The same frames
are also written in this package's own format (``depth_video``: linear 1 mm codes, the pixels outside the
workspace stored as 0, ``meta/curveflow_pointcloud.json``), as its collectors write them.

Each row is one way a training sample (2 depth frames + 16 actions, ``num_workers=0``) reaches the policy
as points (N = 512): LeRobot's reader and then the policy's ``curveflow_depth_to_points`` step per sample
(what training does without the fast reader), at strides 1, 2 and 4; and the fast reader
(``CURVEFLOW_FAST_READER=1``), whose clouds are computed once per frame (the build, timed per frame) and
then served from memory (samples/s). All rows run in one process, interleaved over ``--rounds``; the
median is printed. Absolute rates depend on the day's machine (shared VMs): compare rows of one run.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import torch

KEY = "observation.images.front_depth"
H, W = 480, 640
CAMERA = {"fx": 615.0, "fy": 615.0, "cx": 319.5, "cy": 239.5, "xyz": [0.0, 0.0, 0.8], "quaternion_xyzw": [1.0, 0.0, 0.0, 0.0]}  # fmt: skip
WORKSPACE = {"crop_min": [-0.3, -0.25, -0.01], "crop_max": [0.3, 0.25, 0.3], "plane_z": 0.005}
FPS = 20


def scene_depth(t: int, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 1) uint16 mm: the table 800 mm away, three 40-60 mm blocks moving, noise, 2% holes."""
    depth = np.full((H, W), 800.0)
    for i, (r, c, size, height) in enumerate([(200, 180, 70, 50), (300, 420, 90, 60), (120, 500, 60, 40)]):
        c = int(c + 3 * t * (1 if i % 2 else -1)) % (W - size)
        depth[r : r + size, c : c + size] = 800.0 - height
    depth += rng.normal(0.0, 1.0, depth.shape).round()
    depth[rng.random(depth.shape) < 0.02] = 0
    return depth.astype(np.uint16)[..., None]


def write_datasets(base: Path, *, episodes: int, frames: int) -> tuple[Path, Path]:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.feature_utils import hw_to_dataset_features

    from lerobot_curveflow.data.collect import depth_video_encoder, mask_depth_outside
    from lerobot_curveflow.pointcloud.calibration import (
        camera_spec_from_calibration,
        normalize_calibration,
        write_dataset_camera,
    )
    from lerobot_curveflow.pointcloud.processor import DepthToPointsStep, write_pointcloud_meta

    joints = {f"j{i}.pos": float for i in range(6)}
    features = {
        **hw_to_dataset_features({**joints, "front_depth": (H, W, 1)}, "observation"),
        **hw_to_dataset_features(joints, "action"),
    }
    recorded, own = base / "recorded", base / "package_format"
    rng = np.random.default_rng(0)
    frames_mm = [[scene_depth(t + 7 * e, rng) for t in range(frames)] for e in range(episodes)]
    calib = normalize_calibration({**CAMERA, **WORKSPACE}, key=KEY)
    spec = camera_spec_from_calibration(key=KEY, calibration=calib, feature={"shape": (H, W, 1), "info": {}})
    for root, encoder in ((recorded, None), (own, depth_video_encoder())):
        kwargs = {} if encoder is None else {"depth_encoder": encoder}
        ds = LeRobotDataset.create(
            repo_id=f"local/{root.name}", fps=FPS, features=features, root=root, **kwargs
        )
        for e in range(episodes):
            for t in range(frames):
                depth = frames_mm[e][t]
                if (
                    encoder is not None
                ):  # the package's collectors store the pixels outside the workspace as 0
                    metres = mask_depth_outside(
                        depth[..., 0] * 1e-3, camera={**spec, "depth_scale": 1.0}, **WORKSPACE
                    )
                    depth = (metres * 1e3).round().astype(np.uint16)[..., None]
                q = np.full(6, 0.01 * t, dtype=np.float32)
                ds.add_frame({"observation.state": q, "action": q, KEY: depth, "task": "bench"})
            ds.save_episode()
        ds.finalize()
    write_dataset_camera(root=recorded, key=KEY, calibration={**CAMERA, **WORKSPACE})
    own_spec = {**spec, "min_depth": 5e-4, "max_depth": 4.095 - 5e-4}
    write_pointcloud_meta(root=own, step=DepthToPointsStep(cameras=[own_spec], num_points=512, **WORKSPACE))
    return recorded, own


def windowed(root: Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    deltas = {
        "observation.state": [-1 / FPS, 0.0],
        "action": [i / FPS for i in range(16)],
        KEY: [-1 / FPS, 0.0],
    }
    return LeRobotDataset(f"local/{root.name}", root=root, delta_timestamps=deltas)


def per_sample_rate(root: Path, *, stride: int, samples: int, seed: int) -> float:
    """Samples/s: LeRobot's reader, then the policy's step on each sample's 2-frame window."""
    from lerobot_curveflow.pointcloud.processor import (
        DepthToPointsStep,
        depth_to_points_step_from_dataset_meta,
    )

    step = depth_to_points_step_from_dataset_meta(root, num_points=512)
    config = step.get_config()
    config["cameras"] = [{**c, "stride": stride} for c in config["cameras"]]
    step = DepthToPointsStep(**config)
    ds = windowed(root)
    order = np.random.default_rng(seed).permutation(len(ds))[:samples]
    start = time.perf_counter()
    for i in order:
        item = ds[int(i)]
        step.points_from_depth({KEY: item[KEY]})
    return samples / (time.perf_counter() - start)


def fast_reader_rates(root: Path, *, samples: int, seed: int) -> tuple[float, float]:
    """(ms per frame to build the cache, samples/s served from it) of the fast reader."""
    from lerobot_curveflow.data import fast_reader

    fast_reader.install()
    try:
        ds = windowed(root)
        start = time.perf_counter()
        ds[0]  # builds the cache: every frame decoded once and turned into its cloud
        build_ms = 1e3 * (time.perf_counter() - start) / ds.num_frames
        order = np.random.default_rng(seed).permutation(len(ds))[:samples]
        start = time.perf_counter()
        for i in order:
            ds[int(i)]
        return build_ms, samples / (time.perf_counter() - start)
    finally:
        fast_reader.uninstall()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--samples", type=int, default=64, help="samples per row per round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    from lerobot_curveflow.data import video_backend

    video_backend.install()
    with tempfile.TemporaryDirectory() as tmp:
        recorded, own = write_datasets(Path(tmp), episodes=args.episodes, frames=args.frames)
        rows: dict[str, list[float]] = {}
        builds: dict[str, list[float]] = {}
        for r in range(args.rounds):
            for name, root in (("LeRobot-recorded (log video, full image)", recorded), ("package format (linear, masked)", own)):  # fmt: skip
                for stride in (1, 2, 4):
                    rate = per_sample_rate(root, stride=stride, samples=args.samples, seed=r)
                    rows.setdefault(f"{name}: LeRobot reader + step, stride {stride}", []).append(rate)
                build_ms, rate = fast_reader_rates(root, samples=args.samples * 10, seed=r)
                rows.setdefault(f"{name}: fast reader (cached clouds), stride 1", []).append(rate)
                builds.setdefault(f"{name}: fast reader (cached clouds), stride 1", []).append(build_ms)
        print(
            f"\n640x480, 2-frame windows + 16 actions, N = 512, {args.threads} thread(s), median of {args.rounds} rounds"
        )
        print("| reading | samples/s per worker | ms per sample | cache build, ms per frame |")
        print("|---|---|---|---|")
        for name, rates in rows.items():
            med = statistics.median(rates)
            build = f"{statistics.median(builds[name]):.1f}" if name in builds else "-"
            print(f"| {name} | {med:.1f} ({min(rates):.1f}-{max(rates):.1f}) | {1e3 / med:.1f} | {build} |")


if __name__ == "__main__":
    main()
