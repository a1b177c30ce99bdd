"""Opt-in fast training reads of LeRobot datasets: columns in memory, point clouds computed once per frame.

LeRobot 0.6.1's dataset reader answers every item with a handful of windowed Arrow queries (each copies the
dataset's feature schema) and decodes the depth video of the window, after which the policy's preprocessor
back-projects and farthest-point-samples every frame again, at every training step (README: measured cost).

``install()`` replaces ``DatasetReader.get_item`` with a version that returns the same item from memory:

- every non-video column is read once into tensors (through LeRobot's own transform, so dtypes and values
  are the same) and windows are gathered by indexing them with LeRobot's own query indices and padding;
- for datasets whose depth videos have camera parameters (this package's collectors'
  ``meta/curveflow_pointcloud.json``, or ``meta/info.json`` through ``curveflow-camera``: any LeRobot depth
  dataset, ``pointcloud/calibration.py``), the cloud of each frame is computed once, by the dataset's own ``curveflow_depth_to_points`` step on the
  frames that LeRobot's own decoder returns, and the item carries ``observation.points`` (window, N, 3)
  instead of the depth window. The policy's preprocessor step passes such points through unchanged when its
  ``num_points`` is the dataset's N (FPS is deterministic: these are exactly the points the step would
  compute from the depth at every step; ``tests/data/test_fast_reader.py`` checks it item by item). With
  another N the step resamples them (farthest point sampling of the cached cloud).

Datasets with no image or video key at all (state-only, e.g. what a state-based reference policy trains on)
get the same in-memory path without clouds, so that a reference reads its demos as fast as CurveFlow reads
its own. Other datasets (RGB images or videos only, depth videos without camera parameters, depth in
parquet, this package's ``points``/``depth`` layouts) get LeRobot's ``get_item`` unchanged, and nothing of them is
cached. Image and video columns are never read into memory. The files stay plain LeRobot v3 datasets.

It is off by default (it replaces a LeRobot method at run time). Turn it on for the LeRobot CLIs with
``CURVEFLOW_FAST_READER=1`` (read when the plugin is imported, e.g. by ``lerobot-train``) or call
``install()``. It installs only on the LeRobot version it was written against (``opt_in.SUPPORTED_LEROBOT``;
otherwise it warns and leaves LeRobot alone). A process builds the cache on its first item (with a progress
bar); forked workers inherit a cache built before they start (lerobot-train's workers build their own).
DataLoader workers use the fast reader with any start method: forked ones inherit it, and spawned ones
(``lerobot-train``'s default) install it again when they unpickle their dataset (``opt_in``), or raise.
Memory: the dataset's non-media columns plus ``frames x N x 12`` bytes of points.
"""

from __future__ import annotations

import logging
import os
import threading

import torch
from tqdm import tqdm

from lerobot_curveflow.data import opt_in
from lerobot_curveflow.data.opt_in import env_flag, lerobot_supported

logger = logging.getLogger(__name__)

ENV_VAR = "CURVEFLOW_FAST_READER"
# While the cache is built: pixels per call to LeRobot's decoder (256 frames at 128x128, 13 at 640x480), and
# per call to the depth -> points step (64 and 3 frames): large batches of big images thrash the CPU caches
# (measured: 30 ms per 640x480 frame in batches of 4, 48 ms in batches of 32).
DECODE_PIXELS = 1 << 22
STEP_PIXELS = 1 << 20

_lock = threading.Lock()
_original = None  # LeRobot's DatasetReader.get_item, once install() has replaced it


def _points_step(reader):
    """The dataset's depth -> points step when every one of its cameras is a depth video, else None."""
    from lerobot_curveflow.pointcloud.processor import depth_to_points_step_from_dataset_meta

    step = depth_to_points_step_from_dataset_meta(reader.root)
    meta = reader._meta
    if step is None or not all(k in meta.video_keys and k in meta.depth_keys for k in step.camera_keys):
        return None
    return step


def _media_free(reader) -> bool:
    """Whether the dataset stores no image and no video (state, action and other small columns only)."""
    meta = reader._meta
    return not meta.video_keys and not meta.image_keys


class _ReaderCache:
    """What the fast path keeps per reader: small columns, and the cloud of every relative row.

    Forked DataLoader workers inherit it (copy-on-write memory), so it is built once per process tree when
    the parent reads an item before the workers start (lerobot-train does not; each worker then builds it).
    """

    def __init__(self, reader, step):
        """``step`` None: a media-free dataset, nothing but the small columns (no clouds)."""
        self.hf_dataset = reader.hf_dataset
        media = set(reader._meta.video_keys) | set(reader._meta.image_keys)
        columns = [c for c in reader.hf_dataset.column_names if c not in media]
        rows = reader.hf_dataset.select_columns(columns)[:]  # LeRobot's torch transform, all rows at once
        self.columns = {k: torch.stack(v) for k, v in rows.items() if v and isinstance(v[0], torch.Tensor)}
        self.other = {k: v for k, v in rows.items() if k not in self.columns}
        self.points_key = step.points_key if step is not None else None
        self.depth_keys = list(step.camera_keys) if step is not None else []
        self.points = self._build_points(reader, step) if step is not None else None

    def _build_points(self, reader, step) -> torch.Tensor:
        """(rows, N, 3): the step's cloud of every frame, from LeRobot's own decoding of the depth video."""
        episode = self.columns["episode_index"]
        stamps = self.columns["timestamp"]
        out = torch.empty(len(episode), step.num_points, 3, dtype=torch.float32)
        episodes = torch.unique(episode).tolist()
        pid = os.getpid()
        bar = tqdm(episodes, desc=f"curveflow: clouds of {reader.root.name} (pid {pid})", leave=False)
        pixels = sum(c["height"] * c["width"] for c in step.cameras)
        decode_frames, step_frames = max(1, DECODE_PIXELS // pixels), max(1, STEP_PIXELS // pixels)
        state_key = step.state_key  # the self filter's joint angles, when the step has one
        if state_key is not None and state_key not in self.columns:
            raise KeyError(
                f"{reader.root}: the depth -> points step's self filter needs '{state_key}', not a column here"
            )
        for ep_idx in bar:
            rows = torch.nonzero(episode == ep_idx).flatten()
            for chunk in rows.split(decode_frames):
                ts = stamps[chunk].tolist()
                depth = reader._query_videos({k: ts for k in self.depth_keys}, int(ep_idx))
                for start in range(0, len(chunk), step_frames):
                    these = chunk[start : start + step_frames]
                    part = {k: v[start : start + step_frames] for k, v in depth.items()}
                    state = None if state_key is None else self.columns[state_key][these]
                    out[these] = step.points_from_depth(part, state=state)
        bar.close()
        logger.info(
            "curveflow: fast reader cached %d clouds of %d points for %s (pid %d)",
            len(out),
            step.num_points,
            reader.root,
            pid,
        )
        return out


def _cache(reader) -> _ReaderCache | None:
    """The reader's cache; None for datasets with media other than this package's depth videos."""
    cache = getattr(reader, "_curveflow_cache", None)
    if cache is False:
        return None
    if cache is None or cache.hf_dataset is not reader.hf_dataset:
        step = _points_step(reader)
        cache = _ReaderCache(reader, step) if step is not None or _media_free(reader) else None
        reader._curveflow_cache = cache if cache is not None else False
    return cache


def _relative(reader, indices: list[int]) -> list[int]:
    mapping = reader._absolute_to_relative_idx
    return indices if mapping is None else [mapping[i] for i in indices]


def fast_get_item(reader, idx) -> dict:
    """LeRobot 0.6.1's ``DatasetReader.get_item`` from memory (module docstring): the same keys, except the
    depth window, replaced by ``observation.points``. Other datasets go to LeRobot's own ``get_item``."""
    from lerobot.configs import DEPTH_METER_UNIT
    from lerobot.datasets.depth_utils import MM_PER_METRE

    c = _cache(reader)
    if c is None:
        return _original(reader, idx)
    idx = int(idx)
    item = {k: col[idx].clone() for k, col in c.columns.items()}
    item.update({k: v[idx] for k, v in c.other.items()})
    ep_idx = item["episode_index"].item()
    abs_idx = item["index"].item()

    query_indices = None
    if reader.delta_indices is not None:
        query_indices, padding = reader._get_query_indices(abs_idx, ep_idx)
        item = {**item, **padding}
        for key, q_idx in query_indices.items():
            if key in reader._meta.video_keys:
                continue
            item[key] = c.columns[key][_relative(reader, q_idx)]

    if c.points is None:  # a media-free dataset: nothing else to add
        pass
    elif query_indices is not None and c.depth_keys[0] in query_indices:
        window = query_indices[c.depth_keys[0]]
        if any(query_indices.get(k) != window for k in c.depth_keys[1:]):
            raise ValueError(f"fast reader: the depth keys {c.depth_keys} have different windows")
        item[c.points_key] = c.points[_relative(reader, window)]
    else:
        item[c.points_key] = c.points[idx].clone()
    video_keys = [k for k in reader._meta.video_keys if k not in c.depth_keys]
    if video_keys:
        current_ts = item["timestamp"].item()
        stamps = reader._get_query_timestamps(current_ts, query_indices)
        frames = reader._query_videos({k: stamps[k] for k in video_keys}, ep_idx)
        item = {**frames, **item}

    if reader._image_transforms is not None:
        for cam in reader._meta.camera_keys:
            if cam in reader._meta.depth_keys or cam not in item:
                continue
            item[cam] = reader._image_transforms(item[cam])
    for key, stored_unit in reader._image_depth_units.items():
        if key in item and stored_unit is not None and stored_unit != reader._depth_output_unit:
            item[key] = (
                item[key] * MM_PER_METRE if stored_unit == DEPTH_METER_UNIT else item[key] / MM_PER_METRE
            )
    item["task"] = reader._meta.tasks.iloc[item["task_index"].item()].name
    return item


def install() -> bool:
    """Replace LeRobot's ``DatasetReader.get_item`` by :func:`fast_get_item`; True when installed."""
    global _original
    if not lerobot_supported("fast reader"):
        return False
    from lerobot.datasets import dataset_reader

    with _lock:
        if _original is None:
            _original = dataset_reader.DatasetReader.get_item
            dataset_reader.DatasetReader.get_item = fast_get_item
    opt_in.mark_installed(__name__)
    return True


def uninstall() -> None:
    """Put LeRobot's ``get_item`` back."""
    global _original
    from lerobot.datasets import dataset_reader

    with _lock:
        if _original is not None:
            dataset_reader.DatasetReader.get_item = _original
            _original = None
    opt_in.mark_uninstalled(__name__)


def installed() -> bool:
    """Whether LeRobot's dataset reader currently answers from memory."""
    from lerobot.datasets import dataset_reader

    return dataset_reader.DatasetReader.get_item is fast_get_item


def install_from_env() -> bool:
    """`install()` when the environment variable ``CURVEFLOW_FAST_READER`` is 1/true/yes/on."""
    if not env_flag(ENV_VAR):
        return False
    return install()
