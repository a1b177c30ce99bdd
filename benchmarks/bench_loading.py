"""Samples/s per DataLoader worker for each dataset layout, side by side in one run, and depth exactness.

    uv run python benchmarks/bench_loading.py [--episodes 10] [--samples 320] [--rounds 3] [--gops 1 2]

Each layout is collected with the scripted Push expert (same seeds), then loaded through LeRobot's
`LeRobotDataset` with the policy's windows (2 observation frames, 16 actions) and a DataLoader with
num_workers=0 (the rate of one worker). The machine is shared, so all datasets are collected first and
then measured in interleaved rounds; the median over rounds is printed with the range. Layouts (see lerobot_curveflow/data/collect.py): `points`
(Array2D), `points_flat`, `depth` (depth image in the parquet files), `depth_video` (LeRobot depth video,
HEVC lossless, 1 mm codes; one row per GOP size) and `state_only` (LeRobot's floor: only small vectors).
The depth layouts store the pixels outside the workspace as 0 (the collector's default); `--full-image`
(on by default) adds rows of the same layouts with the full depth image, to show what the mask buys, and
`--cached` (on by default) a row that reads the first depth_video dataset with the opt-in cached depth
decoder (`CURVEFLOW_CACHED_DEPTH_DECODER=1`, lerobot_curveflow/data/depth_decoding.py).

For the depth layouts the policy-side conversion (`curveflow_depth_to_points`, FPS to N) is also timed
on the loaded batches, since it runs in the training process, and LeRobot's video query alone (pyav open,
seek, decode, dequantise of a 2-frame window) is timed per sample. The depth datasets are then checked
for exactness: episode 0 is replayed in the env, and every decoded pixel that survives the crop is
back-projected and compared with the same pixel back-projected from the renderer's float depth (the
truth, exact to < 0.001 mm); errors are reported for all cropped points and for the cube's points.
"""

from __future__ import annotations

import argparse
import logging
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import torch

DEPTH_KEY = "observation.images.external_camera_0_depth"
KEYS = {
    "points": "observation.points",
    "points_flat": "observation.points_flat",
    "depth": DEPTH_KEY,
    "depth_video": DEPTH_KEY,
    "state_only": None,
}


def make_dataset(root: Path, layout: str, *, fps: int = 25):
    """The dataset with the policy's windows (2 observation frames, 16 actions) on `layout`'s keys."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    deltas = {"observation.state": [-1 / fps, 0.0], "action": [i / fps for i in range(16)]}
    if KEYS[layout]:
        deltas[KEYS[layout]] = [-1 / fps, 0.0]
    return LeRobotDataset(f"local/bench_{layout}", root=root, delta_timestamps=deltas)


def measure(ds, *, samples: int, batch_size: int, seed: int = 0) -> tuple[float, list]:
    """Samples/s of one DataLoader worker (num_workers=0) over shuffled windowed samples."""
    loader = torch.utils.data.DataLoader(
        ds, batch_size=batch_size, shuffle=True, num_workers=0, generator=torch.Generator().manual_seed(seed)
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


def video_decode_ms(ds, *, key: str = DEPTH_KEY, count: int = 200, seed: int = 0) -> float:
    """Median ms of LeRobot's video query alone (pyav: open, seek, decode, dequantise) per 2-frame window."""
    reader = ds.reader
    rng = np.random.default_rng(seed)
    times = []
    for i in rng.integers(0, len(ds), size=count):
        item = reader.hf_dataset[int(i)]
        ep = item["episode_index"].item()
        q_idx, _ = reader._get_query_indices(item["index"].item(), ep)
        q_ts = reader._get_query_timestamps(item["timestamp"].item(), q_idx)
        t = time.perf_counter()
        reader._query_videos({key: q_ts[key]}, ep)
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1e3)


def pyav_variants_ms(video_path: Path, *, fps: int = 25, count: int = 300, seed: int = 0) -> dict[str, float]:
    """Median ms per 2-frame depth window: LeRobot's pyav decoder vs two decoder changes LeRobot could make.

    `lerobot`: `decode_video_frames_pyav` as LeRobot calls it (opens the file, FFmpeg's automatic thread
    count, seeks to the keyframe before the window, decodes forward). `one thread`: the same open/seek/decode
    with the decoder limited to one thread. `kept open`: one container and decoder reused across queries
    (seek + decode only), as LeRobot already does for torchcodec with its decoder cache.
    Every variant's frames are checked against LeRobot's.
    """
    import av
    from lerobot.datasets.video_utils import decode_video_frames_pyav

    rng = np.random.default_rng(seed)
    with av.open(str(video_path)) as c:
        n_frames = c.streams.video[0].frames
    windows = [(int(k) - 1, int(k)) for k in rng.integers(1, n_frames, size=count)]

    def own(container, first: int, last: int) -> list[np.ndarray]:
        stream = container.streams.video[0]
        container.seek(
            round(first / fps / stream.time_base) - 1, backward=True, any_frame=False, stream=stream
        )
        got = {}
        for frame in container.decode(stream):
            i = round(float(frame.pts * stream.time_base) * fps)
            got[i] = frame.to_ndarray(format="gray12le")
            if i >= last:
                break
        return [got[first], got[last]]

    def one_thread(first: int, last: int) -> list[np.ndarray]:
        with av.open(str(video_path)) as container:
            container.streams.video[0].codec_context.thread_count = 1
            return own(container, first, last)

    kept = av.open(str(video_path))
    try:
        variants = {
            "lerobot": lambda first, last: list(
                decode_video_frames_pyav(video_path, [first / fps, last / fps], 1 / (2 * fps), is_depth=True)[
                    :, 0
                ].numpy()
            ),
            "one thread": one_thread,
            "kept open": lambda first, last: own(kept, first, last),
        }
        times = {name: [] for name in variants}
        for first, last in windows:
            ref = None
            for name, fn in variants.items():
                t = time.perf_counter()
                frames = fn(first, last)
                times[name].append(time.perf_counter() - t)
                if ref is None:
                    ref = frames
                elif not all(np.array_equal(a, b) for a, b in zip(frames, ref, strict=True)):
                    raise AssertionError(f"{name}: frames differ from LeRobot's at window {first, last}")
    finally:
        kept.close()
    return {name: float(np.median(v) * 1e3) for name, v in times.items()}


def depth_errors(root: Path, *, episode_frames: int = 50) -> dict[str, float]:
    """Back-projection error (mm) of the stored depth vs the renderer's float depth, episode 0 replayed."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_curveflow.envs.fetch import FetchPointCloudEnv
    from lerobot_curveflow.pointcloud.depth import backproject, crop_mask
    from lerobot_curveflow.pointcloud.processor import depth_to_points_step_from_dataset_meta

    ds = LeRobotDataset("local/bench_exact", root=root, episodes=[0])
    step = depth_to_points_step_from_dataset_meta(root)
    spec = step._specs[0]
    env = FetchPointCloudEnv(task="push", num_points=step.num_points)
    all_err, cube_err, depth_err = [], [], []
    try:
        env.reset(seed=0)
        spec_m = env.camera_spec(depth_scale=1.0)
        for t in range(min(episode_frames, len(ds))):
            true_d = torch.from_numpy(env.last_depth.astype(np.float64))[None]
            true_p, true_v = backproject(depth=true_d, camera=spec_m)
            keep = true_v & crop_mask(points=true_p, box_min=step.crop_min, box_max=step.crop_max)
            stored = ds[t][DEPTH_KEY].to(torch.float64)  # (1, H, W) mm
            p, v = backproject(depth=stored, camera=spec)
            keep = keep & v
            err = (p - true_p).norm(dim=-1)[keep] * 1e3
            all_err.append(err)
            cube = env.privileged_obs()["observation"][3:6]
            near = ((true_p[keep] - torch.from_numpy(cube)).abs().max(dim=-1).values < 0.03).flatten()
            cube_err.append(err[near])
            depth_err.append((stored[0].flatten() - true_d[0].flatten() * 1e3).abs()[keep[0]])
            env.step(ds.hf_dataset[t]["action"].numpy())
    finally:
        env.close()
    all_e, cube_e, d_e = torch.cat(all_err), torch.cat(cube_err), torch.cat(depth_err)
    return {
        "points": float(all_e.numel()),
        "max_mm": float(all_e.max()),
        "mean_mm": float(all_e.mean()),
        "cube_points": float(cube_e.numel()),
        "cube_max_mm": float(cube_e.max()),
        "depth_max_mm": float(d_e.max()),
    }


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--samples", type=int, default=320, help="samples per layout per round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--num-points", type=int, default=512)
    p.add_argument("--gops", type=int, nargs="+", default=[1, 2], help="GOP sizes of the depth_video rows")
    p.add_argument(
        "--cached",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also read the first depth_video dataset with the opt-in cached depth decoder",
    )
    p.add_argument(
        "--full-image",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also measure the depth layouts without masking the pixels outside the workspace",
    )
    p.add_argument(
        "--layouts",
        nargs="+",
        default=["points", "points_flat", "depth", "depth_video", "state_only"],
        choices=list(KEYS),
    )
    a = p.parse_args()
    torch.set_num_threads(1)
    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)  # torchcodec fallback notice
    from lerobot_curveflow.data import depth_decoding
    from lerobot_curveflow.data.collect import collect
    from lerobot_curveflow.pointcloud.processor import depth_to_points_step_from_dataset_meta

    work = Path(tempfile.mkdtemp(prefix="bench_loading_"))
    runs = []  # (layout, gop, mask_depth, name)
    for layout in a.layouts:
        if layout == "depth_video":
            runs += [(layout, gop, True, f"{layout} (gop {gop})") for gop in a.gops]
            if a.full_image:
                runs.append((layout, a.gops[0], False, f"{layout} (gop {a.gops[0]}, full image)"))
        elif layout == "depth":
            runs.append((layout, None, True, layout))
            if a.full_image:
                runs.append((layout, None, False, f"{layout} (full image)"))
        else:
            runs.append((layout, None, True, layout))
    datasets, rows, exact, collect_s, size_mb, decode, variants = {}, [], [], {}, {}, {}, {}
    for layout, gop, mask, name in runs:
        root = work / name.replace(" ", "_").replace("(", "").replace(")", "").replace(",", "")
        t = time.perf_counter()
        collect(
            task="push",
            episodes=a.episodes,
            root=root,
            repo_id=f"local/bench_{layout}",
            layout=layout,
            num_points=a.num_points,
            progress=False,
            mask_depth=mask,
            **({"depth_video_gop": gop} if gop else {}),
        )
        collect_s[name] = time.perf_counter() - t
        size_mb[name] = sum(f.stat().st_size for f in root.rglob("*") if f.is_file()) / 1e6
        datasets[name] = (layout, root, make_dataset(root, layout))
        if layout == "depth_video" and a.cached and not any(v[0] == "cached" for v in datasets.values()):
            # The same dataset read with the opt-in cached depth decoder (lerobot_curveflow.data.depth_decoding).
            datasets[f"{name} + cached decoder"] = ("cached", root, datasets[name][2])
            size_mb[f"{name} + cached decoder"], collect_s[f"{name} + cached decoder"] = size_mb[name], 0.0
    # Interleaved rounds: the machine is shared, so each layout is measured once per round and the
    # median over rounds is reported (contention then hits all layouts alike).
    rates = {name: [] for name in datasets}
    last_batches = {}
    for r in range(a.rounds):
        for name, (layout, _, ds) in datasets.items():
            if layout == "cached":
                depth_decoding.install()
            try:
                rate, last_batches[name] = measure(ds, samples=a.samples, batch_size=a.batch_size, seed=r)
            finally:
                depth_decoding.uninstall()
            rates[name].append(rate)
    for name, (layout, root, ds) in datasets.items():
        rate = float(np.median(rates[name]))
        spread = f"{min(rates[name]):.0f}-{max(rates[name]):.0f}"
        rows.append((name, rate, spread, size_mb[name], collect_s[name]))
        if layout in ("depth", "depth_video"):
            step = depth_to_points_step_from_dataset_meta(root, num_points=a.num_points)
            t, n = time.perf_counter(), 0
            for b in last_batches[name]:
                step.observation({DEPTH_KEY: b[DEPTH_KEY]})
                n += len(b["action"])
            conv = n / (time.perf_counter() - t)
            nan = float("nan")
            rows.append((f"  {name} -> points (step)", conv, "", nan, nan))
            rows.append((f"  {name} + step (serial)", 1 / (1 / rate + 1 / conv), "", nan, nan))
            exact.append((name, depth_errors(root)))
        if layout == "depth_video":
            decode[name] = video_decode_ms(ds)
            video = next((root / "videos").rglob("*.mp4"))
            variants[name] = pyav_variants_ms(video)
    base = rows[0][1]
    print(f"\n{a.episodes} episodes x 50 frames, windows: 2 obs + 16 actions, batch {a.batch_size}, 1 worker")
    print(f"(median of {a.rounds} interleaved rounds of {a.samples} samples; range over rounds)")
    print(
        f"{'layout':38s} {'samples/s':>10s} {'range':>9s} {'ms/sample':>9s} {'x ' + rows[0][0]:>12s} "
        f"{'size MB':>8s} {'collect s':>9s}"
    )
    for name, rate, spread, size, cs in rows:
        print(
            f"{name:38s} {rate:10.1f} {spread:>9s} {1e3 / rate:9.2f} {rate / base:12.2f} {size:8.1f} {cs:9.1f}"
        )
    for name, ms in decode.items():
        print(f"LeRobot video query alone, {name}: median {ms:.2f} ms per 2-frame window")
    if variants:
        print(
            "\npyav decode of one 2-frame depth window (ms, median): LeRobot's vs decoder changes it could make"
        )
        print(f"{'layout':38s} {'lerobot':>8s} {'one thread':>10s} {'kept open':>9s}")
        for name, v in variants.items():
            print(f"{name:38s} {v['lerobot']:8.2f} {v['one thread']:10.2f} {v['kept open']:9.2f}")
    print("\nback-projection error of stored depth vs renderer truth (episode 0, cropped pixels, mm):")
    print(
        f"{'layout':24s} {'points':>8s} {'max':>7s} {'mean':>7s} {'cube pts':>8s} {'cube max':>8s} {'depth max':>9s}"
    )
    for name, e in exact:
        print(
            f"{name:24s} {e['points']:8.0f} {e['max_mm']:7.3f} {e['mean_mm']:7.3f} "
            f"{e['cube_points']:8.0f} {e['cube_max_mm']:8.3f} {e['depth_max_mm']:9.3f}"
        )
    print(f"(datasets left in {work})")


if __name__ == "__main__":
    main()
