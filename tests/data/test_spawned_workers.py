"""The opt-in speed-ups (fast reader, cached depth decoder) in DataLoader workers started with "spawn".

A spawned worker is a fresh interpreter that imports no LeRobot plugin; lerobot-train starts its workers
that way by default. The worker must read with the installed speed-ups, or fail; never silently with
LeRobot's own functions.
"""

import importlib
import os
import pickle
from pathlib import Path

import pytest
import torch
from lerobot.datasets import dataset_reader
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_curveflow.constants import OBS_POINTS as POINTS_KEY
from lerobot_curveflow.data import depth_decoding, fast_reader, opt_in

FPS = 25
DEPTH = "observation.images.external_camera_0_depth"
FAST = "lerobot_curveflow.data.fast_reader"
CACHED = "lerobot_curveflow.data.depth_decoding"


@pytest.fixture
def restore():
    yield
    fast_reader.uninstall()
    depth_decoding.uninstall()


def _windowed(root):
    deltas = {DEPTH: [-1 / FPS, 0.0], "observation.state": [-1 / FPS, 0.0], "action": [0.0, 1 / FPS]}
    return LeRobotDataset("local/curveflow_fetch_push", root=root, delta_timestamps=deltas)


def _first_batch_in_a_spawned_worker(dataset, monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).parent))  # spawned workers get the parent's sys.path
    probe = importlib.import_module("spawn_probe")
    loader = torch.utils.data.DataLoader(
        probe.ReportingDataset(dataset), batch_size=3, num_workers=1, multiprocessing_context="spawn"
    )
    batch = next(iter(loader))
    assert set(batch["probe.pid"].tolist()) != {os.getpid()}, "the item was not made in a worker"
    return batch


def test_a_spawned_worker_reads_with_the_installed_speedups(tiny, restore, monkeypatch):
    assert depth_decoding.install() and fast_reader.install()
    ds = _windowed(tiny)
    batch = _first_batch_in_a_spawned_worker(ds, monkeypatch)
    assert batch["probe.get_item"] == [FAST] * 3
    assert batch["probe.decode_video_frames"] == [CACHED] * 3
    # The fast reader's items: the cloud window in place of the depth window, as in this process.
    assert DEPTH not in batch and batch[POINTS_KEY].shape[:2] == (3, 2)
    here = [ds[i] for i in range(3)]
    assert torch.equal(batch[POINTS_KEY], torch.stack([h[POINTS_KEY] for h in here]))
    assert torch.equal(batch["action"], torch.stack([h["action"] for h in here]))


def test_without_the_hand_over_a_spawned_worker_reads_as_lerobot(tiny, restore, monkeypatch):
    """The check above can fail: a worker that does not get the speed-ups reports LeRobot's functions."""
    assert depth_decoding.install() and fast_reader.install()
    monkeypatch.delattr(dataset_reader.DatasetReader, "__getstate__")  # pickle the reader as LeRobot does
    batch = _first_batch_in_a_spawned_worker(_windowed(tiny), monkeypatch)
    assert batch["probe.get_item"] == ["lerobot.datasets.dataset_reader"] * 3
    assert batch["probe.decode_video_frames"] == ["lerobot.datasets.video_utils"] * 3
    assert DEPTH in batch and POINTS_KEY not in batch


def test_unpickling_a_reader_installs_what_was_installed(tiny, restore):
    depth_decoding.install(max_open=5)
    fast_reader.install()
    assert opt_in.installed_speedups() == {CACHED: {"max_open": 5}, FAST: {}}
    blob = pickle.dumps(_windowed(tiny))
    fast_reader.uninstall()
    depth_decoding.uninstall()
    assert "__getstate__" not in vars(dataset_reader.DatasetReader)  # nothing installed: LeRobot's pickling
    assert not fast_reader.installed() and not depth_decoding.installed()
    assert POINTS_KEY in pickle.loads(blob)[3]
    assert fast_reader.installed() and depth_decoding.installed()
    assert depth_decoding._containers.max_open == 5


def test_the_hand_over_and_the_cache_are_not_kept_in_a_pickled_reader(tiny, restore):
    fast_reader.install()
    ds = _windowed(tiny)
    _ = ds[3]  # builds this process's cache of clouds
    assert getattr(ds.reader, "_curveflow_cache", None)
    loaded = pickle.loads(pickle.dumps(ds))
    assert opt_in.STATE_KEY not in vars(loaded.reader)  # installed on load, not stored as an attribute
    assert getattr(loaded.reader, "_curveflow_cache", None) is None  # each process builds its own
    assert torch.equal(loaded[3][POINTS_KEY], ds[3][POINTS_KEY])


def test_a_worker_that_cannot_install_a_speedup_raises(monkeypatch, restore):
    monkeypatch.setattr(opt_in, "version", lambda _: "9.9.9")
    with pytest.raises(RuntimeError, match="could not be installed in the worker"):
        opt_in.install_in_this_process({FAST: {}})
    assert not fast_reader.installed()
