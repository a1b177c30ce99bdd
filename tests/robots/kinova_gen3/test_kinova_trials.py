"""``curveflow-kinova-trials``: trials through LeRobot's robot loop on the twin, with per-stage latency."""

import json
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_curveflow.configuration_curveflow import CurveFlowConfig
from lerobot_curveflow.modeling_curveflow import CurveFlowPolicy
from lerobot_curveflow.robots.kinova_gen3 import KinovaGen3, KinovaGen3Config
from lerobot_curveflow.robots.kinova_gen3.trials import (
    STAGES,
    _traced_graphs,
    _warm_up,
    format_report,
    main,
    run_trials,
)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, tiny_depth_policy):
    """A tiny untrained CurveFlow saved as a checkpoint, its preprocessor built from the robot's camera."""
    root = tmp_path_factory.mktemp("ckpt")
    robot = KinovaGen3(KinovaGen3Config(twin_realtime=False, calibration_dir=root / "calib"))
    policy, pre, post = tiny_depth_policy(robot, root)
    out = root / "pretrained_model"
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return out


def test_synchronous_trials_report_success_and_every_stage(checkpoint):
    report = run_trials(
        policy_path=checkpoint, trials=2, seed=1000, realtime=False, max_seconds=1.0, progress=False
    )
    assert [t["seed"] for t in report["trials"]] == [1000, 1001]
    assert all(t["steps"] == 20 and t["error"] is None for t in report["trials"])  # 1 s at 20 Hz each
    assert report["success_rate"] == 0.0  # untrained: it never puts the part in the bin
    lat = report["latency_ms"]
    assert set(lat) == set(STAGES)
    assert lat["step"]["n"] == lat["observe"]["n"] == lat["send"]["n"] == 40
    assert lat["preprocess"]["n"] == lat["postprocess"]["n"] == 40
    assert lat["chunk"]["n"] == 2 * 5  # a new chunk every n_action_steps = 4 steps
    assert "success 0.0% over 2 trials" in format_report(report)
    assert all(t["final_offset_mm"] > 10.0 for t in report["trials"])  # the cube still on the table
    assert "2 failed trial(s) ended with the object, median" in format_report(report)
    assert report["camera"] == {"width": 160, "height": 120}  # the checkpoint's camera
    assert report["num_inference_steps"] == 2  # the checkpoint's
    assert report["torch_threads"] == torch.get_num_threads() and report["curveflow_version"]
    assert report["started_utc"] <= report["finished_utc"]
    from lerobot_curveflow.provenance import git_commit

    assert report["git_commit"] == git_commit(Path(run_trials.__code__.co_filename).parent)
    one = run_trials(
        policy_path=checkpoint,
        trials=1,
        realtime=False,
        max_seconds=0.2,
        num_inference_steps=1,
        inference_graph="traced",
        progress=False,
    )
    assert one["num_inference_steps"] == 1 and "NFE 1" in format_report(one)
    assert report["inference_graph"] == "eager" and report["solver_step_traced_shapes"] == 0
    assert one["inference_graph"] == "traced"
    assert one["solver_step_traced_shapes"] == 1  # the warm-up traced the one shape the trials sample
    assert "traced solver step" in format_report(one) and "eager solver step" in format_report(report)


def test_the_warm_up_traces_the_solver_step_and_touches_no_queue(checkpoint, caplog):
    config = CurveFlowConfig.from_pretrained(str(checkpoint))
    config.inference_graph = "traced"
    policy = CurveFlowPolicy.from_pretrained(str(checkpoint), config=config).eval()
    policy.reset()
    queues = {k: len(v) for k, v in policy._queues.items()}
    assert _traced_graphs(policy) == 0
    _warm_up(policy)
    assert _traced_graphs(policy) == 1 and {k: len(v) for k, v in policy._queues.items()} == queues
    policy._inference_model().head.cond_dim += 1  # a warm-up that fails is logged; the trials go on
    _warm_up(policy)
    assert "warm-up chunk failed" in caplog.text


def test_real_time_trial_and_the_command(checkpoint, tmp_path, capsys):
    out = tmp_path / "trials.json"
    main(
        ["--policy-path", str(checkpoint), "--trials", "1", "--max-seconds", "0.5", "--output", str(out)]
        + ["--gripper-levels", "1", "0"]
    )
    report = json.loads(out.read_text())
    assert report["realtime"] and len(report["trials"]) == 1
    assert report["gripper_levels"] == [0.0, 1.0]
    assert 1 <= report["trials"][0]["steps"] <= 11  # 0.5 s of 50 ms periods
    assert "| chunk |" in capsys.readouterr().out


def test_a_slow_policy_gets_fewer_steps_in_real_time(checkpoint, monkeypatch):
    """The trial's budget is time on the real-time twin's clock, not a step count."""
    original = CurveFlowPolicy.select_action

    def slow(self, batch, *args, **kwargs):
        time.sleep(0.15)  # three periods at 20 Hz
        return original(self, batch, *args, **kwargs)

    monkeypatch.setattr(CurveFlowPolicy, "select_action", slow)
    report = run_trials(policy_path=checkpoint, trials=1, max_seconds=0.6, progress=False)
    steps = report["trials"][0]["steps"]
    assert 1 <= steps <= 5  # 0.6 s at >= 0.15 s a step (12 at 20 Hz)
    assert report["steps_over_period"] == steps


def test_a_trial_that_raises_is_a_failure_and_the_run_goes_on(checkpoint, monkeypatch):
    calls = []
    original = KinovaGen3.reset_twin

    def flaky(self, **kwargs):
        calls.append(kwargs["seed"])
        if len(calls) == 1:
            raise RuntimeError("injected")
        return original(self, **kwargs)

    monkeypatch.setattr(KinovaGen3, "reset_twin", flaky)
    report = run_trials(policy_path=checkpoint, trials=2, realtime=False, max_seconds=0.2, progress=False)
    first, second = report["trials"]
    assert first["error"] == "RuntimeError: injected" and not first["success"] and first["steps"] == 0
    assert first["final_offset_mm"] is None  # no layout of its own: not the previous trial's end
    assert second["final_offset_mm"] > 10.0
    assert second["error"] is None and second["steps"] == 4
    assert "1 trial(s) ended with an error" in format_report(report)


def test_the_twin_renders_the_checkpoints_camera_size(tmp_path, tiny_depth_policy):
    from lerobot_curveflow.robots.kinova_gen3.config_kinova_gen3 import KinovaGen3CameraConfig
    from lerobot_curveflow.robots.kinova_gen3.trials import check_twin_renders, checkpoint_camera

    camera = KinovaGen3CameraConfig(width=80, height=60)
    robot = KinovaGen3(
        KinovaGen3Config(twin_realtime=False, calibration_dir=tmp_path / "calib", camera=camera)
    )
    policy, pre, post = tiny_depth_policy(robot, tmp_path)
    spec = checkpoint_camera(pre)
    assert (spec["width"], spec["height"]) == (80, 60) and spec["fy"] == pytest.approx(camera.fy)
    assert checkpoint_camera(pre, name="wrist") is None
    check_twin_renders(spec, camera.depth_to_points_spec())  # the twin's own camera: no error
    real = {**spec, "fx": 385.2, "fy": 385.2}  # a RealSense's at this size: the twin cannot stand in for it
    with pytest.raises(ValueError, match="not the twin's at its size"):
        check_twin_renders(real, camera.depth_to_points_spec())
    extrinsic = np.array(spec["extrinsic"])
    extrinsic[0, 3] += 0.05  # the camera 5 cm to the side
    moved = {**spec, "extrinsic": extrinsic.tolist()}
    with pytest.raises(ValueError, match="extrinsics compared"):
        check_twin_renders(moved, camera.depth_to_points_spec())
    out = tmp_path / "pretrained_model"
    for part in (policy, pre, post):
        part.save_pretrained(out)
    report = run_trials(policy_path=out, trials=1, realtime=False, max_seconds=0.2, progress=False)
    assert report["camera"] == {"width": 80, "height": 60}
    assert report["trials"][0]["error"] is None and report["trials"][0]["steps"] == 4
