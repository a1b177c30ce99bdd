"""The frame-stability benchmark's statistics on rotations with known angles, and its Kinova frames."""

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import torch

SCRIPT = Path(__file__).parents[2] / "benchmarks" / "frame_stability.py"


def _load():
    spec = importlib.util.spec_from_file_location("frame_stability", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


fs = _load()


def _yaws(degrees):
    a = torch.deg2rad(torch.tensor(degrees, dtype=torch.float64))
    r = torch.zeros(len(degrees), 3, 3, dtype=torch.float64)
    r[:, 0, 0], r[:, 0, 1], r[:, 1, 0], r[:, 1, 1], r[:, 2, 2] = a.cos(), -a.sin(), a.sin(), a.cos(), 1.0
    return r


def test_steps_and_drift_are_the_angles_turned():
    # One episode turning 2 degrees a step for 10 steps, then back by 30 in one step; another standing still.
    turning = _yaws([2.0 * i for i in range(11)] + [-10.0])
    still = _yaws([40.0] * 5)
    out = fs.stats([turning, still])
    assert out["max"] == pytest.approx(30.0)
    assert out["median"] == pytest.approx(2.0)
    # Drift: the largest angle from the episode's first frame (20 and 0), the median over the episodes.
    assert out["drift"] == pytest.approx(10.0)
    assert out["gravity"] == pytest.approx(0.0, abs=1e-6)


def test_kinova_frames_are_yaws_about_gravity_at_their_origin():
    rng = np.random.default_rng(0)
    episode = {
        "points": rng.normal(size=(6, 64, 3)),
        "state": np.concatenate(
            [rng.normal(size=(6, 3)), np.tile([1.0, 0, 0, 0, 1.0, 0], (6, 1)), rng.normal(size=(6, 8))],
            axis=1,
        ),
    }
    for name, cfg in fs.KINOVA_CONFIGS.items():
        r = fs.frames_of(fs.encoder_for(cfg, 0, fs.KINOVA_LAYOUT), episode)
        assert r.shape == (5, 3, 3), name
        torch.testing.assert_close(
            r[:, :, 2], torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(5, 3)
        )
    # The gripper's yaw: the state's rotation6d is the identity in every frame, so the frame is too.
    gripper = fs.frames_of(
        fs.encoder_for(fs.KINOVA_CONFIGS["so2, tool, state (the gripper's yaw)"], 0, fs.KINOVA_LAYOUT),
        episode,
    )
    torch.testing.assert_close(gripper, torch.eye(3, dtype=torch.float64).expand(5, 3, 3))
    assert math.isclose(fs.stats([gripper])["drift"], 0.0, abs_tol=1e-6)
