"""Dataset round trip: collect 2 short episodes, load with LeRobotDataset + windows, depth -> points."""

import json

import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_curveflow.data.collect import make_tiny_dataset
from lerobot_curveflow.envs.fetch import FetchPointCloudEnv
from lerobot_curveflow.pointcloud.processor import depth_to_points_step_from_dataset_meta

FPS = 25
DEPTH = "observation.images.external_camera_0_depth"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny") / "push"
    make_tiny_dataset(root, task="push", episodes=2, max_steps=10)
    return root


def _windowed(root, key):
    deltas = {
        key: [-1 / FPS, 0.0],
        "observation.state": [-1 / FPS, 0.0],
        "action": [i / FPS for i in range(16)],
    }
    return LeRobotDataset("local/curveflow_fetch_push", root=root, delta_timestamps=deltas)


def test_round_trip_shapes_and_windows(tiny):
    ds = _windowed(tiny, DEPTH)
    assert ds.meta.total_episodes == 2 and ds.meta.total_frames == 20 and ds.fps == FPS
    assert ds.meta.features[DEPTH]["info"]["is_depth_map"] is True
    first, later = ds[0], ds[5]
    assert first[DEPTH].shape == (2, 1, 128, 128) and first["observation.state"].shape == (2, 8)
    assert first["action"].shape == (16, 4)
    assert first["observation.state_is_pad"].tolist() == [True, False]
    assert later["observation.state_is_pad"].tolist() == [False, False]
    assert later["action_is_pad"].tolist() == [False] * 5 + [True] * 11  # episode ends at frame 9
    torch.testing.assert_close(later["observation.state"][0], ds[4]["observation.state"][1])
    assert first["task"] == "Push the block to the goal."


def test_stored_depth_gives_the_env_cloud(tiny):
    ds = _windowed(tiny, DEPTH)
    step = depth_to_points_step_from_dataset_meta(ds.meta)
    assert step is not None and step.num_points == 512
    item = ds[3]
    out = step.observation({DEPTH: item[DEPTH][None], "observation.state": item["observation.state"][None]})
    pts = out["observation.points"]
    assert pts.shape == (1, 2, 512, 3) and DEPTH not in out
    env = FetchPointCloudEnv(task="push", num_points=512)
    try:
        meta = json.loads((tiny / "meta/curveflow_pointcloud.json").read_text())
        assert meta["seeds"] == [0, 1] and meta["layout"] == "depth"
        # The env's own cloud at frame 3 of episode 0: replay the stored actions on seed 0.
        env.reset(seed=0)
        for t in range(3):
            obs = env.step(ds.hf_dataset[t]["action"].numpy())[0]
        ref = torch.from_numpy(obs["points"])
        d = torch.cdist(pts[0, 1], ref)
        assert d.min(1).values.max() < 1e-3 and d.min(0).values.max() < 1e-3
    finally:
        env.close()


def test_points_layout_round_trip(tmp_path):
    root = tmp_path / "pts"
    make_tiny_dataset(root, task="reach", episodes=1, max_steps=4, layout="points", num_points=128)
    ds = LeRobotDataset(
        "local/curveflow_fetch_reach", root=root, delta_timestamps={"observation.points": [-1 / FPS, 0.0]}
    )
    assert ds[1]["observation.points"].shape == (2, 128, 3)
    step = depth_to_points_step_from_dataset_meta(ds.meta)
    pts = torch.randn(1, 2, 128, 3)
    assert step.observation({"observation.points": pts})["observation.points"] is pts


def test_existing_root_is_not_overwritten_silently(tiny):
    from lerobot_curveflow.data.collect import collect

    with pytest.raises(FileExistsError):
        collect(task="push", episodes=1, root=tiny, max_steps=2, progress=False)
    assert (tiny / "meta/info.json").is_file()
