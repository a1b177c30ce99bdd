"""The Kinova writes its camera and layouts on connect(); a dataset recorded the way lerobot-record records
one from this robot gets them with one curveflow-camera command and then needs no flag."""

import json

import numpy as np
import pytest
import torch

from lerobot_curveflow.data.layouts import dataset_layouts
from lerobot_curveflow.pointcloud.calibration import main as curveflow_camera
from lerobot_curveflow.pointcloud.calibration import points_step_config_from_info
from lerobot_curveflow.pointcloud.depth import CameraSpec, backproject
from lerobot_curveflow.robots.kinova_gen3.schema import ACTION_KEYS, ACTION_LAYOUT, STATE_KEYS, STATE_LAYOUT


def _record(robot, root, *, frames: int = 4):
    """A dataset written like lerobot-record writes one: features from the robot's own feature dicts through
    LeRobot's hw_to_dataset_features, LeRobot's default depth video, no file of this package."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.feature_utils import build_dataset_frame, hw_to_dataset_features

    features = {
        **hw_to_dataset_features(robot.action_features, "action"),
        **hw_to_dataset_features(robot.observation_features, "observation"),
    }
    ds = LeRobotDataset.create(
        repo_id="local/kinova_recorded",
        fps=robot.config.fps,
        features=features,
        root=root,
        robot_type=robot.name,
    )
    first = None
    for _ in range(frames):
        obs = robot.get_observation()
        first = obs if first is None else first
        action = {k: obs[k] for k in ACTION_KEYS}
        ds.add_frame(
            {
                **build_dataset_frame(ds.features, obs, prefix="observation"),
                **build_dataset_frame(ds.features, action, prefix="action"),
                "task": "put the red part in the blue bin",
            }
        )
    ds.save_episode()
    ds.finalize()
    return first


def test_connect_writes_the_camera_file(robot):
    path = robot.camera_file
    assert path.parent == robot.calibration_dir and path.is_file()
    content = json.loads(path.read_text())
    assert content == json.loads(json.dumps(robot.dataset_calibration()))
    spec = robot.depth_to_points_camera_spec()
    ((key, calib),) = content["cameras"].items()
    assert key == spec["key"] == "observation.images.front_depth"
    assert [calib[n] for n in ("fx", "fy", "cx", "cy")] == [spec[n] for n in ("fx", "fy", "cx", "cy")]
    np.testing.assert_allclose(calib["extrinsic"], spec["extrinsic"], atol=1e-12)
    assert calib["depth_unit"] == "mm"  # camera.depth_scale 0.001: uint16 millimetres, as LeRobot stores them
    assert content["layouts"] == {"observation.state": list(STATE_LAYOUT), "action": list(ACTION_LAYOUT)}


def test_recorded_dataset_gets_the_robots_camera_and_layouts(robot, tmp_path):
    root = tmp_path / "recorded"
    obs = _record(robot, root)
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["features"]["observation.state"]["names"] == list(STATE_KEYS)
    assert points_step_config_from_info(root) is None  # nothing yet: lerobot-record wrote no camera
    assert dataset_layouts(root) == {"state_layout": None, "action_layout": None}

    curveflow_camera(["--root", str(root), "--calibration", str(robot.camera_file)])

    assert dataset_layouts(root) == {"state_layout": list(STATE_LAYOUT), "action_layout": list(ACTION_LAYOUT)}
    step = points_step_config_from_info(root)
    (cam,) = step["cameras"]
    live = robot.depth_to_points_camera_spec()
    for n in ("key", "height", "width", "fx", "fy", "cx", "cy"):
        assert cam[n] == live[n], n
    np.testing.assert_allclose(cam["extrinsic"], live["extrinsic"], atol=1e-12)
    # The robot's own live frame back-projects to the same points through the dataset's camera.
    depth = torch.from_numpy(obs["front_depth"][..., 0].astype(np.int32))[None]
    a, va = backproject(depth=depth, camera=CameraSpec(**{**live, "min_depth": cam["min_depth"]}))
    b, vb = backproject(depth=depth, camera=CameraSpec.from_dict(cam))
    assert torch.equal(va, vb) and va.sum() > 100
    torch.testing.assert_close(a[va], b[vb], atol=1e-6, rtol=0)


def test_training_without_the_camera_names_the_robots_own_file(make_twin_robot, tmp_path, monkeypatch):
    """A dataset recorded on this robot with no camera stored yet: lerobot-train's first error (the layouts,
    with the README's command) and the camera error both give the curveflow-camera command with the file
    the robot wrote in LeRobot's default calibration folder."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.robots import robot as lerobot_robot
    from lerobot.utils import constants

    from lerobot_curveflow.configuration_curveflow import CurveFlowConfig
    from lerobot_curveflow.pointcloud.calibration import robot_camera_hint

    calibration = tmp_path / "calibration"  # LeRobot's default folder, as the Robot base class computes it
    monkeypatch.setattr(constants, "HF_LEROBOT_CALIBRATION", calibration)
    monkeypatch.setattr(lerobot_robot, "HF_LEROBOT_CALIBRATION", calibration)
    robot = make_twin_robot(calibration_dir=None, id="arm")
    assert robot.camera_file == calibration / "robots" / "kinova_gen3" / "arm.curveflow_camera.json"
    root = tmp_path / "recorded"
    _record(robot, root)
    command = f"`curveflow-camera --root {root} --calibration {robot.camera_file}`"
    assert command in robot_camera_hint(root)
    meta = LeRobotDatasetMetadata("local/kinova_recorded", root=root)
    # The README's lerobot-train command gives no layout: the first error is the layouts', with the hint.
    with pytest.raises(ValueError, match="CurveFlow needs `state_layout`") as err:
        make_policy(CurveFlowConfig(device="cpu"), ds_meta=meta)
    assert command in str(err.value)
    assert "--policy.joint_space=true. It was recorded on the kinova_gen3" in str(err.value)
    # With the layouts given, the camera error carries it.
    cfg = CurveFlowConfig(device="cpu", state_layout=list(STATE_LAYOUT), action_layout=list(ACTION_LAYOUT))
    with pytest.raises(ValueError, match="no camera parameters were found") as err:
        make_policy(cfg, ds_meta=meta)
        make_pre_post_processors(cfg, dataset_stats=meta.stats)
    assert command in str(err.value)
    # No file in that folder (training on another machine): the folder is named instead.
    robot.camera_file.unlink()
    assert "none in" in robot_camera_hint(root) and "<robot id>.curveflow_camera.json" in robot_camera_hint(
        root
    )
    # Datasets of other robots, and unreadable infos, get no hint.
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info_path.write_text(json.dumps({**info, "robot_type": "so101_follower"}))
    assert robot_camera_hint(root) == ""
    info_path.write_text("[1, 2]")
    assert robot_camera_hint(root) == "" and robot_camera_hint(object()) == ""


def test_layouts_that_do_not_fit_the_dataset_are_refused(robot, tmp_path):
    root = tmp_path / "recorded"
    # Four frames, not two: LeRobot 0.6.1's depth video (x265, b-frames) fails to mux a 1-2 frame episode
    # for some frame contents ("pts/dts pair unsupported"), which made this test fail at random.
    _record(robot, root, frames=4)
    bad = json.loads(robot.camera_file.read_text())
    bad["layouts"]["action"] = ["position:3", "scalar:1"]
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(bad))
    with pytest.raises(SystemExit, match="action layout.*adds up to 4 != 10"):
        curveflow_camera(["--root", str(root), "--calibration", str(path)])
    assert points_step_config_from_info(root) is None  # a refused file changes nothing


def test_a_camera_file_that_cannot_be_written_does_not_stop_connect(make_twin_robot, tmp_path, caplog):
    calib = tmp_path / "calib"
    (calib / "kinova_gen3.curveflow_camera.json").mkdir(parents=True)  # a folder where the file would go
    with caplog.at_level("WARNING"):
        robot = make_twin_robot(calibration_dir=calib)
    assert robot.is_connected and "could not write the camera file" in caplog.text
    quiet = make_twin_robot(calibration_dir=tmp_path / "quiet", write_camera_file=False)
    assert quiet.is_connected and not quiet.camera_file.exists()


def test_a_recorded_dataset_can_drop_the_arms_points(robot, tmp_path, capsys):
    """``curveflow-camera --self-filter kinova_gen3``: the recorded dataset's step drops the arm's points by
    each frame's joints, as the collector's does; a robot it does not know is refused and changes nothing."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_curveflow.pointcloud.processor import (
        DepthToPointsStep,
        depth_to_points_step_from_dataset_meta,
    )

    root = tmp_path / "recorded"
    _record(robot, root, frames=2)
    with pytest.raises(SystemExit, match="unknown robot 'so100'"):
        curveflow_camera(
            ["--root", str(root), "--calibration", str(robot.camera_file), "--self-filter", "so100"]
        )
    assert points_step_config_from_info(root) is None
    curveflow_camera(
        ["--root", str(root), "--calibration", str(robot.camera_file), "--self-filter", "kinova_gen3",
         "--self-filter-margin", "0.02", "--num-points", "128"]
    )  # fmt: skip
    assert "the robot's own points dropped: kinova_gen3, margin 0.02 m" in capsys.readouterr().out
    curveflow_camera(["--root", str(root), "--self-filter", "kinova_gen3"])  # again: the stored margin stays
    assert "margin 0.02 m" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="goes with --self-filter ROBOT"):
        curveflow_camera(["--root", str(root), "--self-filter-margin", "0.03"])
    with pytest.raises(
        SystemExit, match="not this robot's state"
    ):  # the joint-space arm's state is not this one
        curveflow_camera(["--root", str(root), "--self-filter", "kinova_gen3_joint_space"])
    robot_file = json.loads(robot.camera_file.read_text())
    for calib in robot_file["cameras"].values():  # the same mistake through a calibration file
        calib["self_filter"] = {"robot": "kinova_gen3_joint_space"}
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps(robot_file))
    with pytest.raises(SystemExit, match="not this robot's state"):
        curveflow_camera(["--root", str(root), "--calibration", str(wrong)])
    step = depth_to_points_step_from_dataset_meta(root)
    assert step.self_filter == {"robot": "kinova_gen3", "margin": 0.02}
    item = LeRobotDataset("local/kinova_recorded", root=root)[0]
    key = step.camera_keys[0]
    depth, state = item[key][None], item["observation.state"][None]
    plain = DepthToPointsStep(**{k: v for k, v in step.get_config().items() if k != "self_filter"})
    kept = step.points_from_depth({key: depth}, state=state)
    full = plain.points_from_depth({key: depth})
    # the arm is the tallest thing in the box: without it the cloud ends lower
    assert float(kept[0, :, 2].max()) < float(full[0, :, 2].max()) - 0.1
