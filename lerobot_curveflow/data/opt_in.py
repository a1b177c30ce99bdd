"""What the opt-in LeRobot speed-ups of this package share: the switch, the version guard, the worker hand-over.

Each speed-up (``depth_decoding``, ``fast_reader``) replaces one LeRobot function at run time, only on the
LeRobot version it was written against, and only when its environment variable is set (read on plugin
import, e.g. by ``lerobot-train``) or its ``install()`` is called.

DataLoader workers. A forked worker inherits the replaced functions. A spawned one (``lerobot-train``'s
default start method) starts a fresh interpreter that imports neither LeRobot's plugins nor this package:
it would read with LeRobot's own functions. So while a speed-up is installed, a pickled LeRobot
``DatasetReader`` (what a spawned worker receives inside its dataset) carries a small object whose
unpickling imports this package and installs the same speed-ups, with the same arguments, before the
reader is used; a speed-up that cannot be installed there raises in the worker instead of falling back.
The fast reader's per-process cache is not pickled (each worker builds its own). A reader pickled while a
speed-up is on needs this package to be loaded, and installs the speed-up in the process that loads it.
"""

from __future__ import annotations

import importlib
import logging
import os
import threading
from importlib.metadata import version

logger = logging.getLogger(__name__)

SUPPORTED_LEROBOT = "0.6.1"
STATE_KEY = "_curveflow_speedups"  # key of the hand-over object in a pickled DatasetReader's state
_PER_PROCESS = ("_curveflow_cache",)  # reader attributes of the speed-ups that stay in their process

_lock = threading.Lock()
_installed: dict[
    str, dict
] = {}  # module of each installed speed-up -> the keyword arguments of its install()


def env_flag(name: str) -> bool:
    """Whether the environment variable ``name`` is 1/true/yes/on."""
    return os.environ.get(name, "").strip().lower() in ("1", "true", "yes", "on")


def lerobot_supported(what: str) -> bool:
    """True on ``SUPPORTED_LEROBOT``; otherwise logs that ``what`` is not installed and returns False."""
    have = version("lerobot")
    if have != SUPPORTED_LEROBOT:
        logger.warning(
            "curveflow: %s written for lerobot==%s, found %s; not installed", what, SUPPORTED_LEROBOT, have
        )
        return False
    return True


def installed_speedups() -> dict[str, dict]:
    """The speed-ups installed in this process: module name -> keyword arguments of its ``install()``."""
    with _lock:
        return {k: dict(v) for k, v in _installed.items()}


def mark_installed(module: str, **install_kwargs) -> None:
    """Record that ``module``'s speed-up is installed (``module.install(**install_kwargs)`` redoes it)."""
    from lerobot.datasets import dataset_reader

    with _lock:
        _installed[module] = dict(install_kwargs)
        dataset_reader.DatasetReader.__getstate__ = _reader_getstate
        dataset_reader.DatasetReader.__setstate__ = _reader_setstate


def mark_uninstalled(module: str) -> None:
    """Forget ``module``'s speed-up; with none left, readers pickle as LeRobot's do."""
    from lerobot.datasets import dataset_reader

    with _lock:
        _installed.pop(module, None)
        cls = dataset_reader.DatasetReader
        if not _installed and cls.__dict__.get("__getstate__") is _reader_getstate:
            del cls.__getstate__
        if not _installed and cls.__dict__.get("__setstate__") is _reader_setstate:
            del cls.__setstate__


def _reader_getstate(reader) -> dict:
    """``DatasetReader.__getstate__`` while a speed-up is installed: LeRobot's state plus the hand-over."""
    state = {k: v for k, v in reader.__dict__.items() if k != STATE_KEY and k not in _PER_PROCESS}
    speedups = installed_speedups()
    # First in the state: unpickled (and so installed) before the reader's own attributes.
    return {STATE_KEY: _SpeedupsForWorker(speedups), **state} if speedups else state


def _reader_setstate(reader, state: dict) -> None:
    """``DatasetReader.__setstate__`` while a speed-up is installed: the hand-over is not kept as an attribute."""
    reader.__dict__.update({k: v for k, v in state.items() if k != STATE_KEY})


class _SpeedupsForWorker:
    """Pickles as a call that installs the recorded speed-ups in the unpickling process."""

    def __init__(self, speedups: dict[str, dict]):
        self.speedups = speedups

    def __reduce__(self):
        return install_in_this_process, (self.speedups,)


def install_in_this_process(speedups: dict[str, dict]) -> None:
    """Install each recorded speed-up here (a DataLoader worker unpickling its dataset); raises when one
    cannot be installed, so that a worker never reads silently with LeRobot's own functions."""
    for module, kwargs in speedups.items():
        if not importlib.import_module(module).install(**kwargs):
            raise RuntimeError(
                f"curveflow: {module} is installed in the process that made this DataLoader worker, but "
                f"could not be installed in the worker (pid {os.getpid()}); see the warning above"
            )
