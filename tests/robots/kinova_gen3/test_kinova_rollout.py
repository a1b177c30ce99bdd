"""The whole Kinova pipeline in simulation through LeRobot's CLIs: collect -> lerobot-train -> lerobot-rollout,
and lerobot-eval on ``--env.type=curveflow_kinova``.

Slow (about 3 minutes on 2 CPU cores): a 2-episode dataset, 2 training steps of a reduced CurveFlow
(random-ish weights are enough for the plumbing), then ``lerobot-rollout --robot.type=kinova_gen3``
drives the real-time twin for 4 seconds.
"""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}
REDUCED = [
    "--policy.state_layout=[position:3,rotation6d:6,scalar:1,scalar:7]",
    "--policy.action_layout=[position:3,rotation6d:6,scalar:1]",
    "--policy.down_dims=[32,64]",
    "--policy.encoder_scalar_dim=16",
    "--policy.encoder_vector_dim=4",
    "--policy.encoder_num_layers=1",
    "--policy.num_points=128",
    "--policy.time_embed_dim=32",
    "--policy.num_inference_steps=2",
]


def run(cmd, log):
    out = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=900)
    log.write_text(out.stdout + out.stderr)
    assert out.returncode == 0, (out.stdout + out.stderr)[-3000:]
    return out.stdout + out.stderr


@pytest.mark.slow
def test_collect_train_rollout_on_the_twin(tmp_path):
    data = tmp_path / "data"
    run(
        [
            sys.executable,
            "-m",
            "lerobot_curveflow.robots.kinova_gen3.collect",
            "--episodes=2",
            f"--root={data}",
        ],
        tmp_path / "collect.log",
    )
    run(
        [
            str(BIN / "lerobot-train"),
            "--policy.type=curveflow",
            "--dataset.repo_id=local/kinova_gen3_sort",
            f"--dataset.root={data}",
            f"--output_dir={tmp_path / 'train'}",
            "--steps=2",
            "--batch_size=2",
            "--save_freq=2",
            "--env_eval_freq=0",
            "--num_workers=0",
            "--wandb.enable=false",
            "--policy.push_to_hub=false",
            "--policy.device=cpu",
            *REDUCED,
        ],
        tmp_path / "train.log",
    )
    ckpt = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "policy_preprocessor.json").is_file()
    assert "curveflow_depth_to_points" in (ckpt / "policy_preprocessor.json").read_text()
    text = run(
        [
            str(BIN / "lerobot-rollout"),
            "--robot.type=kinova_gen3",
            f"--robot.calibration_dir={tmp_path / 'calib'}",
            f"--policy.path={ckpt}",
            "--policy.device=cpu",
            "--duration=4",
            "--fps=20",
            "--play_sounds=false",
            # No return-to-initial-position moves at the end: every counted command is the policy's.
            "--return_to_initial_position=false",
        ],
        tmp_path / "rollout.log",
    )
    assert "Rollout finished" in text
    m = re.search(r"disconnected \(arm stopped\): (\d+) commands sent", text)
    assert m is not None, text[-3000:]
    assert int(m.group(1)) >= 3  # a few policy actions reached the robot (CPU inference is slow)
    # The same checkpoint through lerobot-eval on the twin's task as a gym env.
    run(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={ckpt}",
            "--policy.device=cpu",
            "--env.type=curveflow_kinova",
            "--env.task=sort",
            "--env.episode_length=12",
            "--eval.n_episodes=2",
            "--eval.batch_size=1",
            "--seed=100",
            f"--output_dir={tmp_path / 'eval'}",
        ],
        tmp_path / "eval.log",
    )
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    successes = [s for task in info["per_task"] for s in task["metrics"]["successes"]]
    assert len(successes) == 2  # an untrained policy: the count, not the rate
