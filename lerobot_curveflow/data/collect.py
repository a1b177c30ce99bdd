"""Collect scripted-expert demonstrations on the point-cloud envs into a LeRobotDataset v3.

    python -m lerobot_curveflow.data.collect --task push --episodes 100 --root <dir>
    curveflow-collect --suite metaworld --task pick-place --episodes 10 --root <dir>

Suites: ``fetch`` (Push / PickAndPlace / Reach, this package's experts, 50 steps) and ``metaworld`` (the 50
v3 tasks, Meta-World's own experts, 200 steps, DP3's filter: a demonstration is kept with >= 5 solved steps;
``envs/metaworld.py``). What follows is written for Fetch; Meta-World's names and sizes are in
``envs/metaworld_schema.py`` and its camera and env in the meta JSON's ``env``.

Layouts (`--layout`):
- `depth_video` (default): the camera's depth as a LeRobot depth VIDEO feature
  `observation.images.<camera>_depth` (`info.is_depth_map = true`; MP4, HEVC lossless, 12-bit `gray12le`,
  all-intra), quantised linearly with exactly 1 mm per code over [0, 4.095] m. LeRobot's decoder returns
  it as (1, H, W) float32 integer millimetres: |depth error| <= 0.5 mm (a uint16 mm depth camera's
  precision), back-projected points within 0.6 mm of the truth at 128 px. Video keys skip LeRobot's
  per-key windowed parquet query, which makes the image layout slow to load (benchmarks/bench_loading.py).
  The decoded depth is clamped to the quantiser's range, so the stored camera spec masks both ends.
  Pixels that fall outside the workspace crop box (grown by 1 mm) are stored as 0 = invalid (`--mask-depth`,
  on by default): the step's crop drops them anyway, so the points are the same as from the full image,
  and the masked depth video is smaller and faster to decode (measured by benchmarks/bench_loading.py;
  `--no-mask-depth` keeps the full image).
- `depth`: the same key as a LeRobot depth-image feature (float32 metres, lossless raw TIFF inside the
  parquet files); LeRobot returns it as (1, H, W) float32 millimetres, exact.
- `points`: `observation.points` (N, 3) float32 (Array2D), the naive layout.
- `points_flat`: `observation.points_flat` (3N,) float32.
- `state_only`: no observation of the scene (LeRobot's loading floor, for benchmarks).
Every layout also stores `observation.state` (8,), `action` (4,) (names, sizes and layouts:
`envs/fetch_schema.py`; the layouts are written to the meta JSON below, from where the policy takes
them), the task string and, for tasks with a
block, `observation.environment_state` (6,): the block's privileged pose (position, Euler angles), LeRobot's
key for environment state, so that a state-based reference policy can be trained on the same demos
(CurveFlow does not read it). The config of the
step that turns depth into points (intrinsics, extrinsic with depth_scale = 0.001 m/mm, crop, N) is written
to `<root>/meta/curveflow_pointcloud.json` (see `depth_to_points_step_from_dataset_meta`).

Episodes end `end_after_success` frames after the first frame at which the task is solved (default 10;
`None` keeps the env's full 50 steps). Without this, half of the Push frames are the expert holding still
after success, and a policy that cannot yet locate the block learns "do nothing" from them. Evaluation still
runs the env's 50 steps, so the policy sees those hold frames (zero motion) and must learn to stop.

Episode i uses env seed `seed + i` (seeds of failed expert runs are skipped and listed in the meta JSON,
so the dataset holds successful demonstrations only). lerobot-eval seeds from 1000 on: keep seeds apart.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

# `points_flat` is only for benchmarks/bench_loading.py (a flat cloud vs Array2D); it stays here because the
# benchmark would otherwise need a copy of this collector. `state_only` also trains the reference policy.
LAYOUTS = ("depth", "depth_video", "points", "points_flat", "state_only")
DEFAULT_LAYOUT = "depth_video"
DEPTH_LAYOUTS = ("depth", "depth_video")
# Depth video quantisation: 4095 12-bit codes of exactly 1 mm (LeRobot rounds decoded depth to mm).
DEPTH_VIDEO_MIN_M = 0.0
DEPTH_VIDEO_MAX_M = 4.095
# Depth outside the crop box grown by this margin is stored as 0 (1 mm depth codes move a point < 1 mm).
DEPTH_MASK_MARGIN_M = 1e-3
DEPTH_VIDEO_GOP = 1  # all-intra: 2 windowed frames decode 3 frames (measured fastest)
END_AFTER_SUCCESS = 10  # frames kept after the first solved frame (0.4 s at 25 Hz)
SUITES = ("fetch", "metaworld")
FETCH_TASKS = ("push", "pick_and_place", "reach")
DP3_MIN_SUCCESS_STEPS = 5  # DP3 keeps a Meta-World demonstration only with this many solved steps


@dataclass
class _Suite:
    """What the collector needs of a benchmark: its env, expert, schema, crop and how a demo is judged."""

    env: Any
    expert: Callable[[Any], np.ndarray]
    reset_expert: Callable[[], None]
    task_string: str
    schema: Any
    crop_min: tuple
    crop_max: tuple
    robot_type: str
    min_success_steps: int  # 0: the state after the last recorded action must be solved (Fetch)
    extra_meta: dict


def _make_suite(
    *,
    suite: str,
    task: str,
    num_points: int,
    image_size: int,
    sector: str,
    camera_orbit_deg: float,
    max_steps: int,
) -> _Suite:
    if suite == "fetch":
        from lerobot_curveflow.envs import fetch_schema
        from lerobot_curveflow.envs.experts import make_expert
        from lerobot_curveflow.envs.fetch import CROP_MAX, CROP_MIN, TASK_STRINGS, FetchPointCloudEnv

        if task not in FETCH_TASKS:
            raise ValueError(f"Fetch task must be one of {FETCH_TASKS}, got '{task}'")
        env = FetchPointCloudEnv(
            task=task,
            num_points=num_points,
            image_size=image_size,
            sector=sector,
            camera_orbit_deg=camera_orbit_deg,
            render_mode=None,
            bad_frames="error",  # a demo frame with no point in the crop is an error naming the camera key
        )
        expert = make_expert(task)
        return _Suite(
            env=env,
            expert=lambda e: expert(e.privileged_obs()),
            reset_expert=expert.reset,
            task_string=TASK_STRINGS[task],
            schema=fetch_schema,
            crop_min=CROP_MIN,
            crop_max=CROP_MAX,
            robot_type="fetch",
            min_success_steps=0,
            extra_meta={"sector": sector, "camera_orbit_deg": camera_orbit_deg},
        )
    if suite == "metaworld":
        from lerobot_curveflow.envs import metaworld_schema
        from lerobot_curveflow.envs.metaworld import CROP_MAX, CROP_MIN, MetaWorldPointCloudEnv, env_info
        from lerobot_curveflow.envs.metaworld import make_expert as make_mw_expert

        if sector != "all" or camera_orbit_deg:
            raise ValueError("--sector and --camera-orbit-deg are Fetch variants")
        env = MetaWorldPointCloudEnv(
            task=task,
            num_points=num_points,
            image_size=image_size,
            max_episode_steps=max_steps,
            terminate_on_success=False,  # the collector decides when a demonstration ends
            render_mode=None,
            bad_frames="error",
        )
        expert = make_mw_expert(task)
        return _Suite(
            env=env,
            expert=lambda e: np.clip(np.asarray(expert(e.privileged_obs()), dtype=np.float32), -1.0, 1.0),
            reset_expert=lambda: None,
            task_string=env.task_description,
            schema=metaworld_schema,
            crop_min=CROP_MIN,
            crop_max=CROP_MAX,
            robot_type="sawyer",
            min_success_steps=DP3_MIN_SUCCESS_STEPS,
            extra_meta={"env": env_info(env), "min_success_steps": DP3_MIN_SUCCESS_STEPS},
        )
    raise ValueError(f"suite must be one of {SUITES}, got '{suite}'")


def _quiet_writers() -> None:
    """The collector's own progress bar is the only one: LeRobot's video writer puts libav's default logger back
    after every episode (one "[mp4 @ ...] Starting second pass" line per episode at libav's INFO level) and
    ``datasets`` draws a bar for every saved episode. Warnings and errors still show."""
    import av
    import datasets

    av.logging.set_libav_level(av.logging.WARNING)
    datasets.disable_progress_bars()


def keep_demo(*, success_last: bool, success_steps: int, min_success_steps: int) -> bool:
    """Whether a demonstration is kept: Fetch (``min_success_steps`` 0) needs the state after its last
    recorded action solved; Meta-World needs ``min_success_steps`` solved steps (DP3's filter)."""
    if min_success_steps <= 0:
        return bool(success_last)
    return int(success_steps) >= int(min_success_steps)


def depth_video_encoder(*, gop: int = DEPTH_VIDEO_GOP):
    """LeRobot `DepthEncoderConfig` of the `depth_video` layout: HEVC lossless, gray12le, 1 mm per code.

    `gop` is the keyframe interval (LeRobot's pyav decoder seeks to the previous keyframe and decodes
    forward, so a short GOP keeps random access cheap).
    """
    from lerobot.configs import DepthEncoderConfig

    if gop < 1:
        raise ValueError(f"gop must be >= 1, got {gop}")
    return DepthEncoderConfig(
        vcodec="hevc",
        pix_fmt="gray12le",
        g=int(gop),
        # No B-frames: LeRobot's pyav decoder stops at the first frame whose pts reaches the last query.
        extra_options={"x265-params": "lossless=1:bframes=0:log-level=error"},
        depth_min=DEPTH_VIDEO_MIN_M,
        depth_max=DEPTH_VIDEO_MAX_M,
        use_log=False,
    )


def depth_feature(*, layout: str, height: int, width: int) -> dict:
    """LeRobot feature of a depth camera key in a depth layout: ``depth`` (image) or ``depth_video``."""
    if layout not in DEPTH_LAYOUTS:
        raise ValueError(f"depth layout must be one of {DEPTH_LAYOUTS}, got '{layout}'")
    return {
        "dtype": "image" if layout == "depth" else "video",
        "shape": (int(height), int(width), 1),
        "names": ["height", "width", "channels"],
        "info": {"is_depth_map": True},
    }


def mask_depth_outside(
    depth_m: np.ndarray, *, camera, crop_min, crop_max, plane_z: float | None = None
) -> np.ndarray:
    """Depth (H, W) in metres with the pixels outside the crop box grown by `DEPTH_MASK_MARGIN_M` set to 0.

    `camera` is the depth camera's `CameraSpec` (or its dict) with `depth_scale` 1 (metres).
    """
    from lerobot_curveflow.pointcloud.depth import CameraSpec, mask_outside_workspace

    spec = camera if isinstance(camera, CameraSpec) else CameraSpec.from_dict(dict(camera))
    return mask_outside_workspace(
        depth=torch.from_numpy(np.ascontiguousarray(depth_m, dtype=np.float32))[None],
        camera=spec,
        box_min=list(crop_min),
        box_max=list(crop_max),
        plane_z=plane_z,
        margin=DEPTH_MASK_MARGIN_M,
    )[0].numpy()


def depth_layout_camera(camera: dict, *, layout: str) -> dict:
    """The stored camera spec (dict) of a depth layout: the depth video's decoded depth is clamped to the
    quantiser's range, so its ends (far plane, too near) are masked."""
    camera = dict(camera)
    if layout == "depth_video":
        camera["min_depth"] = max(camera["min_depth"], DEPTH_VIDEO_MIN_M + 5e-4)
        camera["max_depth"] = min(camera["max_depth"], DEPTH_VIDEO_MAX_M - 5e-4)
    return camera


def depth_layout_meta(*, layout: str, gop: int, mask_depth: bool) -> dict:
    """What a depth layout adds to ``meta/curveflow_pointcloud.json`` (the video codec, the mask)."""
    meta: dict = {}
    if layout == "depth_video":
        meta["depth_video"] = {
            "codec": "hevc (x265 lossless), gray12le",
            "gop": gop,
            "code_step_mm": 1.0,
            "range_m": [DEPTH_VIDEO_MIN_M, DEPTH_VIDEO_MAX_M],
            "max_depth_error_mm": 0.5,
        }
    if layout in DEPTH_LAYOUTS:
        meta["depth_masked_outside_workspace"] = {"margin_m": DEPTH_MASK_MARGIN_M} if mask_depth else None
    return meta


def dataset_features(
    *,
    layout: str,
    camera_key: str,
    image_size: int,
    num_points: int,
    env_state: bool = False,
    schema: Any = None,
) -> dict:
    """LeRobot feature dict for a layout (state, action, the layout's observation key, and with
    ``env_state`` the privileged object pose as ``observation.environment_state``). ``schema``: the
    module with the names and sizes (``envs/fetch_schema.py``, the default, or ``envs/metaworld_schema.py``)."""
    from lerobot_curveflow.envs import fetch_schema as default_schema

    schema = schema or default_schema
    features = {
        "observation.state": {
            "dtype": "float32",
            "shape": (schema.STATE_DIM,),
            "names": list(schema.STATE_NAMES),
        },
        "action": {
            "dtype": "float32",
            "shape": (schema.ACTION_DIM,),
            "names": list(schema.ACTION_NAMES),
        },
    }
    if env_state:
        features["observation.environment_state"] = {
            "dtype": "float32",
            "shape": (schema.ENV_STATE_DIM,),
            "names": list(schema.ENV_STATE_NAMES),
        }
    if layout in DEPTH_LAYOUTS:
        features[camera_key] = depth_feature(layout=layout, height=image_size, width=image_size)
    elif layout == "points":
        features["observation.points"] = {"dtype": "float32", "shape": (num_points, 3), "names": None}
    elif layout == "points_flat":
        features["observation.points_flat"] = {"dtype": "float32", "shape": (num_points * 3,), "names": None}
    elif layout != "state_only":
        raise ValueError(f"layout must be one of {LAYOUTS}, got '{layout}'")
    return features


def collect(
    *,
    task: str = "push",
    suite: str = "fetch",
    episodes: int = 100,
    root: str | Path,
    repo_id: str | None = None,
    layout: str = DEFAULT_LAYOUT,
    seed: int = 0,
    max_steps: int | None = None,
    num_points: int = 512,
    image_size: int = 128,
    sector: str = "all",
    camera_orbit_deg: float = 0.0,
    overwrite: bool = False,
    progress: bool = True,
    max_failures: int | None = None,
    depth_video_gop: int = DEPTH_VIDEO_GOP,
    mask_depth: bool = True,
    end_after_success: int | None = END_AFTER_SUCCESS,
    keep_unsolved: bool = False,
):
    """Run the scripted expert for `episodes` successful episodes and write a LeRobotDataset v3 at `root`.

    `mask_depth` (depth layouts): store 0 (invalid) for the pixels outside the workspace crop box grown by
    `DEPTH_MASK_MARGIN_M`; the step's exact crop then gives the same points as from the full image.
    `max_steps`: the episode cap (None: Fetch 50, Meta-World 200, the envs' own lengths).
    `end_after_success`: frames recorded after the first solved frame before the episode ends; a Fetch
    episode is kept when the state after its last recorded action is still solved, a Meta-World one with
    >= 5 solved steps among its frames (else its seed is listed as failed). `None`: all `max_steps` frames.
    `keep_unsolved`: keep episodes that end unsolved too (tests record episodes too short to be solved).
    `suite`: "fetch" (``task`` push / pick_and_place / reach) or "metaworld" (any of the 50 v3 tasks, e.g.
    "pick-place"; Meta-World's scripted experts; a demonstration is kept with >= 5 solved steps, DP3's
    filter, and its layout, camera and episode length go into the meta JSON).
    Returns the (finalised, write-mode) LeRobotDataset; reopen it with `LeRobotDataset(repo_id, root=root)`.
    """
    max_steps = max_steps or (200 if suite == "metaworld" else 50)
    if end_after_success is not None and end_after_success < 0:
        raise ValueError(f"end_after_success must be >= 0 or None, got {end_after_success}")
    os.environ.setdefault("MUJOCO_GL", "egl")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if progress:
        _quiet_writers()

    from lerobot_curveflow.pointcloud.processor import DepthToPointsStep, write_pointcloud_meta

    root = Path(root)
    if root.exists():
        if not overwrite:
            raise FileExistsError(f"{root} exists; pass overwrite=True (--overwrite) to replace it")
        shutil.rmtree(root)
    src = _make_suite(
        suite=suite,
        task=task,
        num_points=num_points,
        image_size=image_size,
        sector=sector,
        camera_orbit_deg=camera_orbit_deg,
        max_steps=max_steps,
    )
    env, schema, crop_min, crop_max = src.env, src.schema, src.crop_min, src.crop_max
    task_name = getattr(env, "task", task)
    repo_id = repo_id or f"local/curveflow_{suite}_{task_name}"
    # The dataset is read back in millimetres (LeRobot's default depth_output_unit).
    spec_mm = env.camera_spec(depth_scale=1e-3)
    spec_m = env.camera_spec(depth_scale=1.0)  # the renderer's depth is in metres
    camera_key = spec_mm.key
    features = dataset_features(
        layout=layout,
        camera_key=camera_key,
        image_size=image_size,
        num_points=num_points,
        env_state="environment_state" in env.observation_space.spaces,
        schema=schema,
    )
    ds = LeRobotDataset.create(
        repo_id=repo_id,
        fps=env.metadata["render_fps"],
        features=features,
        root=root,
        robot_type=src.robot_type,
        use_videos=layout == "depth_video",
        depth_encoder=depth_video_encoder(gop=depth_video_gop) if layout == "depth_video" else None,
    )
    max_failures = episodes if max_failures is None else max_failures
    kept, failed, s = [], [], seed
    bar = tqdm(total=episodes, desc=f"collect {task_name}", disable=not progress)
    try:
        while len(kept) < episodes:
            obs, _ = env.reset(seed=s)
            src.reset_expert()
            success, solved_at, success_steps = False, None, 0
            for t in range(max_steps):
                if (
                    end_after_success is not None
                    and solved_at is not None
                    and t > solved_at + end_after_success
                ):
                    break  # frames solved_at .. solved_at + end_after_success are recorded
                action = src.expert(env)
                frame = {
                    "observation.state": obs["agent_pos"].astype(np.float32),
                    "action": action,
                    "task": src.task_string,
                }
                if "environment_state" in obs:
                    frame["observation.environment_state"] = obs["environment_state"].astype(np.float32)
                if layout in DEPTH_LAYOUTS:
                    depth = env.last_depth.astype(np.float32)
                    if mask_depth:
                        depth = mask_depth_outside(depth, camera=spec_m, crop_min=crop_min, crop_max=crop_max)
                    frame[camera_key] = depth[..., None]
                elif layout == "points":
                    frame["observation.points"] = obs["points"]
                elif layout == "points_flat":
                    frame["observation.points_flat"] = obs["points"].reshape(-1)
                ds.add_frame(frame)
                obs, _, terminated, truncated, info = env.step(action)
                success = info["is_success"]
                success_steps += int(success)
                if success and solved_at is None:
                    solved_at = t + 1  # the observation after this step is solved
                if terminated or truncated:
                    break
            kept_ok = keep_demo(
                success_last=success, success_steps=success_steps, min_success_steps=src.min_success_steps
            )
            if kept_ok or keep_unsolved:
                ds.save_episode()
                kept.append(s)
                bar.update(1)
            else:
                ds.clear_episode_buffer()
                failed.append(s)
                if len(failed) > max_failures:
                    raise RuntimeError(f"expert failed on {len(failed)} seeds: {failed}")
            s += 1
    finally:
        bar.close()
        env.close()
        ds.finalize()
    cam = depth_layout_camera(spec_mm.to_dict(), layout=layout)
    step = DepthToPointsStep(
        cameras=[cam], crop_min=list(crop_min), crop_max=list(crop_max), num_points=num_points
    )
    meta_path = write_pointcloud_meta(root=root, step=step)
    payload = json.loads(meta_path.read_text())
    payload.update(
        {
            "layout": layout,
            **depth_layout_meta(layout=layout, gop=depth_video_gop, mask_depth=mask_depth),
            "suite": suite,
            "task": task_name,
            "seeds": kept,
            "failed_seeds": failed,
            **src.extra_meta,
            "end_after_success": end_after_success,
            "state_layout": list(schema.STATE_LAYOUT),
            "action_layout": list(schema.ACTION_LAYOUT),
        }
    )
    meta_path.write_text(json.dumps(payload, indent=2))
    # The same camera and layouts in meta/info.json, which LeRobot's dataset tools keep (they drop the file).
    from lerobot_curveflow.pointcloud.calibration import write_collector_info

    write_collector_info(
        root=root, step=step, state_layout=list(schema.STATE_LAYOUT), action_layout=list(schema.ACTION_LAYOUT)
    )
    return ds


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--suite", default="fetch", choices=SUITES, help="fetch, or metaworld (DP3's observation)")
    p.add_argument(
        "--task",
        default="push",
        help=f"fetch: one of {FETCH_TASKS}; metaworld: any v3 task, e.g. pick-place (see envs/metaworld.py)",
    )
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--root", required=True)
    p.add_argument("--repo-id", default=None)
    p.add_argument("--layout", default=DEFAULT_LAYOUT, choices=LAYOUTS)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--max-steps", type=int, default=None, help="episode cap (default: fetch 50, metaworld 200)"
    )
    p.add_argument("--num-points", type=int, default=512)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--sector", default="all", choices=["all", "train", "test"])
    p.add_argument("--camera-orbit-deg", type=float, default=0.0)
    p.add_argument("--depth-video-gop", type=int, default=DEPTH_VIDEO_GOP)
    p.add_argument(
        "--mask-depth",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="store depth outside the workspace crop box as 0 (same points, faster video decoding)",
    )
    p.add_argument(
        "--end-after-success",
        type=int,
        default=END_AFTER_SUCCESS,
        help="frames kept after the first solved frame; a negative value keeps all --max-steps frames",
    )
    p.add_argument("--overwrite", action="store_true")
    a = p.parse_args(argv)
    if a.suite == "fetch" and a.task not in FETCH_TASKS:
        p.error(f"--task for fetch must be one of {FETCH_TASKS}, got '{a.task}'")
    max_steps = a.max_steps or (50 if a.suite == "fetch" else 200)
    ds = collect(
        task=a.task,
        suite=a.suite,
        episodes=a.episodes,
        root=a.root,
        repo_id=a.repo_id,
        layout=a.layout,
        seed=a.seed,
        max_steps=max_steps,
        num_points=a.num_points,
        image_size=a.image_size,
        sector=a.sector,
        camera_orbit_deg=a.camera_orbit_deg,
        overwrite=a.overwrite,
        depth_video_gop=a.depth_video_gop,
        mask_depth=a.mask_depth,
        end_after_success=None if a.end_after_success < 0 else a.end_after_success,
    )
    print(f"wrote {ds.meta.total_episodes} episodes, {ds.meta.total_frames} frames to {a.root}")


if __name__ == "__main__":
    main()
