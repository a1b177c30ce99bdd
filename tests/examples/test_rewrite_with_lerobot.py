"""examples/rewrite_with_lerobot.py: a collector's dataset re-written by LeRobot's own writer, its camera given
by curveflow-camera, gives the same clouds (to the log video's quantisation) and the same state and actions."""

import importlib.util
import json
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[2] / "examples" / "rewrite_with_lerobot.py"
KEY = "observation.images.external_camera_0_depth"


def _script():
    spec = importlib.util.spec_from_file_location("rewrite_with_lerobot", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_rewritten_dataset_gives_the_same_clouds(tmp_path, make_tiny_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_curveflow.pointcloud.processor import (
        DATASET_POINTCLOUD_META,
        depth_to_points_step_from_dataset_meta,
    )

    src = tmp_path / "own"
    make_tiny_dataset(src, task="push", episodes=2, max_steps=8, num_points=64, image_size=64)
    dst = _script().rewrite(src=src, dst=tmp_path / "lerobot" / "push")
    assert not (dst / DATASET_POINTCLOUD_META).exists()  # nothing of this package but the camera in info.json
    info = json.loads((dst / "meta" / "info.json").read_text())
    assert info["features"][KEY]["info"]["video.use_log"] is True  # LeRobot's default depth encoder
    a, b = LeRobotDataset("local/own", root=src), LeRobotDataset("local/push", root=dst)
    assert len(a) == len(b) and a.meta.total_episodes == b.meta.total_episodes == 2
    step_a = depth_to_points_step_from_dataset_meta(src)
    step_b = depth_to_points_step_from_dataset_meta(dst, num_points=step_a.num_points)
    assert step_b.crop_min == step_a.crop_min and step_b.plane_z == step_a.plane_z
    for i in (0, len(a) // 2, len(a) - 1):
        x, y = a[i], b[i]
        assert torch.equal(x["observation.state"], y["observation.state"]) and torch.equal(
            x["action"], y["action"]
        )
        # Every cropped point of the rewritten frame is within the log codes' rounding (< 2 mm at 1 m) of
        # one of the original frame's points, and the clouds have about the same size.
        pa, pb = _cropped(step_a, x[KEY]), _cropped(step_b, y[KEY])
        assert len(pa) > 100 and abs(len(pb) - len(pa)) <= 0.02 * len(pa)
        assert torch.cdist(pb, pa).min(dim=1).values.max() < 3e-3


def _cropped(step, depth):
    """Every point (M, 3) the step keeps from depth (1, H, W), before sampling."""
    from lerobot_curveflow.pointcloud.depth import backproject_valid

    pts, _ = backproject_valid(
        depth=depth, camera=step._specs[0], box_min=step.crop_min, box_max=step.crop_max, plane_z=step.plane_z
    )
    return pts


def test_joint_space_rewrite_of_a_kinova_dataset(tmp_path, make_tiny_dataset):
    """``--joint-space``: joint state and joint-target actions (what the env's joint control plays back), the
    depth and camera as in the plain rewrite, no layouts: ``--policy.joint_space=true`` gives them."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_curveflow.pointcloud.processor import (
        DATASET_POINTCLOUD_META,
        depth_to_points_step_from_dataset_meta,
    )
    from lerobot_curveflow.robots.kinova_gen3 import KinovaGen3Config
    from lerobot_curveflow.robots.kinova_gen3.collect import collect
    from lerobot_curveflow.robots.kinova_gen3.joint_space import JointSpaceFrames
    from lerobot_curveflow.robots.kinova_gen3.schema import JOINT_ACTION_KEYS, JOINT_STATE_KEYS

    src = tmp_path / "kinova_sort"
    config = KinovaGen3Config(twin_realtime=False, calibration_dir=tmp_path / "calib")
    collect(episodes=1, root=src, seed=5, progress=False, config=config, num_points=128)
    script = _script()
    dst = script.rewrite(src=src, dst=tmp_path / "lerobot" / "kinova_sort_joint", joint_space=True)
    assert not (dst / DATASET_POINTCLOUD_META).exists()
    a, b = LeRobotDataset("local/kinova_sort", root=src), LeRobotDataset("local/joint", root=dst)
    assert len(a) == len(b)
    assert b.meta.features["observation.state"]["names"] == list(JOINT_STATE_KEYS)
    assert b.meta.features["action"]["names"] == list(JOINT_ACTION_KEYS)
    assert depth_to_points_step_from_dataset_meta(dst) is not None  # the camera, given by curveflow-camera
    frames = JointSpaceFrames()
    for i in (0, len(a) // 2, len(a) - 1):
        state, action = frames(a[i]["observation.state"].numpy(), a[i]["action"].numpy())
        assert torch.equal(b[i]["observation.state"], torch.from_numpy(state))
        assert torch.equal(b[i]["action"], torch.from_numpy(action))
    fetch = tmp_path / "fetch"
    make_tiny_dataset(fetch, task="push", episodes=1, max_steps=4, num_points=64, image_size=64)
    with pytest.raises(SystemExit, match="Kinova"):
        script.rewrite(src=fetch, dst=tmp_path / "x", joint_space=True)


def test_a_self_filtered_kinova_dataset_keeps_its_filter_in_both_rewrites(tmp_path):
    """The rewrite carries the self filter; in joint space it reads the same joints at their new indices, so
    both copies give the source's arm-free clouds."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_curveflow.pointcloud.processor import depth_to_points_step_from_dataset_meta
    from lerobot_curveflow.robots.kinova_gen3 import KinovaGen3Config
    from lerobot_curveflow.robots.kinova_gen3.collect import collect

    src = tmp_path / "kinova_sort"
    config = KinovaGen3Config(twin_realtime=False, calibration_dir=tmp_path / "calib")
    collect(
        episodes=1, root=src, seed=5, progress=False, config=config, num_points=128, self_filter_margin=0.01
    )
    script = _script()
    source = LeRobotDataset("local/kinova_sort", root=src)
    want_step = depth_to_points_step_from_dataset_meta(src)
    (key,) = want_step.camera_keys
    for joint_space, robot in ((False, "kinova_gen3"), (True, "kinova_gen3_joint_space")):
        dst = script.rewrite(
            src=src, dst=tmp_path / "lerobot" / f"copy_{joint_space}", joint_space=joint_space
        )
        step = depth_to_points_step_from_dataset_meta(dst)
        assert step.self_filter == {"robot": robot, "margin": 0.01}
        copy = LeRobotDataset("local/copy", root=dst)
        for i in (0, len(source) - 1):
            a, b = source[i], copy[i]
            # the copy's filter places the arm by the same joint angles as the source's
            want, _ = want_step._self_filter.joints(a["observation.state"][None], lead=(1,))
            got, _ = step._self_filter.joints(b["observation.state"][None], lead=(1,))
            torch.testing.assert_close(got, want, atol=1e-6, rtol=0)
            kept = step.points_from_depth({key: b[key][None]}, state=b["observation.state"][None])[0]
            full = type(step)(**{k: v for k, v in step.get_config().items() if k != "self_filter"})
            assert (
                float(kept[:, 2].max())
                < float(full.points_from_depth({key: b[key][None]})[0, :, 2].max()) - 0.1
            )
