"""The collector on Meta-World: DP3's filter, the dataset's layout and meta (camera, layouts, env)."""

import json

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_curveflow.data.collect import DP3_MIN_SUCCESS_STEPS, collect, keep_demo, main
from lerobot_curveflow.envs import metaworld_schema
from lerobot_curveflow.pointcloud.processor import depth_to_points_step_from_dataset_meta


def test_keep_rules():
    # Fetch: the state after the last recorded action must be solved.
    assert keep_demo(success_last=True, success_steps=1, min_success_steps=0)
    assert not keep_demo(success_last=False, success_steps=9, min_success_steps=0)
    # Meta-World: DP3 keeps a demonstration with >= 5 solved steps, wherever they are.
    assert DP3_MIN_SUCCESS_STEPS == 5
    assert keep_demo(success_last=False, success_steps=5, min_success_steps=5)
    assert not keep_demo(success_last=True, success_steps=4, min_success_steps=5)


def test_reach_demos_and_meta(tmp_path):
    root = tmp_path / "reach"
    collect(
        suite="metaworld", task="reach", episodes=2, root=root, num_points=64, max_steps=200, progress=False
    )
    meta = json.loads((root / "meta" / "curveflow_pointcloud.json").read_text())
    assert meta["suite"] == "metaworld" and meta["task"] == "reach" and meta["seeds"] == [0, 1]
    assert meta["env"]["camera"] == "corner2" and meta["env"]["camera_pos"] == pytest.approx(
        [0.6, 0.295, 0.8]
    )
    assert meta["env"]["max_episode_steps"] == 200 and meta["min_success_steps"] == 5
    assert meta["state_layout"] == list(metaworld_schema.STATE_LAYOUT)
    ds = LeRobotDataset("local/x", root=root)
    assert ds.meta.robot_type == "sawyer" and ds.meta.total_episodes == 2
    assert ds.features["observation.state"]["names"] == list(metaworld_schema.STATE_NAMES)
    assert ds.features["observation.environment_state"]["shape"] == (metaworld_schema.ENV_STATE_DIM,)
    # Each episode ends 10 frames after its first solved frame (the filter's >= 5 solved steps are the test
    # below), well before the 200-step cap.
    lengths = [int(e["length"]) for e in ds.meta.episodes]
    assert all(20 < n < 200 for n in lengths)
    # The stored depth gives clouds through the dataset's own step; actions are the clipped expert's.
    step = depth_to_points_step_from_dataset_meta(root)
    item = ds[3]
    pts = step.points_from_depth({k: item[k] for k in step.camera_keys})
    assert pts.shape == (64, 3) and float(pts[:, 2].min()) > 0.004
    actions = np.stack([ds[i]["action"].numpy() for i in range(lengths[0])])
    assert np.all(np.abs(actions) <= 1.0) and np.abs(actions[:, :3]).max() > 0.5


def test_the_filter_drops_demos_with_too_few_solved_steps(tmp_path):
    # Ended at the first solved frame, a demonstration has 1 solved step: DP3's filter drops every one.
    with pytest.raises(RuntimeError, match="expert failed on 1 seeds"):
        collect(
            suite="metaworld",
            task="reach",
            episodes=1,
            root=tmp_path / "r",
            num_points=32,
            max_steps=200,
            end_after_success=0,
            max_failures=0,
            progress=False,
        )


def test_cli_refuses_fetch_variants_and_unknown_tasks(tmp_path):
    with pytest.raises(ValueError, match="Fetch variants"):
        main(["--suite", "metaworld", "--task", "reach", "--root", str(tmp_path / "a"), "--sector", "train"])
    with pytest.raises(ValueError, match="Unknown Meta-World task"):
        main(["--suite", "metaworld", "--task", "fly", "--root", str(tmp_path / "b")])
    with pytest.raises(SystemExit):
        main(["--task", "pick-place", "--root", str(tmp_path / "c")])  # a Meta-World name for Fetch


def test_the_collector_prints_its_own_bar_only(tmp_path, capfd):
    """No per-episode libav line ("[mp4 @ ...] Starting second pass") and no per-episode `datasets` bar."""
    collect(suite="metaworld", task="reach", episodes=2, root=tmp_path / "q", num_points=32, progress=True)
    err = capfd.readouterr().err
    assert "collect reach" in err
    assert "Starting second pass" not in err and "Map:" not in err


def test_the_adroit_notice_is_dropped(monkeypatch):
    from importlib.metadata import version

    from farama_notifications import notifications

    from lerobot_curveflow.envs.fetch import _drop_adroit_notice

    have = version("gymnasium-robotics")
    monkeypatch.setitem(notifications, "gymnasium_robotics", {have: "Adroit notice", "0.0.1": "other"})
    _drop_adroit_notice()
    assert notifications["gymnasium_robotics"] == {"0.0.1": "other"}
