"""The opt-in cached depth decoder returns exactly LeRobot's frames, in-process and in DataLoader workers."""

import numpy as np
import pytest
import torch
from lerobot.datasets import dataset_reader
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.datasets.video_utils import FrameTimestampError, decode_video_frames_pyav

from lerobot_curveflow.data import depth_decoding, opt_in

FPS = 25
DEPTH = "observation.images.external_camera_0_depth"


@pytest.fixture
def restore():
    yield
    depth_decoding.uninstall()


def _video(root):
    return next((root / "videos").rglob("*.mp4"))


def _windowed(root):
    deltas = {
        DEPTH: [-1 / FPS, 0.0],
        "observation.state": [-1 / FPS, 0.0],
        "action": [i / FPS for i in range(16)],
    }
    return LeRobotDataset("local/curveflow_fetch_push", root=root, delta_timestamps=deltas)


def test_frames_equal_lerobot_in_any_query_order(tiny, restore):
    video = _video(tiny)
    rng = np.random.default_rng(0)
    # Windows of every frame of both episodes (one file), visited forwards, backwards and at random.
    windows = [[(k - 1) / FPS, k / FPS] for k in range(1, 20)] + [[0.0], [0.0, 0.0], [19 / FPS]]
    order = (
        list(range(len(windows))) + list(reversed(range(len(windows)))) + list(rng.permutation(len(windows)))
    )
    for i in order:
        want = decode_video_frames_pyav(video, windows[i], 1 / (2 * FPS), is_depth=True)
        got = depth_decoding.decode_depth_frames(video, windows[i], 1 / (2 * FPS))
        assert got.dtype == want.dtype and got.shape == want.shape == (len(windows[i]), 1, 128, 128)
        assert torch.equal(got, want), f"window {windows[i]}"
    # Consecutive frames differ, so equality is not trivially met by returning one frame everywhere.
    a = depth_decoding.decode_depth_frames(video, [0.0, 5 / FPS], 1 / (2 * FPS))
    assert not torch.equal(a[0], a[1])


def test_out_of_range_timestamp_is_an_error(tiny):
    with pytest.raises(FrameTimestampError, match="within"):
        depth_decoding.decode_depth_frames(_video(tiny), [30 / FPS], 1 / (2 * FPS))
    with pytest.raises(ValueError, match="no timestamps"):
        depth_decoding.decode_depth_frames(_video(tiny), [], 0.02)


def test_dataset_items_equal_with_and_without_the_cache(tiny, restore):
    ds = _windowed(tiny)
    stock = [ds[i][DEPTH] for i in range(len(ds))]
    assert not depth_decoding.installed()
    assert depth_decoding.install() and depth_decoding.installed()
    for i in [*range(len(ds)), 13, 2, 17, 0]:
        assert torch.equal(ds[i][DEPTH], stock[i]), f"item {i}"
    depth_decoding.uninstall()
    assert not depth_decoding.installed()
    assert dataset_reader.decode_video_frames is depth_decoding._original


def test_dataloader_workers_get_the_same_batches(tiny, restore):
    ds = _windowed(tiny)
    want = torch.stack([ds[i][DEPTH] for i in range(len(ds))])
    depth_decoding.install()
    ds[3]  # the parent opens the file before the workers fork
    loader = torch.utils.data.DataLoader(ds, batch_size=5, shuffle=False, num_workers=2)
    got = torch.cat([b[DEPTH] for b in loader])
    assert torch.equal(got, want)


def test_non_depth_queries_go_to_lerobot(tiny, restore, monkeypatch):
    depth_decoding.install()
    calls = []
    monkeypatch.setattr(depth_decoding, "_original", lambda *a, **k: calls.append((a, k)) or "lerobot")
    assert dataset_reader.decode_video_frames("v.mp4", [0.0], 0.02, "pyav", return_uint8=True) == "lerobot"
    assert calls and calls[0][1] == {"return_uint8": True, "is_depth": False}


def test_other_lerobot_versions_are_left_alone(monkeypatch, restore, caplog):
    monkeypatch.setattr(opt_in, "version", lambda _: "9.9.9")
    assert depth_decoding.install() is False
    assert not depth_decoding.installed() and "not installed" in caplog.text


@pytest.mark.parametrize(("value", "expect"), [("1", True), ("true", True), ("0", False), ("", False)])
def test_environment_switch(monkeypatch, restore, value, expect):
    monkeypatch.setenv(depth_decoding.ENV_VAR, value)
    assert depth_decoding.install_from_env() is expect
    assert depth_decoding.installed() is expect
