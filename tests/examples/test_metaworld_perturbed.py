"""The perturbed-frame evaluation of Meta-World checkpoints: which frames a policy plans from, the table."""

import importlib.util
import json
import sys
import types
from pathlib import Path

import pytest
import torch

from lerobot_curveflow.constants import OBS_POINTS, OBS_STATE
from lerobot_curveflow.modeling_curveflow import CurveFlowPolicy

SCRIPT = Path(__file__).parents[2] / "examples" / "metaworld_perturbed.py"


def _load():
    spec = importlib.util.spec_from_file_location("metaworld_perturbed", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


perturbed = _load()


def test_the_frames_a_policy_plans_from():
    # Window of two, replanning every 4: frame 0 twice, then (3, 4), (7, 8), ...
    frames = perturbed.planned_frames(n_obs_steps=2, n_action_steps=4, length=12)
    assert frames == {0, 3, 4, 7, 8}
    assert perturbed.sees_phase(n_obs_steps=2, n_action_steps=4, phase=0)
    assert perturbed.sees_phase(n_obs_steps=2, n_action_steps=4, phase=1)
    # One frame at even steps never sees the odd ones; replanning every 3 it does.
    assert perturbed.sees_phase(n_obs_steps=1, n_action_steps=4, phase=0)
    assert not perturbed.sees_phase(n_obs_steps=1, n_action_steps=4, phase=1)
    assert perturbed.sees_phase(n_obs_steps=1, n_action_steps=3, phase=1)


@pytest.mark.parametrize(("m", "a"), [(2, 4), (1, 4), (2, 8), (1, 3), (3, 4)])
def test_the_planned_frames_are_those_select_action_plans_from(m, a):
    """The policy's own queueing (its chunk prediction stubbed to record the window) against the model."""
    policy = CurveFlowPolicy.__new__(CurveFlowPolicy)
    torch.nn.Module.__init__(policy)
    policy.config = types.SimpleNamespace(n_obs_steps=m, n_action_steps=a, horizon=16)
    policy.reset()
    seen = set()

    def chunk(self, batch, noise=None, generator=None):
        seen.update(int(frame[0, 0, 0]) for frame in self._queues[OBS_POINTS])
        return torch.zeros(1, 16, 4)

    policy.predict_action_chunk = types.MethodType(chunk, policy)
    for step in range(40):  # the env's step index of the frame handed in
        policy.select_action({OBS_POINTS: torch.full((1, 5, 3), float(step)), OBS_STATE: torch.zeros(1, 9)})
    assert seen == perturbed.planned_frames(n_obs_steps=m, n_action_steps=a, length=40)


def _run(root: Path, name: str, *, n_obs_steps: int, clean: list[bool], n_action_steps: int = 4) -> Path:
    run = root / "lever-pull" / name
    model = run / "train" / "checkpoints" / "000300" / "pretrained_model"
    model.mkdir(parents=True)
    config = {"n_obs_steps": n_obs_steps, "n_action_steps": n_action_steps}
    (model / "config.json").write_text(json.dumps(config))
    (run / "eval_000300").mkdir()
    info = {"per_task": [{"metrics": {"successes": clean}}]}
    (run / "eval_000300" / "eval_info.json").write_text(json.dumps(info))
    (run / "train_done.json").write_text("{}")
    return run


def _args(out: Path, results: Path, *more: str) -> list[str]:
    return [
        "--tasks", "lever-pull", "--seeds", "1", "--episodes", "4", "--threads", "1", "--output", str(out),
        "--results", str(results), "--benchmark", str(results.parent / "metaworld"), *more,
    ]  # fmt: skip


def _fake_evaluate(calls):
    def fake(*, checkpoint, task, episodes, out, env, log, env_flags=(), extra=()):
        calls.append((checkpoint.parents[3].name, out.name, env_flags, env))
        wins = [True, False, False, False] if "noise" in out.name else [True, True, True, False]
        out.mkdir(parents=True)
        info = {"per_task": [{"metrics": {"successes": wins}}]}
        (out / "eval_info.json").write_text(json.dumps(info))
        return wins

    return fake


def test_each_checkpoint_is_evaluated_where_its_windows_can_see_the_perturbed_frame(tmp_path, monkeypatch):
    out = tmp_path / "outputs"
    _run(out, "curveflow_gripper_seed1", n_obs_steps=2, clean=[True] * 4)
    _run(out, "curveflow_gripper+obs1_seed1", n_obs_steps=1, clean=[True, True, False, False])
    trained = {"runs": {"lever-pull|curveflow|gripper|seed1": {"commit": "abc1234"}}}
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "metaworld.json").write_text(json.dumps(trained))
    calls = []
    monkeypatch.setattr(perturbed, "evaluate", _fake_evaluate(calls))
    results = tmp_path / "results" / "perturbed"
    perturbed.main(_args(out, results, "--variants", "gripper", "gripper+obs1"))
    windows_of_two = [c for c in calls if c[0] == "curveflow_gripper_seed1"]
    assert [c[1] for c in windows_of_two] == [
        "eval_perturb_noise_std_phase0",
        "eval_perturb_noise_std_phase1",
        "eval_perturb_drop_fraction_phase0",
        "eval_perturb_drop_fraction_phase1",
    ]
    assert windows_of_two[0][2] == ("--env.noise_std=0.01", "--env.perturb_every=2", "--env.perturb_phase=0")
    assert windows_of_two[3][2][0] == "--env.drop_fraction=0.3" and windows_of_two[0][3] == {
        "OMP_NUM_THREADS": "1"
    }
    one_frame = [c[1] for c in calls if c[0] == "curveflow_gripper+obs1_seed1"]
    assert one_frame == ["eval_perturb_noise_std_phase0", "eval_perturb_drop_fraction_phase0"]
    table = json.loads(results.with_suffix(".json").read_text())
    row = table["rows"]["lever-pull|gripper+obs1|seed1"]
    assert row["success"]["noise_std|1"] == "clean" and row["n_obs_steps"] == 1
    md = results.with_suffix(".md").read_text()
    line = next(x for x in md.splitlines() if x.startswith("| lever-pull | gripper+obs1 | 1 |"))
    assert line == "| lever-pull | gripper+obs1 | 1 | 300 | 1 | 4 | 50% (4) | 25% (4) | = | 75% (4) | = |"
    means = md.split("Means over the seeds")[1]
    # One frame: noise (25 + 50) / 2, dropped (75 + 50) / 2 over the two phases.
    assert (
        "| lever-pull | gripper+obs1 | 1 | 50.0% | 25.0% | 50.0% | 75.0% | 50.0% | 37.5% | 62.5% |" in means
    )
    assert "| lever-pull | gripper | 1 | 100.0% | 25.0% | 25.0% | 75.0% | 75.0% | 25.0% | 75.0% |" in means
    assert "- lever-pull gripper seed1: trained at abc1234; evaluated at " in md
    assert "- lever-pull gripper+obs1 seed1: trained at not recorded" in md

    # A rerun reads every evaluation back; one made with other settings (or none recorded) is made again.
    perturbed.main(_args(out, results, "--variants", "gripper"))
    assert len(calls) == 6
    record = (
        out
        / "lever-pull"
        / "curveflow_gripper_seed1"
        / "eval_perturb_drop_fraction_phase1"
        / "perturbation.json"
    )
    record.write_text(json.dumps({**json.loads(record.read_text()), "episodes": 50}))
    (record.parent.parent / "eval_perturb_noise_std_phase0" / "perturbation.json").unlink()
    perturbed.main(_args(out, results, "--variants", "gripper"))
    assert [c[1] for c in calls[6:]] == ["eval_perturb_noise_std_phase0", "eval_perturb_drop_fraction_phase1"]


def test_runs_it_cannot_evaluate_are_named(tmp_path, monkeypatch):
    out, results = tmp_path / "outputs", tmp_path / "results" / "perturbed"
    monkeypatch.setattr(perturbed, "evaluate", _fake_evaluate([]))
    with pytest.raises(SystemExit, match="no finished run"):
        perturbed.main(_args(out, results, "--variants", "gripper"))
    run = _run(out, "curveflow_gripper_seed1", n_obs_steps=3, clean=[True] * 4)
    with pytest.raises(SystemExit, match="n_obs_steps 1 or 2"):
        perturbed.main(_args(out, results, "--variants", "gripper"))
    (run / "eval_000300" / "eval_info.json").unlink()
    with pytest.raises(SystemExit, match="has not evaluated the final checkpoint"):
        perturbed.main(_args(out, results, "--variants", "gripper"))
    _run(out, "curveflow_gripper+a3_seed1", n_obs_steps=2, n_action_steps=3, clean=[True] * 4)
    with pytest.raises(SystemExit, match="n_action_steps a multiple of 2"):
        perturbed.main(_args(out, results, "--variants", "gripper+a3"))


def test_the_perturbation_reaches_lerobot_eval_after_the_env_type(tmp_path, monkeypatch):
    bench = sys.modules["metaworld_benchmark"]
    commands = []
    monkeypatch.setattr(
        bench, "_run", lambda cmd, *, log, env=None: commands.append(cmd) or (log.parent / "x.tmp").mkdir()
    )
    with pytest.raises(FileNotFoundError):  # the fake lerobot-eval writes nothing to read back
        perturbed.evaluate_perturbed(
            checkpoint=tmp_path / "model", task="lever-pull", kind="noise_std", phase=0, episodes=4,
            out=tmp_path / "x", threads=None,
        )  # fmt: skip
    cmd = commands[0]
    assert cmd.index("--env.type=curveflow_metaworld") < cmd.index("--env.noise_std=0.01")
    assert "--env.perturb_phase=0" in cmd and "--eval.n_episodes=4" in cmd
