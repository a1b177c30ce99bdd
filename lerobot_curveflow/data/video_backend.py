"""LeRobot's default video decoder, chosen without a traceback: pyav where torchcodec cannot be loaded.

LeRobot's ``get_safe_default_video_backend`` imports torchcodec on every call and, where torchcodec is
installed but cannot load (no FFmpeg 4-8 shared libraries on the machine), logs torchcodec's whole loading
error, about a hundred lines of tracebacks, before it falls back to pyav. The collector, ``lerobot-train``
(twice, while it parses its config) and anything that creates a ``LeRobotDataset`` start that way.

``install()`` (called on plugin import) puts :func:`default_video_backend` in its place, in LeRobot's module
and wherever LeRobot has already taken a reference to it (module globals, dataclass default factories such
as ``DatasetConfig.video_backend``). It makes the same choice, "torchcodec" where it loads and "pyav"
otherwise, tries the import once per process, and says why it chose pyav in one log line.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import importlib.util
import logging
import re
import sys

logger = logging.getLogger(__name__)

_MISSING_LIBRARY = re.compile(r"(\S+\.so[.\d]*): cannot open shared object file")


def _short_reason(error: BaseException) -> str:
    """One line out of torchcodec's loading error (the first missing shared library, if that is why)."""
    text = str(error)
    missing = _MISSING_LIBRARY.search(text)
    if missing:
        return f"{missing.group(1)} not found: FFmpeg's shared libraries are missing"
    first = next((line.strip() for line in text.splitlines() if line.strip()), type(error).__name__)
    return first[:160]


def _torchcodec_error() -> str | None:
    """Why torchcodec cannot be used in this process (one line), or None when it loads."""
    if importlib.util.find_spec("torchcodec") is None:
        return "torchcodec is not installed"
    try:
        importlib.import_module("torchcodec")
    except (ImportError, OSError, RuntimeError) as e:
        return _short_reason(e)
    return None


@functools.cache
def _choose() -> str:
    error = _torchcodec_error()
    if error is None:
        return "torchcodec"
    logger.warning("curveflow: videos are decoded with pyav (%s)", error)
    return "pyav"


def default_video_backend() -> str:
    """LeRobot's default decoder choice: "torchcodec" where it loads, else "pyav" (tried and logged once)."""
    return _choose()


def _replace_in_dataclass(cls: type, old, new) -> bool:
    """Point ``cls``'s default factories that are ``old`` at ``new`` (the field and its ``__init__``)."""
    replaced = False
    for f in dataclasses.fields(cls):
        if f.default_factory is old:
            f.default_factory = new
            replaced = True
    for cell in getattr(cls.__init__, "__closure__", None) or ():
        if cell.cell_contents is old:
            cell.cell_contents = new
            replaced = True
    return replaced


def install() -> bool:
    """Make :func:`default_video_backend` LeRobot's default choice; False on another LeRobot version than the
    one it was written against (``opt_in.SUPPORTED_LEROBOT``: LeRobot's own choice is left alone, quietly) or
    where LeRobot has no such function."""
    from importlib.metadata import PackageNotFoundError, version

    from lerobot_curveflow.data.opt_in import SUPPORTED_LEROBOT

    try:
        if version("lerobot") != SUPPORTED_LEROBOT:
            return False
        from lerobot.utils import import_utils
    except (ImportError, PackageNotFoundError):
        return False
    old = getattr(import_utils, "get_safe_default_video_backend", None)
    if old is None:
        return False
    if old is default_video_backend:
        return True
    for name, module in list(sys.modules.items()):
        if module is None or not (name == "lerobot" or name.startswith("lerobot.")):
            continue
        for attr, value in list(vars(module).items()):
            if value is old:
                setattr(module, attr, default_video_backend)
            elif (
                isinstance(value, type)
                and dataclasses.is_dataclass(value)
                and getattr(value, "__module__", None) == name
            ):
                _replace_in_dataclass(value, old, default_video_backend)
    return True
