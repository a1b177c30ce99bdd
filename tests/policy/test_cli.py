"""CurveFlow through LeRobot's own CLIs, as subprocesses: lerobot-train (and --resume), lerobot-eval.

These need no plugin flag: LeRobot's plugin discovery imports the installed `lerobot_policy_curveflow`.
"""

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent
TINY_POLICY = [
    "--policy.device=cpu",
    "--policy.down_dims=[16,32]",
    "--policy.horizon=8",
    "--policy.n_action_steps=4",
    "--policy.drop_n_last_frames=3",
    "--policy.encoder_scalar_dim=16",
    "--policy.encoder_vector_dim=4",
    "--policy.encoder_num_layers=1",
    "--policy.num_points=64",
    "--policy.time_embed_dim=16",
    "--policy.num_inference_steps=2",
]


def _run(args, *, check=True, timeout=600, env=None):
    """Run a CLI in its own process group (so a timeout also ends any child ranks)."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1", **(env or {})}
    proc = subprocess.Popen(
        args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, start_new_session=True
    )
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
        pytest.fail(f"{args[0]} timed out after {timeout} s:\n{out[-4000:]}")
    if check and proc.returncode != 0:
        pytest.fail(f"{args[0]} exited {proc.returncode}:\n{out[-4000:]}")
    return proc.returncode, out


def _losses(log: str) -> dict[int, str]:
    return {int(m.group(1)): m.group(2) for m in re.finditer(r"step:(\d+) .*? loss:([0-9.]+)", log)}


def _train_cmd(root, out, *extra):
    return [
        str(BIN / "lerobot-train"),
        "--policy.type=curveflow",
        "--dataset.repo_id=local/tiny_push",
        f"--dataset.root={root}",
        f"--output_dir={out}",
        "--steps=4",
        "--batch_size=4",
        "--save_freq=2",
        "--log_freq=1",
        "--num_workers=0",
        "--seed=0",
        "--wandb.enable=false",
        *TINY_POLICY,
        *extra,
    ]


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory, make_tiny_dataset):
    root = tmp_path_factory.mktemp("data") / "tiny_push"
    make_tiny_dataset(root, task="push", episodes=2, max_steps=12, num_points=64, image_size=64)
    return root


@pytest.fixture(scope="module")
def trained(tiny_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "run"
    _, log = _run(_train_cmd(tiny_dataset, out, "--policy.push_to_hub=false"))
    return out, log


def test_lerobot_train_writes_checkpoints_with_card_and_processors(trained):
    out, log = trained
    assert set(_losses(log)) == {1, 2, 3, 4}
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    names = {p.name for p in ckpt.iterdir()}
    assert {"config.json", "model.safetensors", "README.md", "policy_preprocessor.json"} <= names
    pre = json.loads((ckpt / "policy_preprocessor.json").read_text())
    steps = [s.get("registry_name") for s in pre["steps"]]
    assert "curveflow_depth_to_points" in steps and "curveflow_normalizer" in steps
    assert "local/tiny_push" in (ckpt / "README.md").read_text()


def test_resume_matches_an_uninterrupted_run(trained, tmp_path):
    out, log = trained
    resumed = tmp_path / "resumed"
    (resumed / "checkpoints").mkdir(parents=True)
    shutil.copytree(out / "checkpoints" / "000002", resumed / "checkpoints" / "000002")
    (resumed / "checkpoints" / "last").symlink_to("000002")
    config = resumed / "checkpoints" / "000002" / "pretrained_model" / "train_config.json"
    _, log2 = _run([str(BIN / "lerobot-train"), f"--config_path={config}", "--resume=true",
                    f"--output_dir={resumed}"])  # fmt: skip
    first, second = _losses(log), _losses(log2)
    assert set(second) == {3, 4}, log2[-2000:]
    assert {k: first[k] for k in (3, 4)} == second
    a = (out / "checkpoints" / "000004" / "pretrained_model" / "model.safetensors").read_bytes()
    b = (resumed / "checkpoints" / "000004" / "pretrained_model" / "model.safetensors").read_bytes()
    assert a == b


def test_cached_depth_decoder_in_forked_workers_trains_identically(trained, tiny_dataset, tmp_path):
    """CURVEFLOW_CACHED_DEPTH_DECODER=1 with forked DataLoader workers: both workers use it, same losses."""
    _, log = trained
    cmd = [
        a
        for a in _train_cmd(tiny_dataset, tmp_path / "cached", "--policy.push_to_hub=false")
        if a != "--num_workers=0"
    ]
    _, log2 = _run(
        [*cmd, "--num_workers=2", "--dataloader_multiprocessing_context=fork"],
        env={"CURVEFLOW_CACHED_DEPTH_DECODER": "1"},
    )
    assert len(set(re.findall(r"cached depth decoder \(pid (\d+)\)", log2))) == 2, log2[-2000:]
    assert _losses(log2) == _losses(log)


def test_offline_push_fails_clearly_and_keeps_the_checkpoint(tiny_dataset, tmp_path):
    out = tmp_path / "push"
    code, log = _run(
        _train_cmd(
            tiny_dataset, out, "--steps=2", "--policy.push_to_hub=true", "--policy.repo_id=user/curveflow"
        ),
        check=False,
    )
    assert code != 0
    assert "Hub is offline" in log and "curveflow-push --checkpoint" in log
    assert (out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()


def test_lerobot_eval_two_episodes(trained, tmp_path):
    out, _ = trained
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    _run([
        str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", "--env.type=curveflow_fetch", "--env.task=push",
        "--env.num_points=64", "--env.image_size=64", "--env.render_size=64",
        "--eval.n_episodes=2", "--eval.batch_size=1", f"--output_dir={tmp_path}", "--policy.device=cpu",
    ])  # fmt: skip
    info = json.loads((tmp_path / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2 and 0.0 <= info["overall"]["pc_success"] <= 100.0
    assert list(tmp_path.rglob("*.mp4")), "lerobot-eval wrote no video"


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.mark.slow
def test_two_cpu_processes_with_accelerate(tiny_dataset, tmp_path):
    """Multi-process training as LeRobot documents it (accelerate launch ... lerobot-train), on 2 CPU ranks."""
    cmd = [
        str(BIN / "accelerate"), "launch", "--multi_gpu", "--num_processes=2", "--num_machines=1",
        f"--main_process_port={_free_port()}",
        "--mixed_precision=no", "--dynamo_backend=no", str(BIN / "lerobot-train"),
        *_train_cmd(tiny_dataset, tmp_path / "ddp", "--steps=2", "--batch_size=2", "--policy.push_to_hub=false")[1:],
    ]  # fmt: skip
    _, log = _run(cmd, timeout=300)
    assert "Effective batch size: 2 x 2 = 4" in log
    assert set(_losses(log)) == {1, 2}
    assert (tmp_path / "ddp" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()
