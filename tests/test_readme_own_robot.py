"""The commands of the README's "Your own robot" section parse with LeRobot's own parser (no robot here to run
them): ``lerobot-record``, ``lerobot-train`` and ``lerobot-rollout`` as a user would copy them."""

import re
import shlex
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
CHECKPOINT = Path(__file__).resolve().parent / "policy" / "pinned" / "checkpoint"


def _section_commands() -> dict[str, list[str]]:
    """The section's shell commands by program, placeholders filled, line continuations joined."""
    text = README.read_text()
    section = text.split("## Your own robot", 1)[1].split("What else a dataset can carry", 1)[0]
    commands = {}
    for block in re.findall(r"```bash\n(.*?)```", section, flags=re.S):
        joined = re.sub(r"\\\n\s*", " ", block)
        for line in joined.splitlines():
            line = line.strip().replace("<serial>", "123").replace("<you>", "me")
            if line and not line.startswith("#"):
                words = shlex.split(line)
                while words and "=" in words[0]:  # environment variables before the program
                    words.pop(0)
                assert words[0] not in commands, f"two {words[0]} commands: this test reads one of each"
                commands[words[0]] = words[1:]
    return commands


COMMANDS = _section_commands()


def _parse(config_class, argv, monkeypatch):
    """``argv`` through LeRobot's ``parser.wrap`` (what the console script runs), returning the config."""
    from lerobot.configs import parser

    import lerobot_policy_curveflow  # noqa: F401  (the plugin: --policy.type=curveflow)

    monkeypatch.setattr(sys, "argv", ["lerobot", *argv])

    @parser.wrap()
    def entry(cfg: config_class):
        return cfg

    return entry()


def test_the_section_has_the_four_steps():
    assert {"lerobot-record", "curveflow-camera", "lerobot-train", "lerobot-rollout"} <= set(COMMANDS)


def test_record_command_parses(monkeypatch):
    from lerobot.scripts.lerobot_record import RecordConfig

    cfg = _parse(RecordConfig, COMMANDS["lerobot-record"], monkeypatch)
    camera = cfg.robot.cameras["front"]
    assert camera.use_depth and not camera.use_rgb and (camera.width, camera.height) == (640, 480)
    assert cfg.dataset.push_to_hub is False and cfg.teleop is not None


def test_train_command_parses(monkeypatch):
    from lerobot.configs.train import TrainPipelineConfig

    cfg = _parse(TrainPipelineConfig, COMMANDS["lerobot-train"], monkeypatch)
    assert cfg.policy.type == "curveflow" and cfg.policy.joint_space and cfg.num_workers == 0


def test_rollout_command_parses_and_evaluates_in_episodes(monkeypatch):
    from lerobot.rollout.configs import EpisodicStrategyConfig
    from lerobot.scripts.lerobot_rollout import RolloutConfig

    argv = [
        f"--policy.path={CHECKPOINT}" if a.startswith("--policy.path=") else a
        for a in COMMANDS["lerobot-rollout"]
    ]
    assert len(argv) == len(COMMANDS["lerobot-rollout"]) and any(a.startswith("--policy.path=") for a in argv)
    cfg = _parse(RolloutConfig, argv, monkeypatch)
    assert isinstance(cfg.strategy, EpisodicStrategyConfig) and cfg.policy.type == "curveflow"
    assert cfg.dataset.num_episodes == 10 and cfg.robot.cameras["front"].use_depth
    # LeRobot 0.6.1 refuses a rollout dataset named otherwise, but only once the robot is connected
    # (lerobot/rollout/context.py, build_rollout_context), which the parse does not reach.
    assert cfg.dataset.repo_id.split("/", 1)[-1].startswith("rollout_")


def test_a_broken_command_is_caught(monkeypatch):
    """The parse is a real check: a flag LeRobot does not know fails it (the old ``lerobot-record
    --policy.path`` line did)."""
    from lerobot.scripts.lerobot_record import RecordConfig

    with pytest.raises(SystemExit):
        _parse(RecordConfig, [*COMMANDS["lerobot-record"], f"--policy.path={CHECKPOINT}"], monkeypatch)
