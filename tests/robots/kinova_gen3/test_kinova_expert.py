"""The twin's sorting task: layout sampling, success predicate, and the scripted expert solving it."""

import math

import numpy as np
import pytest

from lerobot_curveflow.robots.kinova_gen3.collect import run_expert_episode
from lerobot_curveflow.robots.kinova_gen3.expert import grasp_yaw
from lerobot_curveflow.robots.kinova_gen3.safety import axis_angle_matrix
from lerobot_curveflow.robots.kinova_gen3.task import part_in_bin, sample_layout
from lerobot_curveflow.robots.kinova_gen3.twin_model import BIN_HEIGHT, BIN_INNER_HALF, PART_HALF


def test_layouts_are_reproducible_and_apart():
    a = sample_layout(np.random.default_rng(3))
    b = sample_layout(np.random.default_rng(3))
    np.testing.assert_array_equal(a.part_position, b.part_position)
    for seed in range(50):
        lay = sample_layout(np.random.default_rng(seed))
        assert lay.part_position[1] < 0 < lay.bin_position[1]
        assert not part_in_bin(part_position=lay.part_position, bin_position=lay.bin_position)


def test_part_in_bin_boundaries():
    bin_ = np.array([0.5, 0.2, 0.0])
    inner = BIN_INNER_HALF - PART_HALF
    assert part_in_bin(part_position=bin_ + [inner, -inner, 0.03], bin_position=bin_)
    assert not part_in_bin(part_position=bin_ + [inner + 0.01, 0.0, 0.03], bin_position=bin_)
    assert not part_in_bin(part_position=bin_ + [0.0, 0.0, BIN_HEIGHT + 0.001], bin_position=bin_)


@pytest.mark.parametrize("yaw_deg", [-44.0, -10.0, 0.0, 30.0, 44.0])
def test_grasp_yaw_folds_cube_symmetry(yaw_deg):
    for k in range(-2, 3):
        rot = axis_angle_matrix(np.array([0.0, 0.0, 1.0]), math.radians(yaw_deg + 90 * k))
        assert grasp_yaw(rot) == pytest.approx(math.radians(yaw_deg), abs=1e-9)


def test_expert_puts_the_part_in_the_bin(robot):
    frames = []
    ok = run_expert_episode(robot, seed=11, max_steps=300, on_frame=lambda o, s, e: frames.append(s))
    assert ok
    assert robot.backend.is_success()
    assert 50 < len(frames) < 300
    # Every recorded action is what the safety layer let through: no clamp was needed by the expert.
    assert not robot.last_clamps
