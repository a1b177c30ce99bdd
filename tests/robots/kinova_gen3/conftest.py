"""Fixtures: connected Kinova Gen3 twins in synchronous mode (one physics period per command)."""

import pytest

from lerobot_curveflow.robots.kinova_gen3 import KinovaGen3, KinovaGen3Config


@pytest.fixture
def make_twin_robot(tmp_path):
    """Factory: ``make_twin_robot(**config overrides)`` -> connected robot, disconnected at teardown."""
    made = []

    def make(**overrides) -> KinovaGen3:
        kwargs = {"twin_realtime": False, "calibration_dir": tmp_path, "watchdog_periods": 3}
        kwargs.update(overrides)
        robot = KinovaGen3(KinovaGen3Config(**kwargs))
        robot.connect()
        made.append(robot)
        return robot

    yield make
    for r in made:  # disconnect() also ends the supervisor of a robot whose connection was lost
        if r.is_connected or r.backend is not None:
            r.disconnect()


@pytest.fixture
def robot(make_twin_robot):
    return make_twin_robot()
