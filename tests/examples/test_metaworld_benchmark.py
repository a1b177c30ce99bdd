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


def _run(task, policy, variant, protocol, final, *, seed=0, steps=100):
    return {
        "task": task,
        "train_seed": seed,
        "level": "easy",
        "policy": policy,
        "variant": variant,
        "protocol": protocol,
        "final_success": final,
        "final_episodes": 50,
        "zero_action": 2.0,
        "steps": steps,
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
    matched = {**_run("reach", "curveflow", "none", 30.0, 20.0), "pilot_step_s": None}  # a --steps run
    table = bench.save_run(results, "reach|curveflow|none|seed0", matched)
    assert set(table["runs"]) == {
        "reach|curveflow|gripper|seed0",
        "reach|curveflow|gripper|seed1",
        "reach|curveflow|none|seed0",
        "reach|diffusion|-|seed0",
    }
    assert json.loads(results.with_suffix(".json").read_text()) == table
    md = results.with_suffix(".md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| reach |"))
    # Published DP3 24 and 2-D Diffusion Policy 18; CurveFlow the mean over its two seeds; diffusion alone.
    assert "| 24 | 18 |" in row and "**50** / 43% (10 min, n=2)" in row and "**10** / 8% (10 min)" in row
    assert "| 2% |" in row
    runs = {line.split("`")[1]: line for line in md.splitlines() if line.startswith("- `")}
    assert "(0.500 s/step in the pilot)" in runs["reach|curveflow|gripper|seed0"]
    assert "(steps set with --steps, no pilot)" in runs["reach|curveflow|none|seed0"]
    mean = next(line for line in md.splitlines() if line.startswith("| mean ("))
    assert mean.startswith("| mean (1 task) | | | 24.0 | 18.0 |")
    assert "**50.0** / 43.0% (1 task; DP3 24.0 on them)" in mean and "**10.0** / 8.0% (1 task" in mean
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
    assert "in the table already (or running elsewhere): skipped" in capsys.readouterr().out


def _fake_pipeline(monkeypatch, calls):
    monkeypatch.setattr(bench, "collect_demos", lambda *, root, **kw: root)

    def train(*, out, steps, save_every, flags, log, **kw):
        calls.append(("train", out.name, steps, save_every, tuple(flags)))
        log.write_text("step:5 updt_s:1.000 data_s:0.000\nstep:10 updt_s:0.100 data_s:0.000\n")
        return 61.0

    def evaluate(*, checkpoint, episodes, out, **kw):
        calls.append(("eval", checkpoint.parent.name, episodes))
        return [True] * (episodes // 2) + [False] * (episodes - episodes // 2)

    monkeypatch.setattr(bench, "train", train)
    monkeypatch.setattr(bench, "evaluate", evaluate)


def test_one_run_steps_checkpoints_and_tagged_folders(tmp_path, monkeypatch):
    calls = []
    _fake_pipeline(monkeypatch, calls)
    args = bench.argparse.Namespace(
        output=tmp_path,
        threads=1,
        demos=10,
        extra=[],
        lr=None,
        minutes=1.0,
        steps=None,
        protocol_checkpoints=3,
        eval_episodes=50,
    )
    run = bench.one_run(
        args, task="reach", policy="curveflow", variant="gripper", frame="gripper", seed=0, floor=0.0
    )
    # 60 s at 0.1 s/step -> 600 steps, checkpoints every 200; the final one evaluated on 50 episodes.
    assert [c[2] for c in calls if c[0] == "train"] == [bench.PILOT_STEPS, 600]
    assert [c[1:] for c in calls if c[0] == "eval"] == [("000200", 20), ("000400", 20), ("000600", 50)]
    # The final checkpoint's protocol evaluation is its first 20 episodes (here all solved: 100%).
    assert run["steps"] == 600 and run["final_episodes"] == 50 and run["final_success"] == 50.0
    assert run["protocol"] == pytest.approx((50 + 50 + 100) / 3)
    assert (
        run["frame"] == "gripper"
        and (tmp_path / "reach" / "curveflow_gripper_seed0" / "train_done.json").exists()
    )
    # a pilot run records its budget, and the same folder with another budget is refused
    done = json.loads((tmp_path / "reach" / "curveflow_gripper_seed0" / "train_done.json").read_text())
    assert done["settings"]["minutes"] == 1.0 and run["minutes_budget"] == 1.0
    args.minutes = 2.0
    with pytest.raises(SystemExit, match="other settings"):
        bench.one_run(
            args, task="reach", policy="curveflow", variant="gripper", frame="gripper", seed=0, floor=0.0
        )
    args.minutes = 1.0
    # A tagged variant (a sweep point) trains in its own folder, never on the untagged run's results.
    args.lr = 3e-4
    calls.clear()
    bench.one_run(
        args, task="reach", policy="curveflow", variant="gripper+lr3e-4", frame="gripper", seed=0, floor=0.0
    )
    assert [c[1] for c in calls if c[0] == "train"] == ["pilot", "train"]
    assert "--policy.optimizer_lr=0.0003" in calls[0][4]
    assert (tmp_path / "reach" / "curveflow_gripper+lr3e-4_seed0" / "train_done.json").exists()
    # Other settings on a finished folder are refused, not silently reused.
    with pytest.raises(SystemExit, match="other settings"):
        bench.one_run(
            args, task="reach", policy="curveflow", variant="gripper", frame="gripper", seed=0, floor=0.0
        )
    # Steps matched to another run (--steps): no pilot, the steps rounded down to the checkpoints' multiple,
    # recorded in the settings so that a later command with other steps is refused.
    args.lr, args.steps = None, 700
    calls.clear()
    run = bench.one_run(
        args, task="reach", policy="curveflow", variant="none", frame="none", seed=0, floor=0.0
    )
    assert [c[1:3] for c in calls if c[0] == "train"] == [("train", 699)]
    assert [c[1] for c in calls if c[0] == "eval"] == ["000233", "000466", "000699"]
    assert run["steps"] == 699 and run["pilot_step_s"] is None and run["minutes_budget"] is None
    calls.clear()  # the same --steps again: the finished training is reused, only evaluated
    bench.one_run(args, task="reach", policy="curveflow", variant="none", frame="none", seed=0, floor=0.0)
    assert [c[0] for c in calls] == ["eval", "eval", "eval"]
    # a resumed run keeps the commit it trained with; its evaluations' commit is recorded beside it
    marker = tmp_path / "reach" / "curveflow_none_seed0" / "train_done.json"
    done = json.loads(marker.read_text())
    assert done["commit"] == bench._git_commit()
    marker.write_text(json.dumps({**done, "commit": "0ld0000"}))
    calls.clear()
    again = bench.one_run(
        args, task="reach", policy="curveflow", variant="none", frame="none", seed=0, floor=0.0
    )
    assert again["commit"] == "0ld0000" and again["eval_commit"] == bench._git_commit()
    # a --steps folder finished by an older version, which also recorded the unused --minutes, is reused
    marker = tmp_path / "reach" / "curveflow_none_seed0" / "train_done.json"
    done = json.loads(marker.read_text())
    assert "minutes" not in done["settings"]
    done["settings"]["minutes"] = 3.0
    marker.write_text(json.dumps(done))
    calls.clear()
    bench.one_run(args, task="reach", policy="curveflow", variant="none", frame="none", seed=0, floor=0.0)
    assert [c[0] for c in calls] == ["eval", "eval", "eval"]
    args.steps = 600
    with pytest.raises(SystemExit, match="other settings"):
        bench.one_run(args, task="reach", policy="curveflow", variant="none", frame="none", seed=0, floor=0.0)


def test_diffusion_runs_at_diffusion_policys_horizon():
    assert (
        "--policy.horizon=16" in bench.DIFFUSION_FLAGS
        and "--policy.n_action_steps=8" in bench.DIFFUSION_FLAGS
    )
    assert "64 / 32" in bench.DIFFUSION_CHANGES and "(64, 128, 256)" in bench.DIFFUSION_CHANGES


def test_each_column_of_one_policy_gets_its_own_shade():
    groups = {
        ("curveflow", "gripper"): {"reach": [], "hammer": []},
        ("curveflow", "none"): {"reach": []},
        ("diffusion", "-"): {"reach": [], "hammer": []},
        ("diffusion", "-+lr1e-3"): {"hammer": []},
        ("diffusion", "-+lr3e-4"): {"reach": [], "hammer": [], "push": []},
    }
    # a tag without a default shares its frame's colour
    groups[("curveflow", "gripper+lr3e-4")] = {"reach": []}
    shades = bench._shades(groups)
    assert shades[("diffusion", "-+lr3e-4")] == 1.0  # the column on the most tasks keeps the full colour
    assert shades[("curveflow", "gripper")] == 1.0 and shades[("curveflow", "gripper+lr3e-4")] < 1.0
    assert shades[("curveflow", "none")] == 1.0  # each frame has its own colour
    looks = [(bench._family(*m), shades[m]) for m in groups]
    assert len(set(looks)) == len(looks)


def test_paired_ablations_are_drawn_as_differences_not_bars(tmp_path, monkeypatch):
    import matplotlib.pyplot as plt
    from matplotlib.collections import PathCollection

    def dots(ax):
        return [list(c.get_offsets()[:, 1]) for c in ax.collections if isinstance(c, PathCollection)]

    runs = {
        "lever-pull|curveflow|gripper|seed0": _run("lever-pull", "curveflow", "gripper", 78.0, 90.0, seed=0),
        "lever-pull|curveflow|gripper|seed1": _run("lever-pull", "curveflow", "gripper", 84.0, 94.0, seed=1),
        "lever-pull|curveflow|gripper+cw0|seed1": _run(
            "lever-pull", "curveflow", "gripper+cw0", 80.0, 96.0, seed=1
        ),
        # no default on its seed: a column, beside the differences of the same tag's paired run
        "push|curveflow|gripper+cw0|seed5": _run("push", "curveflow", "gripper+cw0", 50.0, 50.0, seed=5),
        # a tag with no default anywhere: a column only
        "push|curveflow|gripper+linear|seed5": _run(
            "push", "curveflow", "gripper+linear", 40.0, 40.0, seed=5
        ),
        "push|diffusion|-+lr3e-4|seed0": _run("push", "diffusion", "-+lr3e-4", 36.0, 44.0, seed=0),
    }
    table = {"runs": runs}
    pairs = bench._ablation_pairs(table, ["lever-pull", "push"])
    assert list(pairs) == [("gripper", "cw0")]
    ((task, seed, ablation, default),) = pairs[("gripper", "cw0")]
    assert (task, seed, ablation["protocol"], default["protocol"]) == ("lever-pull", 1, 80.0, 84.0)
    columns = bench._columns(table, pairs)
    assert set(columns) == {
        ("curveflow", "gripper"),
        ("curveflow", "gripper+cw0"),
        ("curveflow", "gripper+linear"),
        ("diffusion", "-+lr3e-4"),
    }
    assert set(columns[("curveflow", "gripper+cw0")]) == {"push"}  # lever-pull's cw0 is drawn below only
    figures = []
    monkeypatch.setattr(plt, "close", figures.append)
    bench.plot(table, tmp_path / "with.png")
    top, protocol, final = figures[0].axes[:3]
    labels = top.get_legend_handles_labels()[1]
    assert "CurveFlow (gripper frame), cw0 (runs without a default on their seed)" in labels
    assert "CurveFlow (gripper frame), linear" in labels
    # the ablation minus its default: 80 - 84 on the protocol number, 96 - 94 on the final checkpoint
    assert dots(protocol) == [[-4.0]] and dots(final) == [[2.0]]
    assert final.get_legend_handles_labels()[1] == ["cw0 (gripper frame)"]
    bench.plot({"runs": {k: r for k, r in runs.items() if "seed1" not in k}}, tmp_path / "without.png")
    assert len(figures[1].axes) == 1  # no pairs: the bars alone


def test_every_frame_has_its_own_colour_and_no_ablation_takes_one():
    assert set(bench.FRAMES) == set(bench.FRAME_COLOURS)
    # the default frame takes CurveFlow's colour
    assert bench.FRAME_COLOURS["gripper"] == bench.COLOURS["curveflow"]
    used = [*bench.FRAME_COLOURS.values(), bench.COLOURS["DP3 (published)"], bench.COLOURS["diffusion"]]
    used.append(bench.OTHER_COLOUR)
    assert len(set(used)) == len(used) and not set(used) & set(bench.ABLATION_COLOURS)


@pytest.mark.parametrize("tag", ["", "a+b", "a|b", "a/b", " x"])
def test_tags_that_would_break_a_runs_key_are_refused(tag, capsys):
    with pytest.raises(SystemExit):
        bench.main(["--tag", tag])
    assert "--tag must be a non-empty name" in capsys.readouterr().err


def test_mean_row_compares_each_column_with_dp3_on_the_tasks_it_ran(tmp_path):
    runs = {
        "reach|curveflow|gripper|seed0": _run("reach", "curveflow", "gripper", 40.0, 30.0),
        "hammer|curveflow|gripper|seed0": _run("hammer", "curveflow", "gripper", 90.0, 100.0),
        "reach|diffusion|-|seed0": _run("reach", "diffusion", "-", 10.0, 8.0),
    }
    bench.write_markdown({"runs": runs}, tmp_path / "t.md")
    mean = next(line for line in (tmp_path / "t.md").read_text().splitlines() if line.startswith("| mean ("))
    # DP3 published reach 24, hammer 76; 2-D Diffusion Policy 18, 15.
    assert mean.startswith("| mean (2 tasks) | | | 50.0 | 16.5 |")
    assert "**65.0** / 65.0% (2 tasks; DP3 50.0 on them)" in mean
    assert "**10.0** / 8.0% (1 task; DP3 24.0 on them)" in mean


def test_ablations_are_paired_with_the_default_on_the_same_seeds(tmp_path):
    runs = {
        "lever-pull|curveflow|gripper|seed0": _run("lever-pull", "curveflow", "gripper", 78.0, 90.0, seed=0),
        "lever-pull|curveflow|gripper|seed1": _run("lever-pull", "curveflow", "gripper", 84.0, 94.0, seed=1),
        "lever-pull|curveflow|gripper|seed2": _run(
            "lever-pull", "curveflow", "gripper", 90.0, 96.0, seed=2, steps=300
        ),
        # seeds 1 and 2 only: the default's seed 0 must not enter its side of the pair
        "lever-pull|curveflow|gripper+obs1|seed1": _run(
            "lever-pull", "curveflow", "gripper+obs1", 83.0, 92.0, seed=1
        ),
        "lever-pull|curveflow|gripper+obs1|seed2": _run(
            "lever-pull", "curveflow", "gripper+obs1", 80.0, 88.0, seed=2, steps=200
        ),
        # no untagged partner on this seed: left out of lever-pull's pair, and no push row
        "lever-pull|curveflow|gripper+obs1|seed3": _run(
            "lever-pull", "curveflow", "gripper+obs1", 0.0, 0.0, seed=3, steps=9000
        ),
        "push|curveflow|gripper+obs1|seed5": _run("push", "curveflow", "gripper+obs1", 50.0, 50.0, seed=5),
        "hammer|curveflow|gripper|seed0": _run("hammer", "curveflow", "gripper", 70.0, 80.0, seed=0),
        "hammer|curveflow|gripper+obs1|seed0": _run(
            "hammer", "curveflow", "gripper+obs1", 70.0, 90.0, seed=0
        ),
        # paired with its own frame's untagged run (vn), not with gripper; the difference shown is that of the
        # rounded means (81.3 - 80.0), not the rounded difference (1.22 -> 1.2)
        "reach|curveflow|vn|seed0": _run("reach", "curveflow", "vn", 80.04, 30.0, seed=0),
        "reach|curveflow|gripper|seed0": _run("reach", "curveflow", "gripper", 10.0, 10.0, seed=0),
        "reach|curveflow|vn+obs1|seed0": _run("reach", "curveflow", "vn+obs1", 81.26, 30.0, seed=0),
        "push|curveflow|gripper|seed0": _run("push", "curveflow", "gripper", 99.0, 96.0, seed=0),
        # the reference's sweep is not one of CurveFlow's ablations
        "push|diffusion|-+lr3e-4|seed0": _run("push", "diffusion", "-+lr3e-4", 36.0, 44.0, seed=0),
        "push|diffusion|-|seed0": _run("push", "diffusion", "-", 30.0, 40.0, seed=0),
    }
    bench.write_markdown({"runs": runs}, tmp_path / "t.md")
    text = (tmp_path / "t.md").read_text()
    header = next(line for line in text.splitlines() if "| training seeds |" in line)
    assert header.startswith("| task | ablation (tag) | next to | training seeds |")
    rows = text.split(header)[1].split("Runs (one line each)")[0].splitlines()[2:-1]
    assert rows == [  # the main table's task order: reach before lever-pull
        "| reach | obs1 | CurveFlow (VN frame) | 0 | 81.3 / 80.0 (+1.3) | 30.0 / 30.0 (+0.0) | 100 / 100 (+0) |",
        "| lever-pull | obs1 | CurveFlow (gripper frame) | 1, 2 | 81.5 / 87.0 (-5.5) | 90.0 / 95.0 (-5.0) "
        "| 150 / 200 (-50) |",
        "| hammer | obs1 | CurveFlow (gripper frame) | 0 | 70.0 / 70.0 (+0.0) | 90.0 / 80.0 (+10.0) | 100 / 100 (+0) |",
        # the gripper frame's obs1 on two tasks: every (task, seed) pair weighs the same, (83 + 80 + 70) / 3
        # against (84 + 90 + 70) / 3; reach's obs1 is next to the VN frame, on one task: no row of its own
        "| all (2 tasks) | obs1 | CurveFlow (gripper frame) | 3 pairs; protocol lower in 2, equal in 1; final lower "
        "in 2, equal in 0 | 77.7 / 81.3 (-3.6) | 90.0 / 90.0 (+0.0) | 133 / 167 (-34) |",
    ]
    # a record without "train_seed" takes its seed from its key
    old = {k: {f: v for f, v in r.items() if f != "train_seed"} for k, r in runs.items()}
    bench.write_markdown({"runs": old}, tmp_path / "old.md")
    assert (tmp_path / "old.md").read_text() == text
    # without any pair the section is left out
    bench.write_markdown({"runs": {k: runs[k] for k in runs if "obs1" not in k}}, tmp_path / "u.md")
    assert "Ablations seed by seed" not in (tmp_path / "u.md").read_text()


def test_the_benchmarks_commit_is_its_own_checkouts():
    from lerobot_curveflow.provenance import git_commit

    assert bench._git_commit() == git_commit(SCRIPT.parent)  # the examples' checkout, results/ left out


def test_column_labels_name_the_frame_and_the_tag():
    assert bench._label("curveflow", "vn") == "CurveFlow (VN frame)"
    assert bench._label("curveflow", "gripper+obs1") == "CurveFlow (gripper frame), obs1"
    assert bench._label("curveflow", "none") == "CurveFlow (no rotation)"
    assert bench._label("diffusion", "-+lr3e-4") == "LeRobot diffusion (state + object poses), lr3e-4"


@pytest.mark.parametrize("steps", ["0", "4"])
def test_steps_below_the_checkpoints_are_refused(steps, capsys):
    with pytest.raises(SystemExit):
        bench.main(["--steps", steps, "--protocol-checkpoints", "5"])
    assert "--steps must be >= --protocol-checkpoints (5)" in capsys.readouterr().err
