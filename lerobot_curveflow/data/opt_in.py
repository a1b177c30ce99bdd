"""What the opt-in LeRobot speed-ups of this package share: the switch, the version guard, the worker warning.

Each speed-up (``depth_decoding``, ``fast_reader``) replaces one LeRobot function at run time, only on the
LeRobot version it was written against, and only when its environment variable is set (read on plugin
import, e.g. by ``lerobot-train``).
"""

from __future__ import annotations

import logging
import os
import sys
from importlib.metadata import version

logger = logging.getLogger(__name__)

SUPPORTED_LEROBOT = "0.6.1"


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


def warn_if_spawned_workers(env_var: str, what: str) -> None:
    """lerobot-train spawns DataLoader workers by default, and a spawned worker does not import plugins."""
    argv = " ".join(sys.argv)
    if (
        "lerobot-train" in argv
        and "--num_workers=0" not in argv
        and "multiprocessing_context=fork" not in argv
    ):
        logger.warning(
            "curveflow: %s=1, but lerobot-train's DataLoader workers are spawned by default and a spawned "
            "worker does not load the %s; add --dataloader_multiprocessing_context=fork (or --num_workers=0)",
            env_var,
            what,
        )
