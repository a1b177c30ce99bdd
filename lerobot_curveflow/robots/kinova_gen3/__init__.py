"""Kinova Gen3 7-DoF robot for LeRobot: config (registered as ``kinova_gen3``), adapter, safety, twin.

Importing this package is cheap: MuJoCo, mink and kortex_api are imported only when a backend is built.
"""

from .config_kinova_gen3 import KinovaGen3CameraConfig, KinovaGen3Config
from .kinova_gen3 import KinovaGen3
from .schema import ACTION_KEYS, ACTION_LAYOUT, STATE_KEYS, STATE_LAYOUT

__all__ = [
    "ACTION_KEYS",
    "ACTION_LAYOUT",
    "STATE_KEYS",
    "STATE_LAYOUT",
    "KinovaGen3",
    "KinovaGen3CameraConfig",
    "KinovaGen3Config",
]
