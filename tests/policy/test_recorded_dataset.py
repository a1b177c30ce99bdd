"""A dataset recorded the way ``lerobot-record`` writes one (LeRobot's own functions, its default depth encoder,
uint16 millimetres, a joint-space arm, no file of this package) trains through ``lerobot-train``, and its
checkpoint acts through ``select_action`` on live uint16 frames."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_curveflow.configuration_curveflow import CurveFlowConfig

BIN = Path(sys.executable).parent
KEY = "observation.images.front_depth"
TINY = [
    "--policy.device=cpu", "--policy.down_dims=[16,32]", "--policy.horizon=8", "--policy.n_action_steps=4",
    "--policy.drop_n_last_frames=3", "--policy.num_points=64", "--policy.dp3_channels=[16,32]",
    "--policy.dp3_out_channels=16", "--policy.time_embed_dim=16", "--policy.num_inference_steps=2",
]  # fmt: skip
ENV = {"HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "CURVEFLOW_FAST_READER": "1", "PATH": str(BIN)}


def _run(args):
    out = subprocess.run(args, capture_output=True, text=True, env=ENV, timeout=600)
    assert out.returncode == 0, f"{args[0]} exited {out.returncode}:\n{(out.stdout + out.stderr)[-4000:]}"
    return out.stdout + out.stderr


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, make_recorded_dataset, recorded_camera):
    root = tmp_path_factory.mktemp("rec") / "so101_depth"
    make_recorded_dataset(root, episodes=2, frames=14)
    c = recorded_camera
    _run([
        str(BIN / "curveflow-camera"), f"--root={root}", "--fx", str(c["fx"]), "--fy", str(c["fy"]),
        "--cx", str(c["cx"]), "--cy", str(c["cy"]), "--xyz", *map(str, c["xyz"]),
        "--quaternion-xyzw", *map(str, c["quaternion_xyzw"]), "--plane-z", "0.02",
    ])  # fmt: skip
    return root


def _meta(root):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    return LeRobotDatasetMetadata("local/so101_depth", root=root)


def _validate(cfg, root):
    """What lerobot-train builds first: the policy, then its processors."""
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    meta = _meta(root)
    make_policy(cfg, ds_meta=meta)
    return make_pre_post_processors(cfg, dataset_stats=meta.stats)


def test_without_the_preset_the_errors_name_the_flags(recorded, tmp_path, make_recorded_dataset):
    with pytest.raises(ValueError, match=r"--policy.joint_space=true"):
        _validate(CurveFlowConfig(device="cpu"), recorded)  # no layout stored, none given
    with pytest.raises(ValueError, match=r"needs a 'position:3'.*--policy.joint_space=true"):
        _validate(
            CurveFlowConfig(device="cpu", state_layout=["scalar:6"], action_layout=["scalar:6"]), recorded
        )
    bare = tmp_path / "bare"
    make_recorded_dataset(bare, episodes=1, frames=3)
    with pytest.raises(ValueError, match=r"no camera parameters were found.*curveflow-camera --root"):
        _validate(CurveFlowConfig(device="cpu", joint_space=True), bare)


def test_joint_space_preset():
    cfg = CurveFlowConfig(joint_space=True)
    assert cfg.use_canonical is False and cfg.canonical_origin == "base" and cfg.hold_action == "pose"
    assert (
        CurveFlowConfig(joint_space=True, hold_action="zero").hold_action == "zero"
    )  # an explicit choice stays
    with pytest.raises(ValueError, match="does not combine"):
        CurveFlowConfig(joint_space=True, canonical_origin="centroid")


@pytest.fixture(scope="module")
def trained(recorded, tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "run"
    log = _run([
        str(BIN / "lerobot-train"), "--policy.type=curveflow", "--policy.joint_space=true",
        "--dataset.repo_id=local/so101_depth", f"--dataset.root={recorded}", f"--output_dir={out}",
        "--steps=3", "--batch_size=4", "--save_freq=3", "--log_freq=1", "--num_workers=0", "--seed=0",
        "--wandb.enable=false", "--policy.push_to_hub=false", *TINY,
    ])  # fmt: skip
    return out / "checkpoints" / "last" / "pretrained_model", log


def test_lerobot_train_on_the_recorded_dataset(trained):
    ckpt, log = trained
    assert "fast reader cached" in log  # LeRobot's depth datasets are served from memory too
    losses = [float(x) for x in __import__("re").findall(r" loss:([0-9.]+)", log)]
    assert len(losses) == 3 and all(np.isfinite(losses))
    config = json.loads((ckpt / "config.json").read_text())
    assert config["state_layout"] == ["scalar:6"] and config["canonical_origin"] == "base"
    assert config["hold_action"] == "pose" and config["use_canonical"] is False
    pre = json.loads((ckpt / "policy_preprocessor.json").read_text())
    (step,) = [s for s in pre["steps"] if s.get("registry_name") == "curveflow_depth_to_points"]
    assert step["config"]["plane_z"] == 0.02 and step["config"]["cameras"][0]["depth_scale"] == 1e-3


def test_checkpoint_acts_on_live_uint16_frames(trained, recorded_depth):
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.utils import prepare_observation_for_inference

    from lerobot_curveflow.modeling_curveflow import CurveFlowPolicy

    ckpt, _ = trained
    policy = CurveFlowPolicy.from_pretrained(ckpt)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    policy.reset()
    for t in range(5):
        raw = {KEY: recorded_depth(t), "observation.state": np.zeros(6, dtype=np.float32)}
        obs = prepare_observation_for_inference(raw, torch.device("cpu"), task="pick the block")
        assert obs[KEY].dtype == torch.uint16  # LeRobot hands depth over as uint16 millimetres
        action = post(policy.select_action(pre(obs)))
        assert action.shape == (1, 6) and torch.isfinite(action).all()
