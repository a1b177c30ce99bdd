"""The Kinova benchmark command's bookkeeping: each run's flags, its step budget, resuming and the table."""

import importlib.util
import json
from pathlib import Path

import pytest

SCRIPT = Path(__file__).parents[2] / "examples" / "kinova_benchmark.py"


def _load():
    spec = importlib.util.spec_from_file_location("kinova_benchmark", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


bench = _load()


def test_each_policy_trains_with_its_own_flags_on_its_own_copy_of_the_demos(tmp_path):
    assert bench.policy_flags("cf_vn", diffusion_lr="3e-4") == ["--config_path=configs/kinova_gen3_twin.yaml"]
    assert "--policy.use_canonical=false" in bench.policy_flags("cf_norot", diffusion_lr="3e-4")
    flags = bench.policy_flags("diffusion", diffusion_lr="3e-4")
    assert (
        flags[: len(bench.DIFFUSION_FLAGS)] == bench.DIFFUSION_FLAGS
        and flags[-1] == "--policy.optimizer_lr=0.0003"
    )
    with pytest.raises(ValueError, match="cf_vn"):
        bench.policy_flags("dp3", diffusion_lr="3e-4")
    assert (SCRIPT.parents[1] / bench.CONFIG).exists()
    assert bench.run_name("diffusion", diffusion_lr="1e-4") == "diffusion_lr1e-4"
    assert bench.data_root(tmp_path, "ring_peg", state_only=True).name == "kinova_ring_peg_state"
    data = bench.data_root(tmp_path, "ring_peg", state_only=False)
    cmd = bench.train_command(flags=flags, data=data, out=tmp_path / "run" / "train", steps=1600, pilot=False)
    assert f"--dataset.root={data}" in cmd and "--dataset.repo_id=local/kinova_ring_peg" in cmd
    assert "--steps=1600" in cmd and "--save_freq=800" in cmd and "--num_workers=0" in cmd
    pilot = bench.train_command(flags=flags, data=data, out=tmp_path / "pilot", steps=30, pilot=True)
    assert "--steps=30" in pilot and "--save_freq=30" in pilot and "--log_freq=5" in pilot
    ev = bench.eval_command(
        checkpoint=tmp_path / "ck", task="ring_peg", split="unseen", episodes=20, out=tmp_path
    )
    assert "--env.task_split=unseen" in ev and "--seed=1000" in ev and "--env.type=curveflow_kinova" in ev


def test_the_budget_becomes_steps_in_hundreds():
    assert bench.budget_steps(minutes=15, step_s=0.5618) == 1600
    assert bench.budget_steps(minutes=15, step_s=0.2284) == 3900
    assert bench.budget_steps(minutes=1, step_s=5.0) == 200  # checkpoints at half and at the end


def _run(task, name, policy, train, unseen):
    return {
        "task": task,
        "policy": policy,
        "name": name,
        "steps": 1600,
        "pilot_step_s": 0.56,
        "train_wall_s": 1500.0,
        "flags": ["--x"],
        "changes_to_defaults": "horizon 16" if policy == "diffusion" else None,
        "threads": 1,
        "success": {
            "train": {"success": train, "episodes": 20},
            "unseen": {"success": unseen, "episodes": 20},
        },
        "commit": "abc1234",
        "date": "2026-12-21",
        "machine": "x86_64, 2 cores, CPU",
    }


def test_table_and_plot(tmp_path):
    table = {
        "runs": {
            "battery_slot|diffusion_lr3e-4": _run("battery_slot", "diffusion_lr3e-4", "diffusion", 5.0, 0.0),
            "battery_slot|cf_vn": _run("battery_slot", "cf_vn", "cf_vn", 85.0, 60.0),
            "ring_peg|cf_norot": _run("ring_peg", "cf_norot", "cf_norot", 40.0, 35.0),
        }
    }
    md = tmp_path / "kinova.md"
    bench.write_markdown(table, md)
    text = md.read_text()
    header = next(line for line in text.splitlines() if line.startswith("| task"))
    assert header.index("VN frame") < header.index("no rotation") < header.index("diffusion")
    assert "lr 3e-4" in header
    battery = next(line for line in text.splitlines() if line.startswith("| battery_slot"))
    assert "**85** / **60%** (1600 steps, 25 min)" in battery and battery.count(" - ") == 1
    assert "changes to LeRobot's defaults: horizon 16" in text
    bench.plot(table, tmp_path / "kinova.png")
    assert (tmp_path / "kinova.png").stat().st_size > 1000


def test_a_run_in_the_table_is_not_redone(tmp_path, monkeypatch):
    results = tmp_path / "kinova"
    bench.save_run(results, "battery_slot|cf_vn", _run("battery_slot", "cf_vn", "cf_vn", 85.0, 60.0))
    done = []

    def fake_run(args, *, task, policy):
        done.append((task, policy))
        return _run(task, bench.run_name(policy, diffusion_lr=args.diffusion_lr), policy, 10.0, 5.0)

    monkeypatch.setattr(bench, "one_run", fake_run)
    bench.main(["--tasks", "battery_slot", "--policies", "cf_vn", "cf_norot", "--results", str(results)])
    assert done == [("battery_slot", "cf_norot")]
    runs = json.loads(results.with_suffix(".json").read_text())["runs"]
    assert set(runs) == {"battery_slot|cf_vn", "battery_slot|cf_norot"}
    assert runs["battery_slot|cf_vn"]["success"]["train"]["success"] == 85.0
