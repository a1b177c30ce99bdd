"""The opt-in fast reader gives LeRobot's items, and the clouds the policy's step computes from their depth."""

import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_curveflow.constants import OBS_POINTS as POINTS_KEY
from lerobot_curveflow.data import fast_reader, opt_in
from lerobot_curveflow.pointcloud.processor import depth_to_points_step_from_dataset_meta

FPS = 25
DEPTH = "observation.images.external_camera_0_depth"


@pytest.fixture
def restore():
    yield
    fast_reader.uninstall()


def _windowed(root, *, episodes=None, depth=True):
    deltas = {
        "observation.state": [-1 / FPS, 0.0],
        "observation.environment_state": [-1 / FPS, 0.0],
        "action": [i / FPS for i in range(-1, 15)],
    }
    if depth:
        deltas[DEPTH] = [-1 / FPS, 0.0]
    return LeRobotDataset("local/curveflow_fetch_push", root=root, episodes=episodes, delta_timestamps=deltas)


def _assert_same_item(stock: dict, fast: dict, *, step=None) -> None:
    """Same keys, dtypes and values; a depth window in `stock` is `observation.points` in `fast`."""
    want_keys = (set(stock) - {DEPTH}) | {POINTS_KEY} if DEPTH in stock else set(stock)
    assert set(fast) == want_keys
    for key, want in stock.items():
        if key == DEPTH:
            assert step is not None
            assert torch.equal(fast[POINTS_KEY], step.points_from_depth({DEPTH: want}))
        elif isinstance(want, torch.Tensor):
            assert fast[key].dtype == want.dtype and torch.equal(fast[key], want), key
        else:
            assert fast[key] == want, key


def test_items_and_clouds_equal_lerobot_and_the_step(tiny, restore):
    ds = _windowed(tiny)
    step = depth_to_points_step_from_dataset_meta(tiny)
    stock = [ds[i] for i in range(len(ds))]
    assert fast_reader.install() and fast_reader.installed()
    for i in [*range(len(ds)), 13, 0, 9, 10]:  # every item, episode borders (windows padded) again at the end
        _assert_same_item(stock[i], ds[i], step=step)
    # Padded windows really are padded, and consecutive clouds differ (the comparison is not trivial).
    assert bool(ds[0][f"{DEPTH}_is_pad"][0]) and torch.equal(ds[0][POINTS_KEY][0], ds[0][POINTS_KEY][1])
    assert not torch.equal(ds[5][POINTS_KEY][0], ds[5][POINTS_KEY][1])
    fast_reader.uninstall()
    assert not fast_reader.installed()
    assert DEPTH in ds[3]


def test_episode_subset_and_no_window(tiny, restore):
    sub = _windowed(tiny, episodes=[1])
    stock = [sub[i] for i in range(len(sub))]
    plain = LeRobotDataset("local/curveflow_fetch_push", root=tiny)  # no delta_timestamps
    plain_stock = plain[4]
    fast_reader.install()
    step = depth_to_points_step_from_dataset_meta(tiny)
    for i in range(len(sub)):
        _assert_same_item(stock[i], sub[i], step=step)
    got = plain[4]
    assert got[POINTS_KEY].shape == (step.num_points, 3)
    _assert_same_item(plain_stock, got, step=step)


def test_datasets_without_curveflow_depth_keep_their_keys(tmp_path, restore, make_tiny_dataset):
    root = tmp_path / "points"
    make_tiny_dataset(root, layout="points", episodes=1, max_steps=6)
    ds = LeRobotDataset(
        "local/x",
        root=root,
        delta_timestamps={"observation.points": [-1 / FPS, 0.0], "action": [0.0, 1 / FPS]},
    )
    stock = [ds[i] for i in range(len(ds))]
    fast_reader.install()
    for i in range(len(ds)):
        _assert_same_item(stock[i], ds[i])


def test_dataloader_batches_equal(tiny, restore):
    ds = _windowed(tiny)
    fast_reader.install()
    ds[0]  # the parent builds its cache; forked workers inherit it
    want = [ds[i] for i in range(len(ds))]
    loader = torch.utils.data.DataLoader(ds, batch_size=4, shuffle=False, num_workers=2)
    got = [b for b in loader]
    points = torch.cat([b[POINTS_KEY] for b in got])
    assert torch.equal(points, torch.stack([w[POINTS_KEY] for w in want]))
    assert torch.equal(torch.cat([b["action"] for b in got]), torch.stack([w["action"] for w in want]))


def test_other_lerobot_versions_are_left_alone(monkeypatch, restore, caplog):
    monkeypatch.setattr(opt_in, "version", lambda _: "9.9.9")
    assert fast_reader.install() is False
    assert not fast_reader.installed() and "not installed" in caplog.text


@pytest.mark.parametrize(("value", "expect"), [("1", True), ("on", True), ("0", False), ("", False)])
def test_environment_switch(monkeypatch, restore, value, expect):
    monkeypatch.setenv(fast_reader.ENV_VAR, value)
    assert fast_reader.install_from_env() is expect
    assert fast_reader.installed() is expect


def test_state_only_datasets_are_read_from_memory(tmp_path, restore, make_tiny_dataset):
    """A media-free dataset (a state-based reference's demos) gets the in-memory path, items unchanged."""
    root = tmp_path / "state_only"
    make_tiny_dataset(root, layout="state_only", episodes=2, max_steps=6)
    ds = _windowed(root, depth=False)
    stock = [ds[i] for i in range(len(ds))]
    fast_reader.install()
    for i in [*range(len(ds)), 0, 6]:
        _assert_same_item(stock[i], ds[i])
    assert fast_reader._cache(ds.reader) is not None  # the memory path, not LeRobot's get_item
    assert POINTS_KEY not in ds[2]
