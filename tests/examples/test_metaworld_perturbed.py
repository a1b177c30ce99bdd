"""The perturbed-frame evaluation of Meta-World checkpoints: which frames a policy plans from, the table."""

import importlib.util
import json
from pathlib import Path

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


def _run(root: Path, name: str, *, n_obs_steps: int, clean: list[bool]) -> None:
    model = root / "lever-pull" / name / "train" / "checkpoints" / "000300" / "pretrained_model"
    model.mkdir(parents=True)
    (model / "config.json").write_text(json.dumps({"n_obs_steps": n_obs_steps, "n_action_steps": 4}))
    own = root / "lever-pull" / name / "eval_000300"
    own.mkdir()
    metrics = {"successes": clean}
    (own / "eval_info.json").write_text(json.dumps({"per_task": [{"metrics": metrics}]}))


def test_each_checkpoint_is_evaluated_where_its_windows_can_see_the_perturbed_frame(tmp_path, monkeypatch):
    out = tmp_path / "outputs"
    _run(out, "curveflow_gripper_seed1", n_obs_steps=2, clean=[True] * 4)
    _run(out, "curveflow_gripper+obs1_seed1", n_obs_steps=1, clean=[True, True, False, False])
    calls = []

    def fake_evaluate(*, checkpoint, task, episodes, out, env, log, env_flags=(), extra=()):
        calls.append((checkpoint.parents[3].name, out.name, env_flags, env))
        return [True, False, False, False] if "noise" in out.name else [True, True, True, False]

    monkeypatch.setattr(perturbed, "evaluate", fake_evaluate)
    results = tmp_path / "results" / "perturbed"
    perturbed.main(
        [
            "--tasks", "lever-pull", "--variants", "gripper", "gripper+obs1", "--seeds", "1",
            "--episodes", "4", "--threads", "1", "--output", str(out), "--results", str(results),
        ]
    )  # fmt: skip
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
    assert line == "| lever-pull | gripper+obs1 | 1 | 300 | 1 | 50% (4) | 25% (4) | = | 75% (4) | = |"
    means = md.split("Means over the seeds")[1]
    assert "| lever-pull | gripper+obs1 | 1 | 50.0% | 25.0% | 50.0% | 75.0% | 50.0% |" in means
    assert "| lever-pull | gripper | 1 | 100.0% | 25.0% | 25.0% | 75.0% | 75.0% |" in means
