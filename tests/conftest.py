"""Test-wide settings: offline Hub, offscreen MuJoCo, one torch thread (CI has 2 cores)."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np
import pytest
import torch

torch.set_num_threads(1)


def _make_tiny_dataset(
    root,
    *,
    task: str = "push",
    episodes: int = 2,
    max_steps: int = 10,
    layout: str | None = None,
    num_points: int = 512,
    image_size: int = 128,
):
    """A small dataset (default 2 episodes x 10 steps, seeds 0, 1) at ``root``; returns the LeRobotDataset.

    Episodes this short end before the expert solves the task, so they are kept unsolved.
    """
    from lerobot_curveflow.data.collect import DEFAULT_LAYOUT, collect

    return collect(
        task=task,
        episodes=episodes,
        root=root,
        layout=DEFAULT_LAYOUT if layout is None else layout,
        max_steps=max_steps,
        num_points=num_points,
        image_size=image_size,
        overwrite=True,
        progress=False,
        keep_unsolved=True,
    )


@pytest.fixture(scope="session")
def make_tiny_dataset():
    """The tiny-dataset helper: ``make_tiny_dataset(root, task=..., episodes=..., max_steps=..., ...)``."""
    return _make_tiny_dataset


# A depth camera 1 m above a table, looking straight down (OpenCV axes: x right, y down, z forward).
RECORDED_CAMERA = {"fx": 60.0, "fy": 60.0, "cx": 31.5, "cy": 23.5, "xyz": [0.0, 0.0, 1.0], "quaternion_xyzw": [1.0, 0.0, 0.0, 0.0]}  # fmt: skip
RECORDED_SHAPE = (48, 64)


def recorded_depth_mm(t: int, *, height: int = 48, width: int = 64) -> np.ndarray:
    """(H, W, 1) uint16 millimetres: the table at 1000 mm, a 10 x 10-pixel block 100 mm tall whose column
    moves with the frame index t, and a band of holes (0, as a RealSense marks them) in rows 0-3."""
    depth = np.full((height, width, 1), 1000, dtype=np.uint16)
    col = 10 + 2 * (t % 20)
    depth[20:30, col : col + 10] = 900
    depth[:4] = 0
    return depth


def _make_recorded_dataset(
    root, *, episodes: int = 2, frames: int = 12, intrinsics_feature: bool = False, use_video: bool = True
):
    """A dataset written only with LeRobot's own functions, as ``lerobot-record`` writes one from an SO-101
    with a RealSense (``use_depth=true``): joint state and joint actions, ``observation.images.front_depth``
    uint16 millimetres through LeRobot's default depth encoder (12-bit log video), no file of this package.
    ``intrinsics_feature``: also the per-frame ``observation.intrinsics.front`` (3, 3) of LeRobot's DP3 work."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.feature_utils import hw_to_dataset_features

    joints = {f"{n}.pos": float for n in ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")}  # fmt: skip
    features = {
        **hw_to_dataset_features(
            {**joints, "front_depth": (*RECORDED_SHAPE, 1)}, "observation", use_video=use_video
        ),
        **hw_to_dataset_features(joints, "action", use_video=use_video),
    }
    K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]], dtype=np.float32)
    if intrinsics_feature:
        features["observation.intrinsics.front"] = {"dtype": "float32", "shape": (3, 3), "names": None}
    ds = LeRobotDataset.create(
        repo_id="local/recorded", fps=20, features=features, root=root, robot_type="so101_follower"
    )
    rng = np.random.default_rng(0)
    for ep in range(episodes):
        q = rng.uniform(-1, 1, 6).astype(np.float32)
        for t in range(frames):
            step = np.full(6, 0.02 * (1 + ep), dtype=np.float32) * np.sin(t / 3.0 + np.arange(6))
            frame = {
                "observation.state": q.copy(),
                "action": (q + step).astype(np.float32),
                "observation.images.front_depth": recorded_depth_mm(t + 3 * ep),
                "task": "pick the block",
            }
            if intrinsics_feature:
                frame["observation.intrinsics.front"] = K
            ds.add_frame(frame)
            q = (q + step).astype(np.float32)
        ds.save_episode()
    ds.finalize()
    return ds


@pytest.fixture(scope="session")
def make_recorded_dataset():
    """``make_recorded_dataset(root, episodes=..., frames=..., intrinsics_feature=...)``: a dataset made with
    LeRobot's own functions only (see ``_make_recorded_dataset``)."""
    return _make_recorded_dataset


@pytest.fixture(scope="session")
def recorded_camera():
    """The camera of ``make_recorded_dataset`` as a ``curveflow-camera`` calibration."""
    return dict(RECORDED_CAMERA)


@pytest.fixture(scope="session")
def recorded_depth():
    """``recorded_depth(t)``: the live uint16 frame (H, W, 1) of ``make_recorded_dataset`` at frame t."""
    return recorded_depth_mm
