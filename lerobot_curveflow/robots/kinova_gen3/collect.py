"""Collect scripted-expert demonstrations of a twin task into a LeRobotDataset v3.

    python -m lerobot_curveflow.robots.kinova_gen3.collect --episodes 50 --root <dir> [--task sort_shapes]

``--task``: one of the twin's tasks (``tasks/``: sort, sort_shapes, ring_peg, battery_slot,
tool_container; default sort), ``--split unseen`` for its held-out objects. ``--camera-width 640
--camera-height 480``: the twin camera's depth stream at that size (default 160 x 120; the same field of view
and pose, so finer pixels on the same scene); evaluate such a checkpoint with ``--env.camera_width`` /
``--env.camera_height`` (``curveflow-kinova-trials`` reads the size from the checkpoint).
``--self-filter-margin 0.01``: the dataset's depth -> points step (and so that of every policy trained on it)
drops the points within 1 cm of the arm's link capsules, placed by each frame's joint angles
(``pointcloud/self_filter.py``); the stored depth is the same either way.

Layouts (``--layout``), those of the Fetch collector (``lerobot_curveflow.data.collect``, whose functions
this one uses):
- ``depth_video`` (default): ``observation.images.<camera>_depth`` as LeRobot's depth VIDEO feature
  (lossless 12-bit HEVC, exactly 1 mm per code over [0, 4.095] m); the twin's depth is integer millimetres,
  so LeRobot decodes it exactly, clamped to the quantiser's range (the stored camera spec masks both ends).
  Pixels outside the crop box grown by 1 mm are stored as 0 (``--mask-depth``, on by default): the
  step's crop drops them anyway, so the points are the same as from the full image.
- ``depth``: the same key as a LeRobot depth-image feature (float32 metres, ``info.is_depth_map``).
- ``state_only``: no depth feature, and ``observation.environment_state`` (8,) float32 = the simulator's
  object and target poses (``ENV_STATE_KEYS``): the dataset of state-based reference policies (LeRobot's
  ``diffusion`` on the state and the privileged poses, which no real robot gives; the depth layouts leave
  them out, so a checkpoint trained on those needs only what the robot gives). The same seeds give the
  same episodes as a depth layout.
LeRobot returns either depth layout in millimetres, like the robot's uint16 depth at deployment.
Every layout stores
- ``observation.state`` (17,) float32 = the robot's scalar features in order
  [ee.x/y/z (3), ee.r6_0..5 (6), gripper (1), joint_1..7 (7)] (``STATE_KEYS``; ``schema.py``),
- ``action`` (10,) float32 = what the robot's safety layer actually sent (``ACTION_KEYS``: absolute tool
  pose target and gripper), the policy's action_layout ["position:3", "rotation6d:6", "scalar:1"],
- optionally (``--rgb``) ``observation.images.<camera>`` (H, W, 3) uint8 (an image feature in every layout),
- ``<root>/meta/curveflow_pointcloud.json``: the ``curveflow_depth_to_points`` step config (this camera's
  intrinsics and camera-to-base extrinsic, depth_scale = 0.001 m/mm, crop box, table removal) and the
  state and action layouts, from where the policy takes them.

Episode i uses twin seed ``seed + i``; seeds where the expert fails are skipped and listed in the meta.
"""

from __future__ import annotations

import argparse
import copy
import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lerobot_curveflow.data.collect import (
    DEFAULT_LAYOUT,
    DEPTH_LAYOUTS,
    DEPTH_VIDEO_GOP,
    depth_feature,
    depth_layout_camera,
    depth_layout_meta,
    depth_video_encoder,
    mask_depth_outside,
)

from .config_kinova_gen3 import KinovaGen3CameraConfig, KinovaGen3Config
from .kinova_gen3 import KinovaGen3
from .safety import rotation_from_6d, rotation_to_6d
from .schema import ACTION_KEYS, ACTION_LAYOUT, ENV_STATE_KEYS, STATE_KEYS, STATE_LAYOUT
from .tasks import DEFAULT_TASK, SPLITS, TASK_NAMES, get_task

# Point-cloud crop for the sorting scene (base frame): the table area in reach, up to 0.6 m; the table
# plane (z = 0) is removed at 4 mm (depth quantisation at ~1.2 m is ~1 mm).
CROP_MIN = (0.05, -0.6, -0.01)
CROP_MAX = (0.95, 0.6, 0.6)
PLANE_Z = 0.004
LAYOUTS = (*DEPTH_LAYOUTS, "state_only")


def dataset_features(*, config: KinovaGen3Config, rgb: bool, layout: str = DEFAULT_LAYOUT) -> dict:
    cam = config.camera
    features = {
        "observation.state": {"dtype": "float32", "shape": (len(STATE_KEYS),), "names": list(STATE_KEYS)},
        "action": {"dtype": "float32", "shape": (len(ACTION_KEYS),), "names": list(ACTION_KEYS)},
    }
    if layout in DEPTH_LAYOUTS:
        features[f"observation.images.{cam.name}_depth"] = depth_feature(
            layout=layout, height=cam.height, width=cam.width
        )
    elif layout == "state_only":
        features["observation.environment_state"] = {
            "dtype": "float32",
            "shape": (len(ENV_STATE_KEYS),),
            "names": list(ENV_STATE_KEYS),
        }
    else:
        raise ValueError(f"layout must be one of {LAYOUTS}, got '{layout}'")
    if rgb:
        features[f"observation.images.{cam.name}"] = {
            "dtype": "image",
            "shape": (cam.height, cam.width, 3),
            "names": ["height", "width", "channels"],
        }
    return features


def run_expert_episode(
    robot: KinovaGen3,
    *,
    seed: int,
    max_steps: int | None = None,
    on_frame=None,
    force_yaw_zero: bool = False,
    observe_camera: bool = True,
    target_error: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> bool:
    """Reset the twin with ``seed`` and run its task's expert; ``on_frame(obs, sent, env_state)`` per step
    (the robot's observation, the action its safety layer sent, ``twin.privileged_state()`` when observed).
    ``target_error`` (dx, dy in metres, dyaw in rad): the expert sees the target fixture that far off, as a
    policy that estimates it would (``benchmarks/kinova_expert_success.py --target-error``).

    True on success. ``max_steps`` None: the task's. ``observe_camera=False`` (no ``on_frame``) reads the
    arm state without rendering: the same episode, several times faster (success-rate measurements).
    """
    from .expert import TaskExpert

    twin = robot.backend
    layout = twin.reset(seed=seed)
    task = twin.task
    expert = TaskExpert(
        task=task,
        variant=task.variant(layout.object, split=twin.split),
        period_s=robot.config.period_s,
        force_yaw_zero=force_yaw_zero,
    )
    if not observe_camera and on_frame is not None:
        raise ValueError("on_frame needs the camera observation (observe_camera=True)")
    for _ in range(task.max_steps if max_steps is None else max_steps):
        if observe_camera:
            obs = robot.get_observation()
            ee_pos = np.array([obs["ee.x.pos"], obs["ee.y.pos"], obs["ee.z.pos"]])
            ee_rot = rotation_from_6d(np.array([obs[f"ee.r6_{i}.pos"] for i in range(6)]))
        else:
            state = twin.read_state()
            ee_pos, ee_rot = state.position, state.rotation
        obj_pos, obj_rot = twin.object_pose()
        target_pos, target_yaw = twin.target_pose()
        target_pos = target_pos + np.array([target_error[0], target_error[1], 0.0])
        target_yaw = target_yaw + target_error[2]
        env_state = twin.privileged_state() if on_frame is not None else None  # as observed
        pos, rot, grip = expert(
            ee_position=ee_pos,
            ee_rotation=ee_rot,
            object_position=obj_pos,
            object_rotation=obj_rot,
            target_position=target_pos,
            target_yaw=target_yaw,
        )
        action = dict(zip(ACTION_KEYS, [*pos, *rotation_to_6d(rot), grip]))
        sent = robot.send_action(action)
        if on_frame is not None:
            on_frame(obs, sent, env_state)
        if expert.done:
            break
    robot.advance_twin(10)  # let the object settle before judging
    return twin.is_success()


def twin_collect_config(
    *, camera_width: int | None = None, camera_height: int | None = None
) -> KinovaGen3Config:
    """The synchronous twin the collector steps, its camera ``camera_width`` x ``camera_height`` pixels (None:
    the camera config's default; the intrinsics follow from the size and the twin's field of view)."""
    default = KinovaGen3CameraConfig()
    camera = KinovaGen3CameraConfig(
        width=default.width if camera_width is None else int(camera_width),
        height=default.height if camera_height is None else int(camera_height),
    )
    return KinovaGen3Config(
        twin_realtime=False,
        calibration_dir=Path(tempfile.gettempdir()) / "kinova_gen3_calib",
        write_camera_file=False,
        camera=camera,
    )


def collect(
    *,
    episodes: int = 50,
    root: str | Path,
    task: str | None = None,
    split: str | None = None,
    repo_id: str | None = None,
    seed: int = 0,
    max_steps: int | None = None,
    rgb: bool = False,
    num_points: int = 512,
    overwrite: bool = False,
    progress: bool = True,
    max_failures: int | None = None,
    config: KinovaGen3Config | None = None,
    layout: str = DEFAULT_LAYOUT,
    depth_video_gop: int = DEPTH_VIDEO_GOP,
    mask_depth: bool = True,
    self_filter_margin: float | None = None,
):
    """Write ``episodes`` successful expert episodes to a LeRobotDataset v3 at ``root``; returns it.

    ``task`` / ``split``: the twin's task and object split (None: the config's; default ``sort``,
    ``train``); the frames' task string is the task's description. ``max_steps`` None: the task's.
    ``layout``: ``depth_video`` (default), ``depth`` or ``state_only`` (module docstring); ``mask_depth``
    stores 0 for the pixels outside the crop box (grown by 1 mm), which the step's crop drops anyway.
    ``self_filter_margin`` (m): the step drops the arm's own points (module docstring); None: it keeps them.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_curveflow.pointcloud.processor import DepthToPointsStep, write_pointcloud_meta

    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got '{layout}'")
    if self_filter_margin is not None:
        if layout == "state_only":
            raise ValueError("a self filter needs a depth layout: the state_only layout has no points")
        from lerobot_curveflow.pointcloud.self_filter import SelfFilter

        SelfFilter(robot="kinova_gen3", margin=self_filter_margin)  # a bad margin fails before the episodes
    root = Path(root)
    if root.exists():
        if not overwrite:
            raise FileExistsError(f"{root} exists; pass overwrite=True (--overwrite) to replace it")
        shutil.rmtree(root)
    # the caller's config is left as given: task, split, camera_failure and use_rgb are set on a copy
    config = copy.deepcopy(config) or twin_collect_config()
    if config.backend != "twin" or config.twin_realtime:
        raise ValueError("the collector needs backend='twin' with twin_realtime=False")
    if task is not None:
        get_task(task)  # a clear error for an unknown name
        config.task = task
    if split is not None:
        if split not in SPLITS:
            raise ValueError(f"split must be one of {list(SPLITS)}, got '{split}'")
        config.task_split = split
    twin_task = get_task(config.task)
    suffix = "" if config.task_split == "train" else f"_{config.task_split}"
    config.camera_failure = "error"  # a demo frame must be a real view
    config.camera.use_rgb = config.camera.use_rgb or rgb  # the twin renders colour only when it is stored
    cam = config.camera
    depth_key = f"observation.images.{cam.name}_depth"
    spec = cam.depth_to_points_spec()
    spec_m = {**spec, "depth_scale": 1.0}  # the frames below hold depth in metres
    video = layout == "depth_video"
    ds = LeRobotDataset.create(
        repo_id=repo_id or f"local/kinova_gen3_{twin_task.name}{suffix}",
        fps=config.fps,
        features=dataset_features(config=config, rgb=rgb, layout=layout),
        root=root,
        robot_type="kinova_gen3",
        use_videos=video,
        depth_encoder=depth_video_encoder(gop=depth_video_gop) if video else None,
    )
    robot = KinovaGen3(config)
    robot.connect()
    max_failures = episodes if max_failures is None else max_failures
    kept, failed, s = [], [], seed

    def on_frame(obs, sent, env_state):
        frame = {
            "observation.state": np.array([obs[k] for k in STATE_KEYS], dtype=np.float32),
            "action": np.array([sent[k] for k in ACTION_KEYS], dtype=np.float32),
            "task": twin_task.description,
        }
        if layout == "state_only":
            frame["observation.environment_state"] = env_state
        else:
            depth = obs[f"{cam.name}_depth"].astype(np.float32) * cam.depth_scale  # (H, W, 1) metres
            if mask_depth:
                depth = mask_depth_outside(
                    depth[..., 0], camera=spec_m, crop_min=CROP_MIN, crop_max=CROP_MAX, plane_z=PLANE_Z
                )[..., None]
            frame[depth_key] = depth
        if rgb:
            frame[f"observation.images.{cam.name}"] = obs[cam.name]
        ds.add_frame(frame)

    bar = tqdm(total=episodes, desc=f"collect kinova {twin_task.name}{suffix}", disable=not progress)
    try:
        while len(kept) < episodes:
            if run_expert_episode(robot, seed=s, max_steps=max_steps, on_frame=on_frame):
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
        robot.disconnect()
        ds.finalize()
    # LeRobot returns stored depth maps in millimetres.
    spec_mm = depth_layout_camera({**spec, "depth_scale": 1e-3}, layout=layout)
    step = DepthToPointsStep(
        cameras=[spec_mm],
        crop_min=list(CROP_MIN),
        crop_max=list(CROP_MAX),
        plane_z=PLANE_Z,
        num_points=num_points,
        self_filter=None
        if self_filter_margin is None
        else {"robot": "kinova_gen3", "margin": float(self_filter_margin)},
    )
    meta_path = write_pointcloud_meta(root=root, step=step)
    payload = json.loads(meta_path.read_text())
    payload.update(
        {
            "layout": layout,
            **depth_layout_meta(layout=layout, gop=depth_video_gop, mask_depth=mask_depth),
            "task": f"kinova_gen3_{twin_task.name}",
            "task_split": config.task_split,
            "task_description": twin_task.description,
            "seeds": kept,
            "failed_seeds": failed,
            "state_keys": list(STATE_KEYS),
            "action_keys": list(ACTION_KEYS),
            "state_layout": list(STATE_LAYOUT),
            "action_layout": list(ACTION_LAYOUT),
            **({"environment_state_keys": list(ENV_STATE_KEYS)} if layout == "state_only" else {}),
        }
    )
    meta_path.write_text(json.dumps(payload, indent=2))
    # The same camera and layouts in meta/info.json, which LeRobot's dataset tools keep (they drop the file).
    from lerobot_curveflow.pointcloud.calibration import write_collector_info

    write_collector_info(
        root=root, step=step, state_layout=list(STATE_LAYOUT), action_layout=list(ACTION_LAYOUT)
    )
    return ds


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--root", required=True)
    p.add_argument("--task", default=DEFAULT_TASK, choices=TASK_NAMES, help="the twin's task")
    p.add_argument(
        "--split", default="train", choices=SPLITS, help="the task's objects: train or unseen (held out)"
    )
    p.add_argument("--repo-id", default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=None, help="per episode (default: the task's)")
    p.add_argument("--num-points", type=int, default=512)
    p.add_argument("--rgb", action="store_true", help="also store the RGB image")
    p.add_argument(
        "--layout",
        default=DEFAULT_LAYOUT,
        choices=LAYOUTS,
        help="state_only: no depth, the simulator's poses instead (for state-based references such as diffusion)",
    )
    p.add_argument("--depth-video-gop", type=int, default=DEPTH_VIDEO_GOP)
    p.add_argument(
        "--mask-depth",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="store depth outside the crop box as 0 (same points, faster video decoding)",
    )
    cam = KinovaGen3CameraConfig()
    p.add_argument(
        "--camera-width", type=int, default=cam.width, help="the twin camera's depth stream (pixels)"
    )
    p.add_argument("--camera-height", type=int, default=cam.height)
    p.add_argument(
        "--self-filter-margin",
        type=float,
        default=None,
        metavar="M",
        help="the points within M metres of the arm's links are dropped by the dataset's depth -> points step "
        "(default: kept)",
    )
    p.add_argument("--overwrite", action="store_true")
    a = p.parse_args(argv)
    if a.camera_width < 1 or a.camera_height < 1:
        p.error(f"--camera-width and --camera-height must be >= 1, got {a.camera_width}x{a.camera_height}")
    ds = collect(
        episodes=a.episodes,
        root=a.root,
        task=a.task,
        split=a.split,
        repo_id=a.repo_id,
        seed=a.seed,
        max_steps=a.max_steps,
        rgb=a.rgb,
        num_points=a.num_points,
        overwrite=a.overwrite,
        layout=a.layout,
        depth_video_gop=a.depth_video_gop,
        mask_depth=a.mask_depth,
        self_filter_margin=a.self_filter_margin,
        config=twin_collect_config(camera_width=a.camera_width, camera_height=a.camera_height),
    )
    print(f"wrote {ds.meta.total_episodes} episodes, {ds.meta.total_frames} frames to {a.root}")


if __name__ == "__main__":
    main()
