"""Opt-in faster loading of depth videos: LeRobot's pyav decoding with the container kept open.

LeRobot 0.6.1 decodes depth-map videos with pyav only, and opens the file, sets up the HEVC decoder (with
FFmpeg's automatic thread count) and seeks on every query. For the small depth frames of this benchmark
that set-up is most of the cost of a 2-frame window (`benchmarks/bench_loading.py` prints the split).
`install()` wraps the `decode_video_frames` that LeRobot's dataset reader calls so that depth queries
reuse one open container per (process, file); every other query goes to LeRobot's function unchanged.
The frames are the same as LeRobot's (decoded forward from the keyframe at or before the window, the
same nearest-frame choice within the tolerance; `tests/data/test_depth_decoding.py` compares them bit
for bit), and the files stay plain LeRobot v3 datasets.

It is off by default (it replaces a LeRobot function at run time). Turn it on for the LeRobot CLIs with
the environment variable ``CURVEFLOW_CACHED_DEPTH_DECODER=1`` (read when the plugin is imported, e.g. by
``lerobot-train``), or call `install()` in your own script. It installs only on the LeRobot version it
was written against (`SUPPORTED_LEROBOT`) and otherwise logs a warning and leaves LeRobot alone.

Containers are keyed by process id, so DataLoader workers (forked after the parent may have opened a
file) each open their own; at most `max_open` files stay open per process (least recently used closed).

DataLoader workers use it with any start method: forked ones inherit it, and spawned ones
(``lerobot-train``'s default) install it again when they unpickle their dataset (``opt_in``), or raise.

Each process logs "curveflow: depth-video queries use the cached depth decoder (pid N)" on its first
depth query, so the training log shows which workers use it.
"""

from __future__ import annotations

import logging
import os
import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch

from lerobot_curveflow.data import opt_in
from lerobot_curveflow.data.opt_in import env_flag, lerobot_supported

logger = logging.getLogger(__name__)

ENV_VAR = "CURVEFLOW_CACHED_DEPTH_DECODER"

_lock = threading.Lock()
_original = None  # LeRobot's decode_video_frames, once install() has replaced it
_announced: set[int] = set()  # processes that have logged their first cached query


class _Containers:
    """LRU of open pyav containers keyed by (pid, path), each with its own lock."""

    def __init__(self, max_open: int):
        self.max_open = max_open
        self._open: OrderedDict[tuple[int, str], tuple[object, threading.Lock]] = OrderedDict()

    def get(self, path: str):
        import av

        key = (os.getpid(), path)
        with _lock:
            if key in self._open:
                self._open.move_to_end(key)
                return self._open[key]
            entry = (av.open(path), threading.Lock())
            self._open[key] = entry
            while len(self._open) > self.max_open:
                (pid, _), (old, _) = self._open.popitem(last=False)
                if pid == os.getpid():
                    old.close()
            return entry

    def drop(self, path: str) -> None:
        with _lock:
            entry = self._open.pop((os.getpid(), path), None)
        if entry is not None:
            entry[0].close()

    def clear(self) -> None:
        with _lock:
            entries, self._open = list(self._open.items()), OrderedDict()
        for (pid, _), (container, _) in entries:
            if pid == os.getpid():
                container.close()


_containers = _Containers(max_open=32)


def decode_depth_frames(video_path: str | Path, timestamps: list[float], tolerance_s: float) -> torch.Tensor:
    """Depth frames (T, 1, H, W) uint16 12-bit codes at `timestamps` (s) of a `gray12le` video.

    Same result as LeRobot's `decode_video_frames_pyav(..., is_depth=True)`; the container stays open.
    Raises LeRobot's `FrameTimestampError` when a timestamp has no frame within `tolerance_s`.
    """
    from lerobot.datasets.video_utils import FrameTimestampError

    path = str(video_path)
    if not timestamps:
        raise ValueError(f"{path}: no timestamps to decode")
    first, last = min(timestamps), max(timestamps)
    container, lock = _containers.get(path)
    with lock:
        try:
            stream = container.streams.video[0]
            # Keyframe at or before the first timestamp, then decode forward. (LeRobot seeks one tick earlier,
            # which in an all-intra video decodes one more frame; the frames chosen below are the same.)
            container.seek(round(first / stream.time_base), backward=True, any_frame=False, stream=stream)
            frames, ts = [], []
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                t = float(frame.pts * stream.time_base)
                frames.append(frame.to_ndarray(format="gray12le"))
                ts.append(t)
                if t >= last:
                    break
        except Exception:
            _containers.drop(path)  # a container in an unknown state is not reused
            raise
    if not frames:
        raise FrameTimestampError(f"No frames could be decoded from {path} in [{first}, {last}] s")
    dist = np.abs(np.asarray(timestamps, dtype=np.float64)[:, None] - np.asarray(ts)[None, :])
    nearest = dist.argmin(axis=1)
    off = dist[np.arange(len(timestamps)), nearest]
    if not (off < tolerance_s).all():
        raise FrameTimestampError(
            f"{path}: timestamps {np.asarray(timestamps)[off >= tolerance_s].tolist()} have no frame within "
            f"{tolerance_s=} s (decoded {ts[0]:.4f}-{ts[-1]:.4f} s)"
        )
    return torch.from_numpy(np.stack([frames[i] for i in nearest])[:, None])


def _decode_video_frames(
    video_path, timestamps, tolerance_s, backend=None, return_uint8=False, is_depth=False
):
    if is_depth:
        if os.getpid() not in _announced:
            _announced.add(os.getpid())
            logger.info("curveflow: depth-video queries use the cached depth decoder (pid %d)", os.getpid())
        return decode_depth_frames(video_path, timestamps, tolerance_s)
    return _original(
        video_path, timestamps, tolerance_s, backend, return_uint8=return_uint8, is_depth=is_depth
    )


def installed() -> bool:
    """Whether LeRobot's dataset reader currently uses the cached depth decoder."""
    from lerobot.datasets import dataset_reader

    return dataset_reader.decode_video_frames is _decode_video_frames


def install(*, max_open: int = 32) -> bool:
    """Make LeRobot's dataset reader decode depth videos with kept-open containers; returns whether it did.

    Does nothing (returns False, with a warning) on another LeRobot version than `SUPPORTED_LEROBOT`.
    """
    global _original
    if not lerobot_supported("cached depth decoder"):
        return False
    from lerobot.datasets import dataset_reader

    _containers.max_open = int(max_open)
    if not installed():
        _original = dataset_reader.decode_video_frames
        dataset_reader.decode_video_frames = _decode_video_frames
    opt_in.mark_installed(__name__, max_open=int(max_open))
    return True


def uninstall() -> None:
    """Restore LeRobot's own decoder and close the open containers."""
    from lerobot.datasets import dataset_reader

    if installed():
        dataset_reader.decode_video_frames = _original
    opt_in.mark_uninstalled(__name__)
    _containers.clear()


def install_from_env() -> bool:
    """`install()` when the environment variable CURVEFLOW_CACHED_DEPTH_DECODER is 1/true/yes/on."""
    if not env_flag(ENV_VAR):
        return False
    return install()
