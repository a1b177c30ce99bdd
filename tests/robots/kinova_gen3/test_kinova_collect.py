"""The twin collector writes a LeRobotDataset whose frames match the robot's features and the depth step."""

import json

import numpy as np
import torch

from lerobot_curveflow.robots.kinova_gen3 import ACTION_KEYS, STATE_KEYS, KinovaGen3Config
from lerobot_curveflow.robots.kinova_gen3.collect import collect


def test_collect_one_episode_and_read_back(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_curveflow.pointcloud.processor import depth_to_points_step_from_dataset_meta

    root = tmp_path / "ds"
    config = KinovaGen3Config(twin_realtime=False, calibration_dir=tmp_path / "calib")
    collect(episodes=1, root=root, seed=5, progress=False, config=config, num_points=256)
    ds = LeRobotDataset("local/kinova_gen3_sort", root=root)
    assert ds.meta.total_episodes == 1 and ds.meta.robot_type == "kinova_gen3"
    assert ds.meta.features["observation.state"]["names"] == list(STATE_KEYS)
    assert ds.meta.features["action"]["names"] == list(ACTION_KEYS)
    item = ds[len(ds) - 1]
    assert item["observation.state"].shape == (17,) and item["action"].shape == (10,)
    depth = item["observation.images.front_depth"]
    assert depth.shape == (1, config.camera.height, config.camera.width)
    assert 500 < float(depth[depth > 0].median()) < 3000  # millimetres
    meta = json.loads((root / "meta" / "curveflow_pointcloud.json").read_text())
    assert meta["action_layout"] == ["position:3", "rotation6d:6", "scalar:1"]
    assert meta["seeds"] == [5]
    # Last frame: the part lies in the bin; the rebuilt step turns the stored depth into points there.
    step = depth_to_points_step_from_dataset_meta(ds.meta)
    pts = step.points_from_depth({"observation.images.front_depth": depth[None]})[0]
    assert pts.shape == (256, 3) and torch.isfinite(pts).all()
    assert float(pts[:, 2].min()) > 0.004  # the table plane was removed
    # The state's ee position equals the pose the action of the previous frame aimed at (tracking).
    prev = ds[len(ds) - 2]
    np.testing.assert_allclose(item["observation.state"][:3], prev["action"][:3], atol=0.01)
