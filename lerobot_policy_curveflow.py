"""Entry module that LeRobot's ``register_third_party_plugins()`` imports by distribution name."""

import lerobot_curveflow  # noqa: F401
