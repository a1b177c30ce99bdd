"""Dataset round trip: collect short episodes, load with LeRobotDataset + windows, depth -> points.

The default layout stores depth as a LeRobot depth video (1 mm codes); the image layout stores it exactly.
Truth is the renderer's float depth, obtained by replaying the stored actions on the same seed.
"""

import json

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_curveflow.data.collect import (
    DEFAULT_LAYOUT,
    DEPTH_VIDEO_MAX_M,
    collect,
    depth_video_encoder,
)
from lerobot_curveflow.envs.fetch import CROP_MAX, CROP_MIN, FetchPointCloudEnv
from lerobot_curveflow.pointcloud.depth import backproject, crop_mask, mask_outside_workspace
from lerobot_curveflow.pointcloud.processor import depth_to_points_step_from_dataset_meta

FPS = 25
DEPTH = "observation.images.external_camera_0_depth"


@pytest.fixture(scope="module")
def truth(tiny):
    """Renderer depth (10, H, W) float64 metres of episode 0 and the camera spec in metres."""
    ds = LeRobotDataset("local/curveflow_fetch_push", root=tiny, episodes=[0])
    env = FetchPointCloudEnv(task="push", num_points=512)
    try:
        env.reset(seed=0)
        depths = []
        for t in range(10):
            depths.append(env.last_depth.astype(np.float64))
            env.step(ds.hf_dataset[t]["action"].numpy())
        return torch.from_numpy(np.stack(depths)), env.camera_spec(depth_scale=1.0)
    finally:
        env.close()


def _workspace(depths, spec_m, *, margin):
    """Pixels (T, H, W) of the true depth that back-project into the crop box grown by `margin` metres."""
    masked = mask_outside_workspace(
        depth=depths, camera=spec_m, box_min=list(CROP_MIN), box_max=list(CROP_MAX), margin=margin
    )
    return masked != 0


def _windowed(root, key):
    deltas = {
        key: [-1 / FPS, 0.0],
        "observation.state": [-1 / FPS, 0.0],
        "action": [i / FPS for i in range(16)],
    }
    return LeRobotDataset("local/curveflow_fetch_push", root=root, delta_timestamps=deltas)


def test_default_layout_is_a_depth_video(tiny):
    assert DEFAULT_LAYOUT == "depth_video"
    ds = _windowed(tiny, DEPTH)
    ft = ds.meta.features[DEPTH]
    assert ft["dtype"] == "video" and ft["info"]["is_depth_map"] is True
    assert DEPTH in ds.meta.video_keys and DEPTH in ds.meta.depth_keys
    assert ft["info"]["video.codec"] == "hevc" and ft["info"]["video.pix_fmt"] == "gray12le"
    assert ft["info"]["video.use_log"] is False
    meta = json.loads((tiny / "meta/curveflow_pointcloud.json").read_text())
    assert meta["layout"] == "depth_video" and meta["depth_video"]["code_step_mm"] == 1.0


def test_round_trip_shapes_and_windows(tiny):
    ds = _windowed(tiny, DEPTH)
    assert ds.meta.total_episodes == 2 and ds.meta.total_frames == 20 and ds.fps == FPS
    first, later = ds[0], ds[5]
    assert first[DEPTH].shape == (2, 1, 128, 128) and first[DEPTH].dtype == torch.float32
    assert first["observation.state"].shape == (2, 8) and first["action"].shape == (16, 4)
    assert first["observation.state_is_pad"].tolist() == [True, False]
    assert first[f"{DEPTH}_is_pad"].tolist() == [True, False]
    assert later["observation.state_is_pad"].tolist() == [False, False]
    assert later["action_is_pad"].tolist() == [False] * 5 + [True] * 11  # episode ends at frame 9
    torch.testing.assert_close(later["observation.state"][0], ds[4]["observation.state"][1])
    torch.testing.assert_close(later[DEPTH][0], ds[4][DEPTH][1])
    assert first["task"] == "Push the block to the goal."
    # Second episode: its first window must not reach back into episode 0's video frames.
    e1 = ds[10]
    assert e1[f"{DEPTH}_is_pad"].tolist() == [True, False]
    torch.testing.assert_close(e1[DEPTH][0], e1[DEPTH][1])


def test_decoded_windows_match_the_renderer_to_half_a_millimetre(tiny, truth):
    depths, spec_m = truth
    inside = _workspace(depths, spec_m, margin=0.0)  # what the crop keeps
    outside = ~_workspace(depths, spec_m, margin=2e-3)  # beyond the 1 mm mask margin
    assert inside.sum() > 10 * 500 and outside.sum() > 10 * 10_000
    ds = _windowed(tiny, DEPTH)
    for t in range(1, 10):
        got = ds[t][DEPTH][:, 0].to(torch.float64)  # (2, H, W) mm, frames t-1 and t
        want = depths[t - 1 : t + 1] * 1e3
        seen = inside[t - 1 : t + 1]
        err = (got - want).abs()[seen]
        assert err.max() <= 0.5 + 1e-3, f"frame {t}: max depth error {err.max():.4f} mm"
        assert torch.equal(got, got.round())  # integer millimetres
        # Masked depth: everything outside the workspace is stored as 0 (invalid).
        assert not got[outside[t - 1 : t + 1]].any()
        # The wrong frame differs by far more: the window is aligned, not just close.
        if t >= 2:
            assert (got[1] - depths[t - 1] * 1e3).abs()[seen[1]].max() > 1.0


def test_back_projected_points_within_a_millimetre(tiny, truth):
    depths, spec_m = truth
    step = depth_to_points_step_from_dataset_meta(tiny)
    spec = step._specs[0]
    ds = LeRobotDataset("local/curveflow_fetch_push", root=tiny, episodes=[0])
    for t in (0, 4, 9):
        true_p, true_v = backproject(depth=depths[t][None], camera=spec_m)
        keep = true_v & crop_mask(points=true_p, box_min=step.crop_min, box_max=step.crop_max)
        p, v = backproject(depth=ds[t][DEPTH].to(torch.float64), camera=spec)
        assert keep.sum() > 500 and bool(v[keep].all())
        err = (p - true_p).norm(dim=-1)[keep]
        assert err.max() < 1e-3, f"frame {t}: max point error {err.max() * 1e3:.3f} mm"
    # Pixels at the far plane decode to the quantiser's clamp value and must be masked, not kept.
    far = depths[0][None] >= DEPTH_VIDEO_MAX_M
    assert far.any()
    _, v0 = backproject(depth=ds[0][DEPTH].to(torch.float64), camera=spec)
    assert not v0.reshape(far.shape)[far].any()


def test_stored_depth_gives_the_env_cloud(tiny, truth):
    depths, spec_m = truth
    ds = _windowed(tiny, DEPTH)
    step = depth_to_points_step_from_dataset_meta(ds.meta)
    assert step is not None and step.num_points == 512
    item = ds[3]
    out = step.observation({DEPTH: item[DEPTH][None], "observation.state": item["observation.state"][None]})
    pts = out["observation.points"]
    assert pts.shape == (1, 2, 512, 3) and pts.dtype == torch.float32 and DEPTH not in out
    # Every sampled point lies within 1 mm of the true cropped cloud of its frame.
    for j, t in enumerate((2, 3)):
        true_p, true_v = backproject(depth=depths[t][None], camera=spec_m)
        keep = true_v & crop_mask(points=true_p, box_min=step.crop_min, box_max=step.crop_max)
        ref = true_p[keep].to(torch.float32)
        assert torch.cdist(pts[0, j], ref).min(1).values.max() < 1e-3


def test_image_layout_still_exact(tmp_path, truth, make_tiny_dataset):
    depths, spec_m = truth
    root = tmp_path / "img"
    make_tiny_dataset(root, task="push", episodes=1, max_steps=3, layout="depth")
    ds = _windowed(root, DEPTH)
    assert ds.meta.features[DEPTH]["dtype"] == "image"
    got = ds[2][DEPTH][:, 0].to(torch.float64)
    inside = _workspace(depths[1:3], spec_m, margin=0.0)
    outside = ~_workspace(depths[1:3], spec_m, margin=2e-3)
    torch.testing.assert_close(
        got[inside], depths[1:3][inside] * 1e3, atol=1e-3, rtol=1e-6
    )  # float32 m -> mm
    assert not got[outside].any()
    step = depth_to_points_step_from_dataset_meta(root)
    assert step.observation({DEPTH: ds[2][DEPTH][None]})["observation.points"].shape == (1, 2, 512, 3)


@pytest.mark.parametrize("layout", ["depth_video", "depth"])
def test_masked_depth_gives_the_same_points_as_the_full_image(tmp_path, layout):
    from lerobot_curveflow.data.collect import collect

    roots = {}
    for mask in (True, False):
        roots[mask] = tmp_path / f"{layout}_{mask}"
        collect(
            task="push",
            episodes=1,
            root=roots[mask],
            layout=layout,
            max_steps=4,
            progress=False,
            mask_depth=mask,
            keep_unsolved=True,
        )
    masked, full = (_windowed(roots[m], DEPTH) for m in (True, False))
    step = depth_to_points_step_from_dataset_meta(roots[True])
    meta = json.loads((roots[True] / "meta/curveflow_pointcloud.json").read_text())
    assert meta["depth_masked_outside_workspace"] == {"margin_m": 1e-3}
    for t in range(4):
        d_masked, d_full = masked[t][DEPTH], full[t][DEPTH]
        # The full image has depth outside the workspace (table, floor); the masked one stores 0 there.
        assert (d_full != 0).sum() > 2 * 10_000 and (d_masked != 0).sum() < (d_full != 0).sum() / 3
        p_masked = step.observation({DEPTH: d_masked[None]})["observation.points"]
        p_full = step.observation({DEPTH: d_full[None]})["observation.points"]
        assert torch.equal(p_masked, p_full), f"frame {t}: masking changed the points"


def test_points_layout_round_trip(tmp_path, make_tiny_dataset):
    root = tmp_path / "pts"
    make_tiny_dataset(root, task="reach", episodes=1, max_steps=4, layout="points", num_points=128)
    ds = LeRobotDataset(
        "local/curveflow_fetch_reach", root=root, delta_timestamps={"observation.points": [-1 / FPS, 0.0]}
    )
    assert ds[1]["observation.points"].shape == (2, 128, 3)
    step = depth_to_points_step_from_dataset_meta(ds.meta)
    pts = torch.randn(1, 2, 128, 3)
    assert step.observation({"observation.points": pts})["observation.points"] is pts


def test_depth_video_at_a_small_odd_size(tmp_path, make_tiny_dataset):
    root = tmp_path / "small"
    make_tiny_dataset(root, task="reach", episodes=1, max_steps=3, image_size=84, num_points=64)
    ds = _windowed(root, DEPTH)
    assert ds[2][DEPTH].shape == (2, 1, 84, 84)
    step = depth_to_points_step_from_dataset_meta(root)
    assert step.observation({DEPTH: ds[2][DEPTH][None]})["observation.points"].shape == (1, 2, 64, 3)


def test_bad_gop_is_rejected():
    with pytest.raises(ValueError, match="gop"):
        depth_video_encoder(gop=0)


def test_unsolved_episodes_are_dropped_unless_kept(tmp_path):
    # 3 frames are too few for the Push expert: each seed fails, and the collector gives up after max_failures.
    with pytest.raises(RuntimeError, match="expert failed on 2 seeds: \\[0, 1\\]"):
        collect(
            task="push", episodes=1, root=tmp_path / "d", layout="state_only", max_steps=3, max_failures=1
        )
    collect(
        task="push", episodes=1, root=tmp_path / "k", layout="state_only", max_steps=3, keep_unsolved=True
    )
    assert LeRobotDataset("local/x", root=tmp_path / "k").meta.total_frames == 3


def test_existing_root_is_not_overwritten_silently(tiny):
    from lerobot_curveflow.data.collect import collect

    with pytest.raises(FileExistsError):
        collect(task="push", episodes=1, root=tiny, max_steps=2, progress=False)
    assert (tiny / "meta/info.json").is_file()


def _replay_success(seed: int, actions: np.ndarray) -> list[bool]:
    """is_success after each stored action, replayed on the same seed."""
    env = FetchPointCloudEnv(task="push", num_points=64, render_mode=None)
    try:
        env.reset(seed=seed)
        return [env.step(a)[4]["is_success"] for a in actions]
    finally:
        env.close()


@pytest.mark.parametrize("keep", [0, 3])
def test_episodes_end_a_few_frames_after_success(tmp_path, keep):
    from lerobot_curveflow.data.collect import collect

    root = tmp_path / f"trim{keep}"
    collect(task="push", episodes=2, root=root, layout="state_only", end_after_success=keep, progress=False)
    ds = LeRobotDataset("local/x", root=root)
    seeds = json.loads((root / "meta/curveflow_pointcloud.json").read_text())["seeds"]
    for ep, seed in enumerate(seeds):
        lo = ds.meta.episodes[ep]["dataset_from_index"]
        hi = ds.meta.episodes[ep]["dataset_to_index"]
        actions = torch.stack([ds.hf_dataset[i]["action"] for i in range(lo, hi)])
        solved = _replay_success(seed, actions.numpy())
        first = 1 + solved.index(True)  # the first solved observation (after that many actions)
        assert hi - lo == first + keep + 1, (seed, hi - lo, first)
        assert solved[-1], "the last stored frame leads to a solved state"
        assert hi - lo < 50


def test_full_episodes_when_trimming_is_off(tmp_path):
    from lerobot_curveflow.data.collect import collect

    root = tmp_path / "full"
    collect(task="push", episodes=1, root=root, layout="state_only", end_after_success=None, progress=False)
    assert LeRobotDataset("local/x", root=root).meta.total_frames == 50
    with pytest.raises(ValueError, match="end_after_success"):
        collect(task="push", episodes=1, root=tmp_path / "bad", end_after_success=-1, progress=False)


def test_environment_state_is_the_blocks_pose(tiny):
    ds = LeRobotDataset("local/curveflow_fetch_push", root=tiny, episodes=[0])
    assert ds.meta.features["observation.environment_state"]["shape"] == (6,)
    env = FetchPointCloudEnv(task="push", num_points=64, render_mode=None)
    try:
        obs, _ = env.reset(seed=0)
        for t in range(5):
            row = ds.hf_dataset[t]
            want = np.concatenate(
                [env.privileged_obs()["observation"][3:6], env.privileged_obs()["observation"][11:14]]
            )
            np.testing.assert_array_equal(
                row["observation.environment_state"].numpy(), want.astype(np.float32)
            )
            np.testing.assert_array_equal(obs["environment_state"], want)
            obs, *_ = env.step(row["action"].numpy())
    finally:
        env.close()


def test_collection_refuses_a_frame_with_no_point_naming_the_camera(tmp_path, monkeypatch):
    from lerobot_curveflow.envs.fetch import FetchPointCloudEnv
    from lerobot_curveflow.pointcloud.sampling import EmptyPointCloudError

    render = FetchPointCloudEnv.render_depth
    monkeypatch.setattr(
        FetchPointCloudEnv, "render_depth", lambda self: render(self) * (self._step_count < 3)
    )  # the camera is covered from the third frame on
    with pytest.raises(EmptyPointCloudError, match="external_camera_0_depth': no valid point"):
        collect(task="push", episodes=1, root=tmp_path / "d", num_points=32, layout="points", progress=False)


def test_camera_and_layouts_survive_lerobots_delete_episodes(tmp_path, make_tiny_dataset):
    """LeRobot's delete_episodes drops meta/curveflow_pointcloud.json; the copy in meta/info.json stays, and
    gives the same step and the same layouts."""
    from lerobot.datasets.dataset_tools import delete_episodes
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_curveflow.data.layouts import dataset_layouts
    from lerobot_curveflow.pointcloud.processor import (
        DATASET_POINTCLOUD_META,
        depth_to_points_step_from_dataset_meta,
    )

    made = make_tiny_dataset(tmp_path / "src", episodes=2, max_steps=6, num_points=64, image_size=64)
    src = LeRobotDataset(made.repo_id, root=made.root)  # as a user opens it
    out = delete_episodes(src, [0], output_dir=tmp_path / "kept", repo_id="local/kept")
    assert not (out.root / DATASET_POINTCLOUD_META).exists()
    before = depth_to_points_step_from_dataset_meta(src.root).get_config()
    after = depth_to_points_step_from_dataset_meta(out.root).get_config()
    assert after == before and after["num_points"] == 64  # the dataset's N too
    assert (
        dataset_layouts(out.root) == dataset_layouts(src.root) and dataset_layouts(out.root)["state_layout"]
    )
