"""LeRobot's default video decoder is chosen in one line: pyav where torchcodec cannot be loaded."""

import dataclasses
import importlib
import importlib.util
import logging
import sys
import types

import pytest

from lerobot_curveflow.data import video_backend

# What torchcodec raises without FFmpeg's shared libraries (shortened; the real one is ~100 lines).
LOADING_ERROR = RuntimeError(
    "Could not load libtorchcodec. Likely causes:\n  1. FFmpeg is not properly installed\n"
    "[start of libtorchcodec loading traceback]\nFFmpeg version 8:\nTraceback (most recent call last):\n"
    '  File "torch/_ops.py", line 1503, in load_library\n'
    "OSError: libavutil.so.60: cannot open shared object file: No such file or directory\n"
    "[end of libtorchcodec loading traceback]."
)


@pytest.fixture
def torchcodec(monkeypatch):
    """Set ``torchcodec.error`` to what importing torchcodec raises (None: it loads); counts the tries."""
    state = types.SimpleNamespace(error=None, tries=0)
    real_import, real_find_spec = importlib.import_module, importlib.util.find_spec

    def import_module(name, *args, **kwargs):
        if name != "torchcodec":
            return real_import(name, *args, **kwargs)
        state.tries += 1
        if state.error is not None:
            raise state.error
        return types.ModuleType("torchcodec")

    def find_spec(name, *args, **kwargs):
        return object() if name == "torchcodec" else real_find_spec(name, *args, **kwargs)

    monkeypatch.setattr(importlib, "import_module", import_module)
    monkeypatch.setattr(importlib.util, "find_spec", find_spec)
    video_backend._choose.cache_clear()
    yield state
    video_backend._choose.cache_clear()  # the next test (and LeRobot) probe the real torchcodec again


def _lerobot_choices() -> dict[str, str]:
    """The default backend of each place in LeRobot that picks one."""
    from lerobot.configs.default import DatasetConfig
    from lerobot.datasets import lerobot_dataset, video_utils
    from lerobot.utils import import_utils

    (field,) = [f for f in dataclasses.fields(DatasetConfig) if f.name == "video_backend"]
    return {
        "import_utils": import_utils.get_safe_default_video_backend(),
        "video_utils": video_utils.get_safe_default_video_backend(),
        "lerobot_dataset": lerobot_dataset.get_safe_default_video_backend(),
        "DatasetConfig()": DatasetConfig(repo_id="x").video_backend,
        "DatasetConfig field (draccus)": field.default_factory(),
    }


def test_torchcodec_that_cannot_load_gives_pyav_in_one_line(torchcodec, caplog, capsys):
    assert video_backend.install()  # done on plugin import already; again is a no-op
    torchcodec.error = LOADING_ERROR
    with caplog.at_level(logging.DEBUG):
        choices = _lerobot_choices()
    assert set(choices.values()) == {"pyav"}, choices
    assert torchcodec.tries == 1  # tried once per process, not on every call
    records = [r for r in caplog.records if r.levelno >= logging.INFO]
    assert len(records) == 1, [r.getMessage() for r in records]
    message = records[0].getMessage()
    assert "\n" not in message and "Traceback" not in message
    assert "pyav" in message and "libavutil.so.60 not found" in message
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err


def test_torchcodec_that_loads_stays_the_default(torchcodec, caplog):
    video_backend.install()
    with caplog.at_level(logging.INFO):
        choices = _lerobot_choices()
    assert set(choices.values()) == {"torchcodec"}, choices
    assert not [r for r in caplog.records if r.name.startswith(("lerobot", "curveflow"))]


def test_install_reaches_references_taken_before_it(monkeypatch):
    """A module global and a dataclass default factory that hold LeRobot's function are replaced."""
    from lerobot.utils import import_utils

    def original() -> str:
        return "torchcodec"

    @dataclasses.dataclass
    class Config:
        video_backend: str = dataclasses.field(default_factory=original)

    holder = types.ModuleType("lerobot._curveflow_test_holder")
    holder.get_safe_default_video_backend = original
    Config.__module__ = holder.__name__
    holder.Config = Config
    monkeypatch.setitem(sys.modules, holder.__name__, holder)
    monkeypatch.setattr(import_utils, "get_safe_default_video_backend", original)
    assert video_backend.install()
    assert import_utils.get_safe_default_video_backend is video_backend.default_video_backend
    assert holder.get_safe_default_video_backend is video_backend.default_video_backend
    (field,) = dataclasses.fields(Config)
    assert field.default_factory is video_backend.default_video_backend
    monkeypatch.setattr(video_backend, "_choose", lambda: "pyav")
    assert Config().video_backend == "pyav"


def test_other_lerobot_versions_keep_their_own_choice(monkeypatch):
    """On a LeRobot version it was not written against, install() leaves LeRobot's function in place."""
    from importlib import metadata

    from lerobot.utils import import_utils

    def original() -> str:
        return "torchcodec"

    monkeypatch.setattr(import_utils, "get_safe_default_video_backend", original)
    monkeypatch.setattr(metadata, "version", lambda name: "9.9.9" if name == "lerobot" else "0")
    assert video_backend.install() is False
    assert import_utils.get_safe_default_video_backend is original
