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
    # Three episodes: 2 degrees a step for 10 steps then back by 30 in one step (drift 20), standing still
    # (drift 0), and 4 degrees once (drift 4): the median drift is 4 (the mean would be 8).
    turning = _yaws([2.0 * i for i in range(11)] + [-10.0])
    still = _yaws([40.0] * 5)
    once = _yaws([10.0, 14.0])
    out = fs.stats([turning, still, once])
    assert out["max"] == pytest.approx(30.0)
    # per-step changes: ten of 2, one of 30, four of 0 and one of 4 -> median 2, p90 between 4 and 30
    assert out["median"] == pytest.approx(2.0)
    assert out["p90"] == pytest.approx(float(np.quantile([2.0] * 10 + [30.0] + [0.0] * 4 + [4.0], 0.9)))
    assert out["drift"] == pytest.approx(4.0)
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
    # The gripper's yaw: the frame follows the state's rotation6d (turned 30 degrees about z here).
    turned = dict(episode, state=episode["state"].copy())
    c, s30 = math.cos(math.radians(30)), math.sin(math.radians(30))
    turned["state"][:, 3:9] = [c, s30, 0.0, -s30, c, 0.0]
    gripper_cfg = fs.KINOVA_CONFIGS["so2, tool, state (the gripper's yaw)"]
    gripper = fs.frames_of(fs.encoder_for(gripper_cfg, 0, fs.KINOVA_LAYOUT), turned)
    torch.testing.assert_close(gripper, _yaws([30.0] * 5))
    assert math.isclose(fs.stats([gripper])["drift"], 0.0, abs_tol=1e-6)


def test_kinova_base_frame_stays_when_only_the_tool_moves():
    # A still scene and a tool moving across it: the frame about the base does not turn, the one at the tool
    # does (its origin moves), which is what the benchmark's drift column tells apart.
    rng = np.random.default_rng(1)
    scene = rng.uniform(-0.3, 0.3, size=(64, 3)) + [0.5, 0.0, 0.0]
    tool = np.linspace([0.3, -0.3, 0.2], [0.7, 0.3, 0.2], 8)
    state = np.concatenate([tool, np.tile([1.0, 0, 0, 0, 1.0, 0], (8, 1)), np.zeros((8, 8))], axis=1)
    episode = {"points": np.repeat(scene[None], 8, axis=0), "state": state}
    base = fs.stats(
        [
            fs.frames_of(
                fs.encoder_for(
                    fs.KINOVA_CONFIGS["so2, robot base, pointnet, latest frame"], 0, fs.KINOVA_LAYOUT
                ),
                episode,
            )
        ]
    )
    at_tool = fs.stats(
        [
            fs.frames_of(
                fs.encoder_for(
                    fs.KINOVA_CONFIGS["so2, tool, pointnet, latest frame: cf_vn"], 0, fs.KINOVA_LAYOUT
                ),
                episode,
            )
        ]
    )
    assert base["drift"] == pytest.approx(0.0, abs=1e-6)
    assert at_tool["drift"] > 1.0


def test_a_dataset_is_read_with_its_own_state_layout_and_only_the_kinova_twins(tmp_path):
    import json

    (tmp_path / "fetch" / "meta").mkdir(parents=True)
    fetch = ["position:3", "position:3", "scalar:2"]
    (tmp_path / "fetch" / "meta" / "curveflow_pointcloud.json").write_text(
        json.dumps({"state_layout": fetch})
    )
    with pytest.raises(SystemExit, match="not the Kinova twin's"):
        fs.main(["--dataset", str(tmp_path / "fetch")])
    (tmp_path / "other" / "meta").mkdir(parents=True)
    with pytest.raises(SystemExit, match="no state layout"):
        fs.main(["--dataset", str(tmp_path / "other")])
