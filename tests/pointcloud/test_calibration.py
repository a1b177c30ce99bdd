"""Camera parameters of datasets recorded with LeRobot's own tools (pointcloud/calibration.py), LeRobot's depth
encoding read right (its clamps are holes), the depth-unit guard, and strided back-projection."""

import json

import numpy as np
import pytest
import torch

from lerobot_curveflow.pointcloud.calibration import (
    INFO_KEY,
    clamp_depth_range,
    dataset_calibrations,
    main,
    normalize_calibration,
    quaternion_xyzw_to_matrix,
    write_dataset_camera,
)
from lerobot_curveflow.pointcloud.depth import CameraSpec, DepthUnitError, backproject, backproject_valid
from lerobot_curveflow.pointcloud.processor import DepthToPointsStep, depth_to_points_step_from_dataset_meta

KEY = "observation.images.front_depth"
# Only the block (100 pixels at z = 0.1 m) survives: the table (z = 0) is under plane_z.
WORKSPACE = {"crop_min": [-1.0, -1.0, -0.05], "crop_max": [1.0, 1.0, 0.5], "plane_z": 0.02}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, make_recorded_dataset, recorded_camera):
    root = tmp_path_factory.mktemp("rec") / "recorded"
    make_recorded_dataset(root, episodes=2, frames=6)
    write_dataset_camera(root=root, key=KEY, calibration={**recorded_camera, **WORKSPACE})
    return root


def test_quaternion_matches_known_rotations():
    np.testing.assert_allclose(quaternion_xyzw_to_matrix([0, 0, 0, 1]), np.eye(3), atol=1e-12)
    s = np.sqrt(0.5)
    np.testing.assert_allclose(
        quaternion_xyzw_to_matrix([0, 0, s, s]), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12
    )
    np.testing.assert_allclose(quaternion_xyzw_to_matrix([1, 0, 0, 0]), np.diag([1, -1, -1]), atol=1e-12)
    q = np.random.default_rng(0).normal(size=4)
    R = quaternion_xyzw_to_matrix(q / np.linalg.norm(q))
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="unit quaternion"):
        quaternion_xyzw_to_matrix([0, 0, 0, 2])


def test_calibration_forms_agree_and_bad_ones_name_the_entry():
    K = [[60.0, 0, 31.5], [0, 61.0, 23.5], [0, 0, 1]]
    a = normalize_calibration({"K": K, "xyz": [0.1, 0.2, 1.0], "quaternion_xyzw": [1, 0, 0, 0]})
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = np.diag([1, -1, -1]), [0.1, 0.2, 1.0]
    b = normalize_calibration({"fx": 60, "fy": 61, "cx": 31.5, "cy": 23.5, "extrinsic": T.tolist()})
    assert a == b and a["depth_unit"] == "mm" and a["stride"] == 1
    assert normalize_calibration({"K": K})["extrinsic"] is None
    for bad, words in [
        ({"fx": 60, "fy": 60, "cx": 1}, "cy"),
        ({"K": K, "fx": 60}, "not both"),
        ({"K": K, "xyz": [0, 0, 1]}, "go together"),
        ({"K": K, "extrinsic": T.tolist(), "xyz": [0, 0, 1]}, "not both"),
        ({"K": K, "xyz": [0, 0, 1000], "quaternion_xyzw": [0, 0, 0, 1]}, "metres"),
        ({"K": K, "crop_min": [0, 0, 1], "crop_max": [1, 1, 0]}, "below"),
        ({"K": K, "depth_unit": "cm"}, "depth_unit"),
        ({"K": K, "fov": 60}, "unknown"),
    ]:
        with pytest.raises(ValueError, match=words):
            normalize_calibration(bad, key=KEY)


def test_log_video_clamps_are_holes():
    """LeRobot's default depth video decodes 0 mm as 10 mm and clamps at 10 m: both are outside the range,
    the next codes above and below inside."""
    from lerobot.datasets.depth_utils import dequantize_depth, quantize_depth

    info = {"video.pix_fmt": "gray12le", "video.depth_min": 0.01, "video.depth_max": 10.0, "video.shift": 3.5, "video.use_log": True}  # fmt: skip
    lo, hi = clamp_depth_range(info)
    codes = np.array([[0, 1, 4094, 4095]], dtype=np.uint16)
    metres = np.asarray(dequantize_depth(codes, output_unit="m"), dtype=np.float64).ravel()
    assert metres[0] <= lo < metres[1] and metres[2] < hi <= metres[3]
    hole = np.asarray(dequantize_depth(quantize_depth(np.zeros((1, 1), np.uint16)), output_unit="mm"))
    assert float(hole.ravel()[0]) * 1e-3 < lo  # the decoded hole (10 mm) is not a point
    assert clamp_depth_range({"is_depth_map": True}) == (1e-3, 10.0)  # a depth image is not clamped


def test_dataset_cloud_equals_the_live_cloud(recorded, recorded_depth):
    """The dataset's decoded depth (holes at 10 mm) and the live uint16 frame (holes at 0) give one cloud."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    step = depth_to_points_step_from_dataset_meta(recorded, num_points=64)
    item = LeRobotDataset("local/recorded", root=recorded)[0]
    assert float(item[KEY].min()) == 10.0  # LeRobot's decoder: the holes come back as 10 mm
    live = torch.from_numpy(recorded_depth(0)).permute(2, 0, 1)[None]  # (1, 1, H, W) uint16, as deployed
    spec = step._specs[0]
    from_dataset, _ = backproject_valid(depth=item[KEY], camera=spec)
    from_live, _ = backproject_valid(depth=live[0], camera=spec)
    assert from_dataset.shape == from_live.shape == (48 * 64 - 4 * 64, 3)  # every pixel but the hole band
    torch.testing.assert_close(from_dataset, from_live, atol=2e-3, rtol=0)  # the log codes' rounding
    pts = step.points_from_depth({KEY: item[KEY][None]})
    assert pts.shape == (1, 64, 3)
    torch.testing.assert_close(pts[..., 2], torch.full((1, 64), 0.1), atol=2e-3, rtol=0)  # only the block


def test_camera_survives_lerobots_dataset_tools(recorded, tmp_path):
    from lerobot.datasets.dataset_tools import delete_episodes, merge_datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    src = LeRobotDataset("local/recorded", root=recorded)
    kept = delete_episodes(src, [0], output_dir=tmp_path / "deleted", repo_id="local/deleted")
    merged = merge_datasets([src, kept], output_repo_id="local/merged", output_dir=tmp_path / "merged")
    stored = dataset_calibrations(recorded)[KEY]
    for root in (tmp_path / "deleted", tmp_path / "merged"):
        assert dataset_calibrations(root)[KEY] == stored
        assert depth_to_points_step_from_dataset_meta(root).get_config() == (
            depth_to_points_step_from_dataset_meta(recorded).get_config()
        )
    assert merged.meta.total_episodes == 3 and kept.meta.total_episodes == 1


def test_camera_survives_a_hub_round_trip(recorded, tmp_path, monkeypatch):
    """LeRobot's own ``push_to_hub`` and download with only the network replaced: a folder stands in for the
    Hub repo, and files go in and out through huggingface_hub's own pattern filter, as ``upload_folder`` and
    ``snapshot_download`` apply it. The camera and its back-projection must come back unchanged."""
    import shutil

    import huggingface_hub
    from huggingface_hub.utils import filter_repo_objects
    from lerobot.datasets import dataset_metadata, lerobot_dataset
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    hub = tmp_path / "hub_repo"
    sent, downloads = [], []

    def copy(src, dst, allow, ignore):
        files = sorted(p.relative_to(src).as_posix() for p in src.rglob("*") if p.is_file())
        chosen = list(filter_repo_objects(files, allow_patterns=allow, ignore_patterns=ignore))
        for rel in chosen:
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src / rel, dst / rel)
        return chosen

    class HubApi:
        def __init__(self, *args, **kwargs):
            pass

        def create_repo(self, **kwargs):
            hub.mkdir(exist_ok=True)

        def upload_folder(self, *, folder_path, allow_patterns=None, ignore_patterns=None, **kwargs):
            sent.extend(copy(folder_path, hub, allow_patterns, ignore_patterns))

        def create_branch(self, *args, **kwargs):
            pass

        def delete_tag(self, *args, **kwargs):
            pass

        def create_tag(self, *args, **kwargs):
            pass

    def snapshot_download(repo_id, *, local_dir, allow_patterns=None, ignore_patterns=None, **kwargs):
        downloads.append((allow_patterns, copy(hub, local_dir, allow_patterns, ignore_patterns)))
        return str(local_dir)

    monkeypatch.setattr(lerobot_dataset, "HfApi", HubApi)
    monkeypatch.setattr(huggingface_hub.DatasetCard, "push_to_hub", lambda self, **kwargs: None)
    for module in (lerobot_dataset, dataset_metadata):
        monkeypatch.setattr(module, "snapshot_download", snapshot_download)
        monkeypatch.setattr(module, "get_safe_version", lambda repo_id, version, **kwargs: version)

    LeRobotDataset("local/recorded", root=recorded).push_to_hub()
    assert "meta/info.json" in sent and any(name.startswith("videos/") for name in sent)
    pulled = LeRobotDataset("local/recorded", root=tmp_path / "pulled")  # nothing there: it downloads
    # LeRobot's two downloads: the metadata first, then the rest (data and videos).
    assert downloads[0][0] == "meta/" and "meta/info.json" in downloads[0][1]
    assert len(downloads) == 2 and any(name.startswith("videos/") for name in downloads[1][1])

    assert dataset_calibrations(tmp_path / "pulled")[KEY] == dataset_calibrations(recorded)[KEY]
    step = depth_to_points_step_from_dataset_meta(tmp_path / "pulled")
    assert step.get_config() == depth_to_points_step_from_dataset_meta(recorded).get_config()
    original = LeRobotDataset("local/recorded", root=recorded)
    assert pulled.meta.total_frames == original.meta.total_frames
    torch.testing.assert_close(
        step.points_from_depth({KEY: pulled[3][KEY][None]}),
        step.points_from_depth({KEY: original[3][KEY][None]}),
        atol=0,
        rtol=0,
    )


def test_per_frame_intrinsics_feature(tmp_path, make_recorded_dataset):
    root = tmp_path / "with_k"
    make_recorded_dataset(root, episodes=1, frames=3, intrinsics_feature=True)
    calib = dataset_calibrations(root)[KEY]
    assert (calib["fx"], calib["fy"], calib["cx"], calib["cy"]) == (60.0, 60.0, 31.5, 23.5)
    assert calib["extrinsic"] is None  # the points stay in the camera frame
    step = depth_to_points_step_from_dataset_meta(root, num_points=32)
    assert step.cameras[0]["extrinsic"] == np.eye(4).tolist()


def test_cli_writes_replaces_and_shows(tmp_path, make_recorded_dataset, capsys):
    root = tmp_path / "cli"
    make_recorded_dataset(root, episodes=1, frames=3)
    main(["--root", str(root), "--fx", "60", "--fy", "60", "--cx", "31.5", "--cy", "23.5",
          "--xyz", "0", "0", "1", "--quaternion-xyzw", "1", "0", "0", "0", "--plane-z", "0.02"])  # fmt: skip
    out = capsys.readouterr().out
    assert "points in the base frame" in out and "first frame: points span" in out
    info = json.loads((root / "meta" / "info.json").read_text())
    stored = info["features"][KEY]["info"][INFO_KEY]
    assert stored["plane_z"] == 0.02 and stored["extrinsic"][2][3] == 1.0
    main(["--root", str(root), "--crop-min", "-1", "-1", "-1", "--crop-max", "1", "1", "1"])  # only the box
    stored2 = json.loads((root / "meta" / "info.json").read_text())["features"][KEY]["info"][INFO_KEY]
    assert stored2["crop_max"] == [1.0, 1.0, 1.0] and stored2["fx"] == 60.0 and stored2["plane_z"] == 0.02
    main(["--root", str(root), "--show"])
    assert "fx 60.00" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="fy"):
        main(["--root", str(tmp_path / "cli"), "--K", *["1"] * 9, "--fy", "3"])


def _spec(depth_scale):
    return CameraSpec(
        key=KEY, height=48, width=64, fx=60.0, fy=60.0, cx=31.5, cy=23.5, depth_scale=depth_scale
    )


def test_unit_guard_names_key_unit_and_flag(recorded_depth):
    mm = torch.from_numpy(recorded_depth(0)[..., 0].astype(np.float32))[None]
    backproject_valid(depth=mm, camera=_spec(1e-3))  # millimetres as millimetres: fine
    with pytest.raises(DepthUnitError, match=r"front_depth.*looks like metres.*depth_output_unit"):
        backproject_valid(depth=mm * 1e-3, camera=_spec(1e-3))  # metres given to a millimetre camera
    with pytest.raises(DepthUnitError, match="looks like millimetres"):
        backproject(depth=mm, camera=_spec(1.0))  # millimetres given to a metre camera
    holes = torch.zeros_like(mm)
    backproject_valid(depth=holes, camera=_spec(1.0))  # holes only: not a unit question


def test_live_frames_with_wrong_units_after_good_ones_are_holes(recorded_depth):
    """A rollout's first frame decides; a later frame that fails the check is a bad frame, not the end."""
    step = DepthToPointsStep(cameras=[_spec(1e-3).to_dict()], num_points=16)
    good = torch.from_numpy(recorded_depth(0)).permute(2, 0, 1)[None].float()
    with pytest.raises(DepthUnitError):
        step.points_and_empty({KEY: good * 1e-3})  # the first frame: a configuration error
    _, empty = step.points_and_empty({KEY: good})
    assert not bool(empty.any())
    _, empty = step.points_and_empty({KEY: good * 1e-3})
    assert bool(empty.all())  # held, not raised
    with pytest.raises(DepthUnitError):
        step.points_from_depth({KEY: good * 1e-3})  # training data always raises


def test_stride_back_projects_the_strided_pixels_exactly(recorded_depth):
    d = torch.from_numpy(recorded_depth(5)[..., 0].astype(np.float32))[None]
    full, valid = backproject(depth=d, camera=_spec(1e-3))
    full = full.reshape(1, 48, 64, 3)[:, ::4, ::4].reshape(1, -1, 3)
    valid = valid.reshape(1, 48, 64)[:, ::4, ::4].reshape(1, -1)
    spec = CameraSpec(**{**_spec(1e-3).to_dict(), "stride": 4})
    strided, svalid = backproject(depth=d, camera=spec)
    assert strided.shape == (1, 12 * 16, 3)
    assert torch.equal(strided, full) and torch.equal(svalid, valid)
    pts, _ = backproject_valid(depth=d, camera=spec)
    assert torch.equal(pts, full[valid])
    with pytest.raises(ValueError, match="stride"):
        CameraSpec(**{**_spec(1e-3).to_dict(), "stride": 0})


def test_the_unit_check_is_passed_only_by_a_live_frame_with_depth(recorded_depth):
    """Neither a frame of holes only nor a training sample lets a later wrong-unit live frame through."""
    good = torch.from_numpy(recorded_depth(0)).permute(2, 0, 1)[None].float()
    step = DepthToPointsStep(cameras=[_spec(1e-3).to_dict()], num_points=16)
    step.points_and_empty({KEY: torch.zeros_like(good)})  # a covered camera first
    with pytest.raises(DepthUnitError):
        step.points_and_empty({KEY: good * 1e-3})
    step = DepthToPointsStep(cameras=[_spec(1e-3).to_dict()], num_points=16)
    step.points_from_depth({KEY: good})  # collection / training
    with pytest.raises(DepthUnitError):
        step.points_and_empty({KEY: good * 1e-3})


def test_a_far_plane_over_most_of_the_image_is_not_a_unit_error():
    """MuJoCo renders the background at its far plane (112-139 m here): one value, left out of the median."""
    depth = torch.full((1, 48, 64), 138.7)
    depth[:, 40:] = 1.2  # the table in the bottom eighth
    backproject_valid(depth=depth, camera=_spec(1.0))
    with pytest.raises(DepthUnitError):
        backproject_valid(depth=depth * 1e3, camera=_spec(1.0))  # the same scene in millimetres


def test_an_extrinsic_rounded_to_a_few_decimals_is_made_a_rotation():
    s = np.sqrt(0.5)
    T = [[round(s, 3), -round(s, 3), 0, 0.4], [round(s, 3), round(s, 3), 0, 0], [0, 0, 1, 0.6], [0, 0, 0, 1]]
    R = np.asarray(normalize_calibration({"K": np.eye(3).tolist(), "extrinsic": T})["extrinsic"])[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(R, np.asarray(T)[:3, :3], atol=1e-3)
    for bad, words in [(np.diag([1, 1, 2, 1]), "not a rotation"), (np.diag([1, 1, -1, 1]), "not a rotation")]:
        with pytest.raises(ValueError, match=words):
            normalize_calibration({"K": np.eye(3).tolist(), "extrinsic": bad.tolist()})
    T[3] = [0, 0, 1, 1]
    with pytest.raises(ValueError, match="last row"):
        normalize_calibration({"K": np.eye(3).tolist(), "extrinsic": T})


def test_the_fused_crop_equals_the_dense_path_with_a_stride(recorded_depth):
    from lerobot_curveflow.pointcloud.depth import crop_mask

    d = torch.from_numpy(recorded_depth(7)[..., 0].astype(np.float32))[None].repeat(2, 1, 1)
    ext = np.eye(4)
    ext[:3, :3], ext[:3, 3] = np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 1.0]
    spec = CameraSpec(**{**_spec(1e-3).to_dict(), "extrinsic": ext.tolist(), "stride": 3})
    box = {"box_min": [-0.3, -0.2, 0.05], "box_max": [0.3, 0.2, 0.2], "plane_z": 0.02}
    dense, valid = backproject(depth=d, camera=spec)
    keep = valid & crop_mask(points=dense, **box)
    fused, image = backproject_valid(depth=d, camera=spec, **box)
    assert len(fused) > 0 and torch.equal(fused, dense[keep])
    assert torch.equal(image, torch.nonzero(keep, as_tuple=True)[0])


def test_the_clamp_in_lerobots_default_millimetres_is_a_hole():
    from lerobot.datasets.depth_utils import dequantize_depth

    lo, hi = clamp_depth_range({"video.pix_fmt": "gray12le", "video.use_log": True})
    mm = np.asarray(dequantize_depth(np.array([[0, 1, 4094, 4095]], dtype=np.uint16), output_unit="mm"))
    mm = mm.astype(np.float64).ravel() * 1e-3
    assert mm[0] <= lo < mm[1] and mm[2] < hi <= mm[3]


def test_cli_starts_from_per_frame_intrinsics_and_leaves_collector_datasets_alone(
    tmp_path, make_recorded_dataset, make_tiny_dataset
):
    root = tmp_path / "with_k"
    make_recorded_dataset(root, episodes=1, frames=3, intrinsics_feature=True)
    main(["--root", str(root), "--xyz", "0", "0", "1", "--quaternion-xyzw", "1", "0", "0", "0"])
    calib = dataset_calibrations(root)[KEY]
    assert calib["fx"] == 60.0 and calib["extrinsic"][2][3] == 1.0
    with pytest.raises(SystemExit, match="go together"):
        main(["--root", str(root), "--xyz", "0", "0", "1"])
    own = tmp_path / "own"
    make_tiny_dataset(own, episodes=1, max_steps=3, num_points=32, image_size=32)
    with pytest.raises(SystemExit, match="collectors"):
        main(["--root", str(own), "--plane-z", "0.1"])
