"""The episode viewer: clouds from each layout, PNG and Rerun output, bad input."""

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_curveflow.data.view import (
    FETCH_ACTION_SCALE,
    EpisodeClouds,
    load_episode,
    main,
    pick_frames,
    render_png,
    write_rerun,
)
from lerobot_curveflow.pointcloud.processor import depth_to_points_step_from_dataset_meta

DEPTH = "observation.images.external_camera_0_depth"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def video_ds(tmp_path_factory, make_tiny_dataset):
    root = tmp_path_factory.mktemp("view") / "push"
    make_tiny_dataset(root, task="push", episodes=2, max_steps=6, num_points=256)
    return root


def test_load_episode_from_depth_video(video_ds):
    ep = load_episode(root=video_ds, episode=1)
    ds = LeRobotDataset("local/x", root=video_ds, episodes=[1])
    assert ep.points.shape == (6, 256, 3) and ep.state.shape == (6, 8) and ep.action.shape == (6, 4)
    assert ep.episode == 1 and ep.fps == 25 and "Push" in ep.task
    np.testing.assert_array_equal(
        ep.state, torch.stack([ds[i]["observation.state"] for i in range(6)]).numpy()
    )
    np.testing.assert_array_equal(ep.gripper, ep.state[:, :3])
    np.testing.assert_array_equal(ep.goal, ep.state[:, 3:6])
    np.testing.assert_allclose(ep.arrows(), FETCH_ACTION_SCALE * ep.action[:, :3])
    # The clouds are the policy's own conversion of the stored depth.
    step = depth_to_points_step_from_dataset_meta(video_ds)
    want = step.points_from_depth({DEPTH: torch.stack([ds[i][DEPTH] for i in range(6)])})
    np.testing.assert_array_equal(ep.points, want.numpy())
    assert ep.action_names == ["dx", "dy", "dz", "gripper"]


def test_num_points_override(video_ds):
    assert load_episode(root=video_ds, episode=0, num_points=64).points.shape == (6, 64, 3)


def test_png_is_written(video_ds, tmp_path):
    ep = load_episode(root=video_ds, episode=0)
    out = render_png(ep, out=tmp_path / "sub" / "ep0.png", frames=[0, 5])
    data = out.read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 10_000
    import matplotlib.image

    img = matplotlib.image.imread(out)
    assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 600
    assert img[..., :3].std() > 0.05  # not a blank canvas


def test_cli_writes_png_and_rerun(video_ds, tmp_path, capsys):
    png, rrd = tmp_path / "ep.png", tmp_path / "ep.rrd"
    main(["--root", str(video_ds), "--episode", "1", "--out", str(png), "--rerun", str(rrd)])
    assert png.read_bytes()[:8] == PNG_MAGIC
    assert rrd.stat().st_size > 10_000 and rrd.read_bytes()[:4] == b"RRF2"
    assert str(png) in capsys.readouterr().out


@pytest.mark.parametrize("episode", [2, -1, 99])
def test_bad_episode_index_is_a_clear_error(video_ds, episode):
    with pytest.raises(IndexError, match=rf"episode {episode} is out of range.*episodes 0\.\.1"):
        load_episode(root=video_ds, episode=episode)


def test_bad_frames_and_missing_dataset(video_ds, tmp_path):
    ep = load_episode(root=video_ds, episode=0)
    with pytest.raises(IndexError, match="frames .*6.* out of range"):
        render_png(ep, out=tmp_path / "x.png", frames=[0, 6])
    with pytest.raises(FileNotFoundError, match="not a LeRobotDataset"):
        load_episode(root=tmp_path / "nothing", episode=0)
    assert not (tmp_path / "x.png").exists()


def test_dataset_without_clouds_is_rejected(tmp_path, make_tiny_dataset):
    root = tmp_path / "state"
    make_tiny_dataset(root, task="reach", episodes=1, max_steps=2, layout="state_only")
    (root / "meta" / "curveflow_pointcloud.json").unlink()
    with pytest.raises(ValueError, match="no point cloud"):
        load_episode(root=root, episode=0)


def test_points_layout_and_position_actions(tmp_path, make_tiny_dataset):
    root = tmp_path / "pts"
    make_tiny_dataset(root, task="reach", episodes=1, max_steps=3, layout="points", num_points=64)
    ep = load_episode(root=root, episode=0)
    assert ep.points.shape == (3, 64, 3) and ep.source == "observation.points"
    # A position:3 action (a target, as Kinova's) is drawn from the gripper to the target.
    rng = np.random.default_rng(0)
    target = EpisodeClouds(
        episode=0,
        points=ep.points,
        state=rng.normal(size=(3, 8)).astype(np.float32),
        action=rng.normal(size=(3, 10)).astype(np.float32),
        fps=10.0,
        source="synthetic",
        state_layout=["position:3", "rotation6d:6"],
        action_layout=["position:3", "rotation6d:6", "scalar:1"],
    )
    np.testing.assert_allclose(target.arrows() + target.gripper, target.action[:, :3], rtol=0, atol=1e-6)
    assert target.goal is None
    render_png(target, out=tmp_path / "t.png")  # no goal, 10 unnamed action components
    write_rerun(target, out=tmp_path / "t.rrd")
    assert (tmp_path / "t.rrd").stat().st_size > 0


def test_pick_frames_spreads_and_includes_the_ends():
    for T in (1, 2, 5, 50):
        for count in (1, 3, 4, 10):
            f = pick_frames(num_frames=T, count=count)
            assert f == sorted(set(f)) and f[-1] <= T - 1 and len(f) <= min(count, T)
            if count > 1 and T > 1:
                assert f[0] == 0 and f[-1] == T - 1
    with pytest.raises(ValueError):
        pick_frames(num_frames=0)
