"""The Meta-World benchmark command's bookkeeping: DP3's protocol number, step timing, the table and resuming."""

import importlib.util
import json
from pathlib import Path

import pytest

from lerobot_curveflow.envs import metaworld

SCRIPT = Path(__file__).parents[2] / "examples" / "metaworld_benchmark.py"


def _load():
    spec = importlib.util.spec_from_file_location("metaworld_benchmark", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


bench = _load()


def test_protocol_number_is_the_mean_of_the_best_five():
    assert bench.protocol_number([10, 90, 20, 80, 30, 70, 40]) == pytest.approx((90 + 80 + 70 + 40 + 30) / 5)
    assert bench.protocol_number([50, 25]) == pytest.approx(37.5)  # fewer than five: all of them
    with pytest.raises(ValueError):
        bench.protocol_number([])


def test_step_seconds_skips_the_first_logged_window():
    log = (
        "step:5 loss:1.0 updt_s:2.000 data_s:0.500 smp/s:3\n"
        "step:10 loss:0.9 updt_s:0.300 data_s:0.010 smp/s:9\n"
        "step:15 loss:0.8 updt_s:0.500 data_s:0.030 smp/s:9\n"
    )
    assert bench.step_seconds(log) == pytest.approx((0.31 + 0.53) / 2)
    with pytest.raises(ValueError, match="updt_s"):
        bench.step_seconds("nothing logged")


def _run(task, policy, variant, protocol, final):
    return {
        "task": task,
        "level": "easy",
        "policy": policy,
        "variant": variant,
        "protocol": protocol,
        "final_success": final,
        "final_episodes": 50,
        "zero_action": 2.0,
        "steps": 100,
        "train_wall_s": 600.0,
        "pilot_step_s": 0.5,
        "threads": 1,
        "evaluations": [{"step": 100, "success_20": protocol}],
        "commit": "abc1234",
        "date": "2026-12-20",
        "machine": "x86_64, 2 cores, CPU",
        "cpu_changes": None,
    }


def test_table_markdown_and_plot(tmp_path):
    results = tmp_path / "metaworld"
    bench.save_run(
        results, "reach|curveflow|gripper|seed0", _run("reach", "curveflow", "gripper", 40.0, 36.0)
    )
    bench.save_run(
        results, "reach|curveflow|gripper|seed1", _run("reach", "curveflow", "gripper", 60.0, 50.0)
    )
    table = bench.save_run(results, "reach|diffusion|-|seed0", _run("reach", "diffusion", "-", 10.0, 8.0))
    assert set(table["runs"]) == {
        "reach|curveflow|gripper|seed0",
        "reach|curveflow|gripper|seed1",
        "reach|diffusion|-|seed0",
    }
    assert json.loads(results.with_suffix(".json").read_text()) == table
    md = results.with_suffix(".md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| reach |"))
    # Published DP3 24 and 2-D Diffusion Policy 18; CurveFlow the mean over its two seeds; diffusion alone.
    assert "| 24 | 18 |" in row and "**50** / 43% (10 min, n=2)" in row and "**10** / 8% (10 min)" in row
    assert "| 2% |" in row
    assert results.with_suffix(".png").stat().st_size > 1000


def test_finished_runs_are_skipped(tmp_path, monkeypatch, capsys):
    results = tmp_path / "metaworld"
    bench.save_run(
        results, "reach|curveflow|gripper|seed0", _run("reach", "curveflow", "gripper", 40.0, 36.0)
    )

    def fail(*args, **kwargs):
        raise AssertionError("a finished run was started again")

    monkeypatch.setattr(bench, "one_run", fail)
    monkeypatch.setattr(metaworld, "zero_action_success", fail)
    bench.main(["--tasks", "reach", "--results", str(results), "--output", str(tmp_path / "out")])
    assert "in the table already: skipped" in capsys.readouterr().out
