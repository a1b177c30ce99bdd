"""Re-write a dataset of this package's collectors the way LeRobot's own tools write one, then give its camera.

    uv run python examples/rewrite_with_lerobot.py --src outputs/main_job/data/fetch_push \\
        --dst outputs/lerobot_push/data/fetch_push

The copy is made with LeRobot's functions only (``hw_to_dataset_features``, ``LeRobotDataset.create``,
``add_frame``, its default depth encoder: 12-bit log HEVC over 0.01-10 m), the depth as uint16 millimetres
as a RealSense gives it, with no file of this package: the state, action and depth of every frame, nothing
else. Its camera (intrinsics, pose, workspace) is then given by ``curveflow-camera --calibration`` from a
calibration file written next to the copy, which is what a user with their own robot does. The copy has no
layouts (a user's dataset has none): training it with the main job's command gives them as flags,

    uv run python examples/main_job.py --keep --output outputs/lerobot_push -- \\
        --policy.state_layout=[position:3,position:3,scalar:2] --policy.action_layout=[vector:3,scalar:1]

next to ``examples/main_job.py --keep --output outputs/own_push`` on the source, which measures whether a
LeRobot-recorded dataset learns as well as the package's own format (results/README.md, "A dataset
recorded with LeRobot's tools").

``--joint-space`` (a Kinova twin dataset, ``curveflow-kinova-collect``) writes what a joint-space arm would
have recorded instead: joint angles and gripper in the state, joint-angle targets and gripper in the
action (``lerobot_curveflow/robots/kinova_gen3/joint_space.py``), trained with ``--policy.joint_space=true``
and evaluated with ``--env.type=curveflow_kinova --env.control=joint``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
from tqdm import tqdm


def calibration_of(src: Path) -> dict:
    """The source's camera step as a ``curveflow-camera`` calibration (one camera)."""
    from lerobot_curveflow.pointcloud.processor import depth_to_points_step_from_dataset_meta

    step = depth_to_points_step_from_dataset_meta(src)
    if step is None or len(step.cameras) != 1:
        raise SystemExit(
            f"{src}: needs exactly one depth camera in its meta (found {step and step.camera_keys})"
        )
    (cam,) = step.cameras
    return {
        "key": cam["key"],
        "fx": cam["fx"],
        "fy": cam["fy"],
        "cx": cam["cx"],
        "cy": cam["cy"],
        "extrinsic": cam["extrinsic"],
        "crop_min": step.crop_min,
        "crop_max": step.crop_max,
        "plane_z": step.plane_z,
        "depth_unit": "mm",
        **({} if step.self_filter is None else {"self_filter": dict(step.self_filter)}),
    }


def rewrite(*, src: Path, dst: Path, joint_space: bool = False) -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.feature_utils import hw_to_dataset_features

    from lerobot_curveflow.data import video_backend
    from lerobot_curveflow.pointcloud import calibration

    video_backend.install()
    calib = calibration_of(src)
    key = calib.pop("key")
    source = LeRobotDataset(f"local/{src.name}", root=src)
    feats = source.meta.features
    h, w = feats[key]["shape"][:2]
    cam = key.removeprefix("observation.images.")
    features = {
        **hw_to_dataset_features({cam: (h, w, 1)}, "observation"),
        "observation.state": {k: feats["observation.state"][k] for k in ("dtype", "shape", "names")},
        "action": {k: feats["action"][k] for k in ("dtype", "shape", "names")},
    }
    to_joints = None
    if joint_space:
        from lerobot_curveflow.robots.kinova_gen3.joint_space import (
            MAX_RESIDUAL_DEG,
            MAX_RESIDUAL_M,
            JointSpaceFrames,
        )
        from lerobot_curveflow.robots.kinova_gen3.schema import JOINT_ACTION_KEYS, JOINT_STATE_KEYS

        if source.meta.robot_type != "kinova_gen3":
            raise SystemExit(
                f"--joint-space needs a Kinova twin dataset; {src} is {source.meta.robot_type!r}"
            )
        if (
            calib.get("self_filter") is not None
        ):  # the same arm, its joints where the joint-space state has them
            calib["self_filter"] = {**calib["self_filter"], "robot": "kinova_gen3_joint_space"}
        to_joints = JointSpaceFrames()
        for name, keys in (("observation.state", JOINT_STATE_KEYS), ("action", JOINT_ACTION_KEYS)):
            features[name] = {"dtype": "float32", "shape": (len(keys),), "names": list(keys)}
    shutil.rmtree(dst, ignore_errors=True)
    out = LeRobotDataset.create(
        repo_id=f"local/{dst.name}",
        fps=source.meta.fps,
        features=features,
        root=dst,
        robot_type=source.meta.robot_type,
    )
    episode = None
    for i in tqdm(range(len(source)), desc=f"rewrite {src.name}"):
        item = source[i]
        ep = int(item["episode_index"])
        if episode is not None and ep != episode:
            out.save_episode()
        episode = ep
        depth_mm = np.rint(item[key].numpy()[0]).clip(0, 65535).astype(np.uint16)[..., None]
        state, action = item["observation.state"].numpy(), item["action"].numpy()
        if to_joints is not None:
            state, action = to_joints(state, action)
        out.add_frame(
            {
                "observation.state": state,
                "action": action,
                key: depth_mm,
                "task": item["task"],
            }
        )
    out.save_episode()
    out.finalize()
    if to_joints is not None:
        print(
            f"joint targets: {to_joints.unsolved} of {len(source)} frames missed their pose target by more than "
            f"{MAX_RESIDUAL_M * 1e3:g} mm / {MAX_RESIDUAL_DEG:g} deg (largest miss {to_joints.max_residual_m * 1e3:.2f} mm, "
            f"{to_joints.max_residual_deg:.3f} deg)"
        )
    calib_file = dst.parent / f"{dst.name}_camera.json"
    calib_file.write_text(json.dumps(calib, indent=2))
    calibration.main(["--root", str(dst), "--key", key, "--calibration", str(calib_file)])
    return dst


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--src", type=Path, required=True, help="a dataset of this package's collectors")
    p.add_argument("--dst", type=Path, required=True)
    p.add_argument(
        "--joint-space", action="store_true", help="a Kinova dataset as a joint-space arm would record it"
    )
    args = p.parse_args()
    rewrite(src=args.src, dst=args.dst, joint_space=args.joint_space)


if __name__ == "__main__":
    main()
