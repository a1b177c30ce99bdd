"""The twin collector writes a LeRobotDataset whose frames match the robot's features and the depth step.

Every layout is collected from the same seed: the default masked 12-bit depth video, read back by the
policy's preprocessor, gives the same points as the depth-image layout; the state-only layout is the same
episode with the simulator's poses instead of a camera; and a policy trained on the twin dataset without
layouts gets the dataset's (Kinova's), a wrong one is an error naming both.
"""

import inspect
import json

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_curveflow.configuration_curveflow import CurveFlowConfig
from lerobot_curveflow.pointcloud.depth import CameraSpec, backproject, crop_mask
from lerobot_curveflow.pointcloud.processor import DepthToPointsStep, depth_to_points_step_from_dataset_meta
from lerobot_curveflow.robots.kinova_gen3 import ACTION_KEYS, STATE_KEYS, KinovaGen3Config
from lerobot_curveflow.robots.kinova_gen3.collect import collect
from lerobot_curveflow.robots.kinova_gen3.schema import ACTION_LAYOUT, STATE_LAYOUT

DEPTH = "observation.images.front_depth"
REPO = "local/kinova_gen3_sort"
TINY = dict(
    device="cpu", down_dims=(16, 32), horizon=8, n_action_steps=4, drop_n_last_frames=3, num_points=64,
    dp3_channels=(16, 32), dp3_out_channels=16, time_embed_dim=16, num_inference_steps=2, use_ema=False,
)  # fmt: skip


@pytest.fixture(scope="module")
def twin_datasets(tmp_path_factory):
    """{layout: root}: one episode of seed 5 in each layout."""
    base = tmp_path_factory.mktemp("kinova")
    roots = {}
    for layout in ("depth_video", "depth", "state_only"):
        config = KinovaGen3Config(twin_realtime=False, calibration_dir=base / f"calib_{layout}")
        roots[layout] = base / layout
        collect(
            episodes=1,
            root=roots[layout],
            seed=5,
            progress=False,
            config=config,
            num_points=256,
            layout=layout,
        )
    return roots


def test_collect_one_episode_and_read_back(twin_datasets):
    root = twin_datasets["depth_video"]  # the default layout
    config = KinovaGen3Config()
    ds = LeRobotDataset(REPO, root=root)
    assert ds.meta.total_episodes == 1 and ds.meta.robot_type == "kinova_gen3"
    assert ds.meta.features["observation.state"]["names"] == list(STATE_KEYS)
    assert ds.meta.features["action"]["names"] == list(ACTION_KEYS)
    item = ds[len(ds) - 1]
    assert item["observation.state"].shape == (17,) and item["action"].shape == (10,)
    depth = item[DEPTH]
    assert depth.shape == (1, config.camera.height, config.camera.width)
    assert 500 < float(depth[depth > 0].median()) < 3000  # millimetres
    meta = json.loads((root / "meta" / "curveflow_pointcloud.json").read_text())
    assert meta["action_layout"] == list(ACTION_LAYOUT) and meta["state_layout"] == list(STATE_LAYOUT)
    assert meta["seeds"] == [5]
    # Last frame: the part lies in the bin; the rebuilt step turns the stored depth into points there.
    step = depth_to_points_step_from_dataset_meta(ds.meta)
    pts = step.points_from_depth({DEPTH: depth[None]})[0]
    assert pts.shape == (256, 3) and torch.isfinite(pts).all()
    assert float(pts[:, 2].min()) > 0.004  # the table plane was removed
    # The state's ee position equals the pose the action of the previous frame aimed at (tracking).
    prev = ds[len(ds) - 2]
    np.testing.assert_allclose(item["observation.state"][:3], prev["action"][:3], atol=0.01)


def test_the_default_layout_is_the_masked_depth_video(twin_datasets):
    defaults = inspect.signature(collect).parameters
    assert defaults["layout"].default == "depth_video" and defaults["mask_depth"].default is True
    video = LeRobotDataset(REPO, root=twin_datasets["depth_video"])
    image = LeRobotDataset(REPO, root=twin_datasets["depth"])
    assert video.meta.features[DEPTH]["dtype"] == "video" and image.meta.features[DEPTH]["dtype"] == "image"
    assert video.meta.video_keys == [DEPTH]
    meta = json.loads((twin_datasets["depth_video"] / "meta" / "curveflow_pointcloud.json").read_text())
    assert meta["layout"] == "depth_video" and meta["depth_video"]["code_step_mm"] == 1.0
    assert meta["depth_masked_outside_workspace"] == {"margin_m": 1e-3}
    (cam,) = meta["config"]["cameras"]
    assert cam["max_depth"] < 4.095  # the quantiser's clamped far end is masked
    # The same seed gives the same episode (the twin is deterministic).
    assert len(video) == len(image)
    torch.testing.assert_close(
        video.hf_dataset["observation.state"][-1], image.hf_dataset["observation.state"][-1]
    )


def test_state_only_layout_is_the_same_episode_with_the_privileged_poses(twin_datasets):
    """The reference policies' dataset: no camera, the simulator's poses, the depth layout's states and
    actions frame for frame; its first poses are what the eval env observes at reset on the same seed."""
    from lerobot_curveflow.envs.kinova import KinovaTwinEnv
    from lerobot_curveflow.robots.kinova_gen3.schema import ENV_STATE_KEYS

    ds = LeRobotDataset(REPO, root=twin_datasets["state_only"])
    video = LeRobotDataset(REPO, root=twin_datasets["depth_video"])
    assert DEPTH not in ds.meta.features and ds.meta.video_keys == []
    assert ds.meta.features["observation.environment_state"]["names"] == list(ENV_STATE_KEYS)
    for layout in ("depth_video", "depth"):  # the robot does not give it
        assert (
            "observation.environment_state"
            not in LeRobotDataset(REPO, root=twin_datasets[layout]).meta.features
        )
    assert len(ds) == len(video)

    def column(d, key):
        return torch.stack(list(d.hf_dataset[key]))

    for key in ("observation.state", "action"):
        torch.testing.assert_close(column(ds, key), column(video, key), rtol=0, atol=0)
    env_state = column(ds, "observation.environment_state")
    assert env_state.shape == (len(ds), 8) and torch.isfinite(env_state).all()
    env = KinovaTwinEnv(task="sort")
    try:
        obs, _ = env.reset(seed=5)
    finally:
        env.close()
    np.testing.assert_allclose(env_state[0].numpy(), obs["environment_state"], rtol=0, atol=1e-6)
    # The part moves to the bin: its last position is near the target's, the target never moves.
    assert float(torch.linalg.norm(env_state[-1, :2] - env_state[-1, 4:6])) < 0.1
    assert float((env_state[:, 4:] - env_state[0, 4:]).abs().max()) == 0.0
    assert float(torch.linalg.norm(env_state[0, :2] - env_state[-1, :2])) > 0.1
    meta = json.loads((twin_datasets["state_only"] / "meta" / "curveflow_pointcloud.json").read_text())
    assert meta["layout"] == "state_only" and meta["environment_state_keys"] == list(ENV_STATE_KEYS)
    with pytest.raises(ValueError, match="state_only"):
        collect(episodes=1, root=twin_datasets["state_only"].parent / "bad", layout="points", progress=False)


def _preprocessor(root):
    """The policy's preprocessor as lerobot-train builds it on this dataset (no layouts given)."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    meta = LeRobotDatasetMetadata(REPO, root=root)
    cfg = CurveFlowConfig(**{**TINY, "num_points": 256})
    policy = make_policy(cfg, ds_meta=meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    return cfg, policy, pre


def _cloud(root, depth):
    """Every point (M, 3) the dataset's step keeps from a depth image (before sampling to N), pixel order."""
    step = depth_to_points_step_from_dataset_meta(root)
    (camera,) = [CameraSpec.from_dict(dict(c)) for c in step.cameras]
    pts, valid = backproject(depth=depth.reshape(1, camera.height, camera.width), camera=camera)
    keep = valid & crop_mask(points=pts, box_min=step.crop_min, box_max=step.crop_max, plane_z=step.plane_z)
    return pts[keep]


def test_the_preprocessor_reads_the_depth_video_back_to_the_image_layouts_points(twin_datasets):
    """Tolerance: the image layout's float32 metres read back as millimetres differ from the video's
    integer millimetres by float rounding (< 0.001 mm), which moves a point by < 1e-6 m; the sampler (FPS)
    may then break a near tie the other way, so the N sampled points are compared as points of the cloud."""
    video = LeRobotDataset(REPO, root=twin_datasets["depth_video"])
    image = LeRobotDataset(REPO, root=twin_datasets["depth"])
    pre_video = _preprocessor(twin_datasets["depth_video"])[2]
    pre_image = _preprocessor(twin_datasets["depth"])[2]
    assert any(isinstance(s, DepthToPointsStep) for s in pre_video.steps)
    for i in sorted({0, len(video) // 3, len(video) // 2, len(video) - 1}):
        a, b = video[i], image[i]
        # The twin's depth is integer millimetres: the video holds it exactly where it is not masked.
        kept = a[DEPTH] > 0
        assert kept.sum() > 100  # the part, the bin and the gripper above the table
        assert torch.equal(a[DEPTH][kept], a[DEPTH][kept].round())
        torch.testing.assert_close(a[DEPTH][kept], b[DEPTH][kept], rtol=0, atol=1e-3)
        # The clouds the step crops from the two are the same points (the mask only removed what it drops).
        cloud_video, cloud_image = (
            _cloud(twin_datasets["depth_video"], a[DEPTH]),
            _cloud(twin_datasets["depth"], b[DEPTH]),
        )
        assert len(cloud_video) == len(cloud_image) > 100
        torch.testing.assert_close(cloud_video, cloud_image, rtol=0, atol=1e-5)
        out = {}
        for name, item, pre in (("video", a, pre_video), ("image", b, pre_image)):
            batch = {DEPTH: item[DEPTH], "observation.state": item["observation.state"], "task": item["task"]}
            out[name] = pre(batch)["observation.points"][0]
        assert out["video"].shape == (256, 3)
        for pts in out.values():  # every sampled point is a point of that cloud
            assert (
                float(
                    torch.cdist(pts, cloud_image, compute_mode="donot_use_mm_for_euclid_dist")
                    .min(dim=1)
                    .values.max()
                )
                < 1e-5
            )
        same = (out["video"] - out["image"]).abs().amax(dim=1) < 1e-5
        assert float(same.float().mean()) > 0.9, (
            f"frame {i}: {int((~same).sum())} of 256 sampled points differ"
        )


def test_kinova_dataset_gives_its_layouts_and_a_wrong_one_is_named(twin_datasets):
    cfg, policy, pre = _preprocessor(twin_datasets["depth_video"])
    assert (cfg.state_layout, cfg.action_layout) == (list(STATE_LAYOUT), list(ACTION_LAYOUT))
    assert policy._hold_mode == "pose"  # absolute tool pose targets, from the dataset's layouts
    (norm,) = [s for s in pre.steps if type(s).__name__ == "CurveFlowNormalizerStep"]
    assert (norm.state_layout, norm.action_layout) == (list(STATE_LAYOUT), list(ACTION_LAYOUT))
    # Fetch-style delta action on the Kinova's 10 values: right size, wrong kinds.
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    wrong = ["vector:3", "rotation6d:6", "scalar:1"]
    meta = LeRobotDatasetMetadata(REPO, root=twin_datasets["depth_video"])
    with pytest.raises(ValueError, match="action_layout") as err:
        make_policy(CurveFlowConfig(**TINY, action_layout=wrong), ds_meta=meta)
    assert str(wrong) in str(err.value) and str(list(ACTION_LAYOUT)) in str(err.value)


def test_the_collectors_camera_size_reaches_the_dataset_and_its_camera_spec(tmp_path):
    from lerobot_curveflow.robots.kinova_gen3.collect import main

    root = tmp_path / "small_camera"
    main(
        [
            "--episodes=1",
            f"--root={root}",
            "--seed=5",
            "--num-points=64",
            "--camera-width=80",
            "--camera-height=60",
        ]
    )
    ds = LeRobotDataset(REPO, root=root)
    assert tuple(ds.meta.features[DEPTH]["shape"][:2]) == (60, 80)
    (cam,) = json.loads((root / "meta" / "curveflow_pointcloud.json").read_text())["config"]["cameras"]
    default = KinovaGen3Config().camera
    assert (cam["width"], cam["height"]) == (80, 60)
    assert cam["fy"] == pytest.approx(0.5 * default.fy) and cam["cx"] == pytest.approx(39.5)
    item = ds[0]
    assert item[DEPTH].shape[-2:] == (60, 80)
    with pytest.raises(SystemExit):
        main(["--episodes=1", f"--root={tmp_path / 'x'}", "--camera-width=0"])


def test_a_self_filtered_collection_gives_every_reader_the_arm_free_clouds(tmp_path):
    """``--self-filter-margin``: the dataset's step drops the arm's points; the fast reader's cached clouds
    are the step's on each frame's depth and state (the joint angles of that frame), with no point on the arm."""
    from lerobot_curveflow.data import fast_reader
    from lerobot_curveflow.pointcloud.self_filter import outside_capsules
    from lerobot_curveflow.robots.kinova_gen3.collect import main
    from lerobot_curveflow.robots.kinova_gen3.link_capsules import link_capsules

    root = tmp_path / "filtered"
    main(["--episodes=1", f"--root={root}", "--seed=5", "--num-points=64", "--self-filter-margin=0.01"])
    step = depth_to_points_step_from_dataset_meta(root)
    assert step.self_filter == {"robot": "kinova_gen3", "margin": 0.01}
    stock = LeRobotDataset(REPO, root=root)
    frames = [0, len(stock) // 2, len(stock) - 1]
    want = {
        i: step.points_from_depth({DEPTH: stock[i][DEPTH][None]}, state=stock[i]["observation.state"][None])[
            0
        ]
        for i in frames
    }
    try:
        assert fast_reader.install()
        fast = LeRobotDataset(REPO, root=root)
        for i in frames:
            item = fast[i]
            assert torch.equal(item["observation.points"], want[i]), i
            starts, ends, radii = link_capsules(item["observation.state"][10:17].double())
            pts = item["observation.points"].double()
            on_arm = ~outside_capsules(
                points=pts, cloud=torch.zeros(len(pts), dtype=torch.long), starts=starts[None],
                ends=ends[None], radii=radii + 0.01,
            )  # fmt: skip
            assert not bool(on_arm.any()), i
    finally:
        fast_reader.uninstall()
    with pytest.raises(ValueError, match="needs a depth layout"):
        collect(episodes=1, root=tmp_path / "s", layout="state_only", self_filter_margin=0.01, progress=False)
    with pytest.raises(ValueError, match="in metres"):
        collect(episodes=1, root=tmp_path / "m", self_filter_margin=10.0, progress=False)
    assert not (tmp_path / "m").exists()  # refused before any episode
