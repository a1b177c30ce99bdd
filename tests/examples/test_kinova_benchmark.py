"""The Kinova benchmark command's bookkeeping: each run's flags, its step budget, resuming and the table."""

import argparse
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
    assert bench.policy_flags("cf_vn", diffusion_lr="3e-4") == [
        "--config_path=configs/kinova_gen3_twin.yaml",
        "--policy.use_canonical=true",
    ]
    for frame in ("cf_tool", "cf_vn_base"):  # the twin config has no rotation: every frame turns it on
        assert "--policy.use_canonical=true" in bench.policy_flags(frame, diffusion_lr="3e-4")
    assert "--policy.use_canonical=false" in bench.policy_flags("cf_norot", diffusion_lr="3e-4")
    assert "--policy.canonical_network=state" in bench.policy_flags("cf_tool", diffusion_lr="3e-4")
    assert "--policy.canonical_origin=base" in bench.policy_flags("cf_vn_base", diffusion_lr="3e-4")
    flags = bench.policy_flags("diffusion", diffusion_lr="3e-4")
    assert (
        flags[: len(bench.DIFFUSION_FLAGS)] == bench.DIFFUSION_FLAGS
        and flags[-1] == "--policy.optimizer_lr=0.0003"
    )
    # the state enters diffusion unscaled (min-max of an all-but-constant rotation entry explodes at rollout)
    mapping = next(f for f in flags if f.startswith("--policy.normalization_mapping="))
    assert json.loads(mapping.split("=", 1)[1])["STATE"] == "IDENTITY"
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
    where = dict(checkpoint=tmp_path / "ck", task="ring_peg", split="unseen", episodes=20, out=tmp_path)
    ev = bench.eval_command(**where, gripper_levels=None)
    assert "--env.task_split=unseen" in ev and "--seed=1000" in ev and "--env.type=curveflow_kinova" in ev
    assert not any("gripper" in c for c in ev)
    ev = bench.eval_command(**where, gripper_levels=[0.0, 1.0])
    assert ev[-1] == "--env.gripper_levels=[0.0,1.0]"
    assert bench._levels("1,0.5,0") == [0.0, 0.5, 1.0] and bench._levels("none") is None
    assert bench._levels("demos") == "demos"
    for bad in ("nan", "0,1.5", "-1", "open"):
        with pytest.raises(argparse.ArgumentTypeError, match="openings"):
            bench._levels(bad)


def _demos(root, grippers):
    """A dataset folder whose parquet holds actions with these gripper values (the collector's layout)."""
    import numpy as np
    import pandas as pd

    (root / "data" / "chunk-000").mkdir(parents=True)
    (root / "meta").mkdir()
    (root / "meta" / "info.json").write_text("{}")
    (root / "meta" / "curveflow_pointcloud.json").write_text("{}")  # the collector's last file
    actions = np.zeros((len(grippers), 10))
    actions[:, 9] = grippers
    pd.DataFrame({"action": list(actions)}).to_parquet(root / "data" / "chunk-000" / "file-000.parquet")
    return root


def test_the_gripper_levels_are_the_openings_the_demos_commanded(tmp_path):
    root = _demos(tmp_path / "a", [1.0, 1.0, 0.36500001, 0.0, 0.6, 0.6])
    assert bench.demo_gripper_levels(root) == [0.0, 0.365, 0.6, 1.0]
    continuous = _demos(tmp_path / "b", [i / 10 for i in range(10)])
    assert bench.demo_gripper_levels(continuous) is None  # a continuous gripper is not rounded
    args = _args(tmp_path)
    args.gripper_levels = "demos"
    root = _demos(bench.data_root(args.output, "ring_peg", state_only=True), [1.0, 0.0])
    assert bench.run_levels(args, data=root) == [0.0, 1.0]
    (root / "meta" / "curveflow_pointcloud.json").unlink()  # a collection still running (or cut short)
    with pytest.raises(SystemExit, match="not \\(fully\\) collected"):
        bench.run_levels(args, data=root)
    args.gripper_levels = None
    assert bench.run_levels(args, data=root) is None


def test_the_budget_becomes_steps_in_hundreds():
    assert bench.budget_steps(minutes=15, step_s=0.5618) == 1600
    assert bench.budget_steps(minutes=15, step_s=0.2284) == 3900
    assert bench.budget_steps(minutes=1, step_s=5.0) == 200  # checkpoints at half and at the end


def _args(tmp_path):
    """The command's defaults (``main``'s), writing under ``tmp_path``."""
    return argparse.Namespace(
        minutes=15.0,
        demos=50,
        episodes=20,
        gripper_levels=[0.0, 0.5, 1.0],
        threads=1,
        diffusion_lr="3e-4",
        output=tmp_path / "out",
        results=tmp_path / "kinova",
    )


def _run(task, name, policy, train, unseen, *, tmp_path=None, levels=(0.0, 0.5, 1.0)):
    args = _args(tmp_path or Path("."))
    wanted = bench.settings(args, policy=policy, levels=list(levels))
    return {
        "task": task,
        "policy": policy,
        "name": name,
        **{k: wanted[k] for k in ("demos", "threads", "flags", "config_sha256")},
        "minutes_budget": wanted["minutes"],
        "steps": 1600,
        "pilot_step_s": 0.56,
        "train_wall_s": 1500.0,
        "changes_to_defaults": "horizon 16" if policy == "diffusion" else None,
        "settings": wanted,
        "success": {
            "train": {"success": train, "episodes": 20, "progress": 2.25},
            "unseen": {"success": unseen, "episodes": 20, "progress": 1.5},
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
            "tool_container|cf_vn": _run("tool_container", "cf_vn", "cf_vn", 0.0, 0.0),
            "tool_container|cf_norot": _run("tool_container", "cf_norot", "cf_norot", 0.0, 0.0),
        },
        "floors": {"battery_slot": {"train": 0.0, "unseen": 5.0}},
    }
    table["runs"]["battery_slot|cf_vn"]["eval_commits"] = {"train": "def5678", "unseen": "def5678"}
    md = tmp_path / "kinova.md"
    bench.write_markdown(table, md)
    text = md.read_text()
    header = next(line for line in text.splitlines() if line.startswith("| task"))
    assert header.index("doing nothing") < header.index("VN frame") < header.index("no rotation")
    assert header.index("no rotation") < header.index("diffusion") and "lr 3e-4" in header
    battery = next(line for line in text.splitlines() if line.startswith("| battery_slot"))
    assert "| 0 / 5% |" in battery
    assert (
        "**85** / **60%** (progress 2.25 / 1.50 of 3, 20 + 20 ep., 50 demos, 1600 steps, 25 min)" in battery
    )
    assert "| 5 / 0% (" in battery  # only the row's best per split is bold
    ring = next(line for line in text.splitlines() if line.startswith("| ring_peg"))
    assert "| **40** / **35%** (" in ring
    tool = next(line for line in text.splitlines() if line.startswith("| tool_container"))
    assert tool.count("| 0 / 0% (") == 2  # nothing succeeded: nothing bold
    assert "cf_vn" not in text and "evaluated at def5678, 2026-12-21" in text
    assert "the evaluation commit not recorded" in text  # a run from before the evaluation's commit was kept
    assert battery.count(" - ") == 1  # no-rotation not run on this task
    assert ring.startswith("| ring_peg | - |")  # no floor measured
    assert "changes to LeRobot's defaults: horizon 16" in text
    # the flags as a shell takes them: diffusion's JSON mapping quoted
    assert """ '--policy.normalization_mapping={"VISUAL": "MEAN_STD", """ in text
    bench.plot(table, tmp_path / "kinova.png")
    assert (tmp_path / "kinova.png").stat().st_size > 1000
    # a table with only a floor so far (its runs still training) is saved without a plot, not an error
    bench.plot({"runs": {}, "floors": table["floors"]}, tmp_path / "empty.png")
    assert not (tmp_path / "empty.png").exists()


def test_a_run_in_the_table_is_not_redone_and_other_settings_are_an_error(tmp_path, monkeypatch):
    results = tmp_path / "kinova"
    bench.save_run(results, "battery_slot|cf_vn", _run("battery_slot", "cf_vn", "cf_vn", 85.0, 60.0))
    old = _run("battery_slot", "cf_norot", "cf_norot", 0.0, 0.0)
    old["settings"].pop("gripper_levels")  # a row evaluated before gripper levels existed
    bench.save_run(results, "battery_slot|cf_norot", old)
    done, floors = [], []

    def fake_run(args, *, task, policy):
        done.append((task, policy))
        return _run(task, bench.run_name(policy, diffusion_lr=args.diffusion_lr), policy, 10.0, 5.0)

    def fake_floor(*, task, split, episodes):
        floors.append((task, split, episodes))
        return 0.0

    monkeypatch.setattr(bench, "one_run", fake_run)
    monkeypatch.setattr(bench, "zero_action_success", fake_floor)
    argv = ["--tasks", "battery_slot", "--results", str(results), "--output", str(tmp_path / "out")]
    argv += ["--gripper-levels", "0,0.5,1"]
    bench.main([*argv, "--policies", "cf_vn", "cf_norot"])
    assert done == [("battery_slot", "cf_norot")]  # the old row: evaluated again; the matching one kept
    assert floors == [("battery_slot", "train", 20), ("battery_slot", "unseen", 20)]
    table = json.loads(results.with_suffix(".json").read_text())
    assert set(table["runs"]) == {"battery_slot|cf_vn", "battery_slot|cf_norot"}
    assert table["runs"]["battery_slot|cf_vn"]["success"]["train"]["success"] == 85.0
    assert table["floors"] == {"battery_slot": {"train": 0.0, "unseen": 0.0}}
    bench.main([*argv, "--policies", "cf_vn"])  # nothing new: the floor is not measured again
    assert len(floors) == 2 and len(done) == 1
    with pytest.raises(SystemExit, match="other training settings"):
        bench.main([*argv, "--policies", "cf_vn", "--minutes", "5"])


def test_one_run_trains_once_for_its_budget_and_evaluates_both_object_splits(tmp_path, monkeypatch):
    """The commands one run issues (with ``_run`` faked): the pilot's step time sets the steps, the final
    checkpoint is evaluated on both splits; a second call reuses all of it, other settings are an error."""
    calls = []

    def fake_run(cmd, *, log, env=None):
        calls.append(cmd)
        flag = {c.split("=", 1)[0]: c.split("=", 1)[1] for c in cmd[1:] if "=" in c}
        if cmd[0].endswith("lerobot-train") and flag["--steps"] == "30":
            log.write_text("step:5 updt_s:9.0 data_s:1.0\nstep:10 updt_s:0.55 data_s:0.05\n")
        elif cmd[0].endswith("lerobot-train"):
            steps = int(flag["--steps"])
            (Path(flag["--output_dir"]) / "checkpoints" / f"{steps:06d}" / "pretrained_model").mkdir(
                parents=True
            )
            log.write_text("done\n")
        else:
            assert Path(flag["--policy.path"]).is_dir()  # the final checkpoint
            out = Path(flag["--output_dir"])
            out.mkdir(parents=True)
            n = int(flag["--eval.n_episodes"])
            wins = n if flag["--env.task_split"] == "train" else n // 4
            rewards = [1.0] * wins + [1 / 3] * (n - wins)  # the rest lifted the object
            metrics = {"successes": [True] * wins + [False] * (n - wins), "max_rewards": rewards}
            (out / "eval_info.json").write_text(json.dumps({"per_task": [{"metrics": metrics}]}))
            log.write_text("done\n")
        return 12.5

    data = _demos(tmp_path / "data", [1.0, 0.0, 0.5])
    monkeypatch.setattr(bench, "_run", fake_run)
    monkeypatch.setattr(bench, "collect", lambda **kw: data)
    args = _args(tmp_path)
    args.gripper_levels = "demos"
    run_dir = args.output / "battery_slot" / "cf_norot"  # a run trained and evaluated by an older command:
    (run_dir / "eval_train").mkdir(parents=True)  # its evaluation has no eval_settings.json
    (run_dir / "eval_train" / "eval_info.json").write_text("{}")
    run = bench.one_run(args, task="battery_slot", policy="cf_norot")
    assert [c[0].rsplit("/", 1)[-1] for c in calls] == ["lerobot-train"] * 2 + ["lerobot-eval"] * 2
    assert run["steps"] == 1500 and run["pilot_step_s"] == pytest.approx(0.6)  # 15 min at 0.6 s/step
    assert "--steps=1500" in calls[1] and "--policy.use_canonical=false" in calls[1]
    assert f"--dataset.root={data}" in calls[1]
    assert run["success"] == {
        "train": {"success": 100.0, "episodes": 20, "progress": pytest.approx(3.0)},
        "unseen": {"success": 25.0, "episodes": 20, "progress": pytest.approx(0.25 * 3 + 0.75)},
    }
    assert all(c[-1] == "--env.gripper_levels=[0.0,0.5,1.0]" for c in calls[2:])
    assert run["train_wall_s"] == 12.5 and run["minutes_budget"] == 15.0 and run["demos"] == 50
    assert not (args.output / "battery_slot" / "cf_norot" / "pilot").exists()
    assert run["settings"]["gripper_levels"] == [0.0, 0.5, 1.0]  # the demos' openings
    assert run["eval_commits"] == {split: bench._git_commit() for split in ("train", "unseen")}
    again = bench.one_run(args, task="battery_slot", policy="cf_norot")
    assert len(calls) == 4 and again["success"] == run["success"]
    plan = json.loads((run_dir / "plan.json").read_text())
    plan["settings"]["episodes"] = 20  # an older plan also kept the evaluation's episodes: still reused
    (run_dir / "plan.json").write_text(json.dumps(plan))
    assert bench.one_run(args, task="battery_slot", policy="cf_norot")["steps"] == 1500 and len(calls) == 4
    args.gripper_levels = None  # other evaluation settings: evaluated again, not trained again
    again = bench.one_run(args, task="battery_slot", policy="cf_norot")
    assert [c[0].rsplit("/", 1)[-1] for c in calls[4:]] == ["lerobot-eval"] * 2
    assert not any("gripper" in c for c in calls[-1]) and again["settings"]["gripper_levels"] is None
    args.minutes = 5.0
    with pytest.raises(SystemExit, match="other settings"):
        bench.one_run(args, task="battery_slot", policy="cf_norot")


def _fake_commands(calls: list, *, wall_s: float):
    """A stand-in for the benchmark's ``_run``: records each command; lerobot-train leaves the final
    checkpoint's folder, lerobot-eval an ``eval_info.json`` with one success in two episodes."""

    def fake_run(cmd, *, log, env=None):
        calls.append(cmd)
        flag = {c.split("=", 1)[0]: c.split("=", 1)[1] for c in cmd[1:] if "=" in c}
        if cmd[0].endswith("lerobot-train"):
            out = Path(flag["--output_dir"]) / "checkpoints" / f"{int(flag['--steps']):06d}"
            (out / "pretrained_model").mkdir(parents=True)
        else:
            out = Path(flag["--output_dir"])
            out.mkdir(parents=True)
            metrics = {"successes": [True, False], "max_rewards": [1.0, 0.0]}
            (out / "eval_info.json").write_text(json.dumps({"per_task": [{"metrics": metrics}]}))
        log.write_text("done\n")
        return wall_s

    return fake_run


def test_given_steps_replace_the_pilot_and_the_budget(tmp_path, monkeypatch):
    """``--steps``: no pilot, the run trains exactly those steps, and they are part of its settings (a run
    trained for a budget is not reused for them, nor the other way round)."""
    calls = []
    data = _demos(tmp_path / "data", [1.0, 0.0])
    monkeypatch.setattr(bench, "_run", _fake_commands(calls, wall_s=30.0))
    monkeypatch.setattr(bench, "collect", lambda **kw: data)
    args = _args(tmp_path)
    args.steps = 1900
    run = bench.one_run(args, task="tool_container", policy="cf_tool")
    assert [c[0].rsplit("/", 1)[-1] for c in calls] == ["lerobot-train"] + ["lerobot-eval"] * 2
    assert "--steps=1900" in calls[0] and "--save_freq=950" in calls[0]
    assert "--policy.canonical_network=state" in calls[0]
    assert run["steps"] == 1900 and run["pilot_step_s"] is None and run["minutes_budget"] is None
    assert run["settings"]["steps"] == 1900
    table = {"runs": {"tool_container|cf_tool": run}, "floors": {}}
    bench.write_markdown(table, tmp_path / "k.md")
    text = (tmp_path / "k.md").read_text()
    assert "CurveFlow (the gripper's yaw)" in text and "no pilot (1900 steps given)" in text
    args.steps = None  # the same run for a budget: other settings
    with pytest.raises(SystemExit, match="other settings"):
        bench.one_run(args, task="tool_container", policy="cf_tool")
    for bad in ("1", "many", "-5"):
        with pytest.raises(argparse.ArgumentTypeError, match="at least 2 steps"):
            bench._steps(bad)


def test_doing_nothing_solves_no_layout():
    assert bench.zero_action_success(task="battery_slot", split="train", episodes=2) == 0.0


def test_a_training_seed_other_than_0_is_its_own_run_on_the_same_demos(tmp_path, monkeypatch):
    """``--train-seed N``: lerobot-train's --seed, a run folder and table key of its own, its own label;
    seed 0 keeps the names and settings of the tables written before the flag existed."""
    calls = []
    data = _demos(tmp_path / "data", [1.0, 0.0])
    monkeypatch.setattr(bench, "_run", _fake_commands(calls, wall_s=1.0))
    monkeypatch.setattr(bench, "collect", lambda **kw: data)
    args = _args(tmp_path)
    args.steps, args.episodes = 200, 2
    assert "train_seed" not in bench.settings(args, policy="cf_vn", levels=None)  # seed 0: as before
    args.train_seed = 1
    assert bench.settings(args, policy="cf_vn", levels=None)["train_seed"] == 1
    run = bench.one_run(args, task="battery_slot", policy="cf_vn")
    train = calls[0]
    assert train[0].endswith("lerobot-train") and "--seed=1" in train and "--seed=0" not in train
    assert f"--dataset.root={data}" in train  # the same demonstrations as seed 0
    assert run["name"] == "cf_vn_seed1" and (args.output / "battery_slot" / "cf_vn_seed1" / "train").is_dir()
    assert bench.run_name("diffusion", diffusion_lr="3e-4", train_seed=2) == "diffusion_lr3e-4_seed2"
    assert bench._name_parts("diffusion_lr3e-4_seed2") == ("diffusion", "3e-4", 2)
    assert bench._name_parts("cf_vn_base") == ("cf_vn_base", None, 0)
    seed0 = _run("battery_slot", "cf_vn", "cf_vn", 15.0, 0.0)
    table = {"runs": {"battery_slot|cf_vn_seed1": run, "battery_slot|cf_vn": seed0}, "floors": {}}
    assert bench._columns(table)[1] == ["cf_vn", "cf_vn_seed1"]  # the seeds side by side, 0 first
    tens = {f"battery_slot|cf_vn_seed{n}": dict(seed0, name=f"cf_vn_seed{n}") for n in (10, 2)}
    assert bench._columns({"runs": tens})[1] == ["cf_vn_seed2", "cf_vn_seed10"]  # by number, not text
    assert bench._seed("3") == 3
    for bad in ("-1", "one"):
        with pytest.raises(argparse.ArgumentTypeError, match="integer >= 0"):
            bench._seed(bad)
    md = tmp_path / "seeds.md"
    bench.write_markdown(table, md)
    header = next(line for line in md.read_text().splitlines() if line.startswith("| task"))
    assert "| CurveFlow (VN frame) | CurveFlow (VN frame), training seed 1 |" in header
    bench.plot(table, tmp_path / "seeds.png")
    assert (tmp_path / "seeds.png").stat().st_size > 1000


def _recorded_runs(tmp_path, monkeypatch):
    """Commands recorded instead of run, ``collect``'s keywords recorded (it returns two tiny demos), and
    the command's args at 200 steps and 2 episodes: (calls, seen, args)."""
    calls, seen = [], []
    data = _demos(tmp_path / "data", [1.0, 0.0])
    monkeypatch.setattr(bench, "_run", _fake_commands(calls, wall_s=1.0))
    monkeypatch.setattr(bench, "collect", lambda **kw: seen.append(kw) or data)
    args = _args(tmp_path)
    args.steps, args.episodes = 200, 2
    return calls, seen, args


def test_a_camera_size_reaches_the_collector_the_env_and_the_table(tmp_path, monkeypatch):
    """``--camera WxH``: the demonstrations collected, and every evaluation run, at that size; part of the
    training settings only where it is not the robot's default (older tables still match)."""
    from lerobot_curveflow.pointcloud.processor import DepthToPointsStep, write_pointcloud_meta
    from lerobot_curveflow.robots.kinova_gen3 import KinovaGen3Config

    assert bench._camera_size("640x480") == [640, 480]
    assert bench._camera_size("160x120") is None  # the default, recorded as no --camera
    for bad in ("640", "0x480", "axb"):
        with pytest.raises(argparse.ArgumentTypeError, match="WIDTHxHEIGHT"):
            bench._camera_size(bad)
    calls, seen, args = _recorded_runs(tmp_path, monkeypatch)
    assert "camera" not in bench.settings(args, policy="cf_vn", levels=None)
    args.camera = [640, 480]
    run = bench.one_run(args, task="battery_slot", policy="cf_vn")
    assert seen[0]["camera"] == [640, 480] and run["settings"]["camera"] == [640, 480]
    evals = [c for c in calls if c[0].endswith("lerobot-eval")]
    assert len(evals) == 2 and all(
        "--env.camera_width=640" in c and "--env.camera_height=480" in c for c in evals
    )
    assert not any(
        flag.startswith(("--camera", "--env.camera")) for flag in calls[0]
    )  # training reads the demonstrations' own camera
    bench.write_markdown({"runs": {"battery_slot|cf_vn": run}, "floors": {}}, tmp_path / "cam.md")
    assert "camera 640x480" in (tmp_path / "cam.md").read_text()
    diffusion = bench.one_run(args, task="battery_slot", policy="diffusion")  # it reads no camera
    assert seen[-1]["camera"] is None and "camera" not in diffusion["settings"]
    assert not any(flag.startswith("--env.camera") for flag in calls[-1])
    args.camera = None  # the same folder at the default size: other settings
    with pytest.raises(SystemExit, match="other settings"):
        bench.one_run(args, task="battery_slot", policy="cf_vn")

    # the real collect(): the flags on a new collection, and demonstrations of another size refused
    monkeypatch.undo()
    monkeypatch.setattr(bench, "_run", lambda cmd, *, log, env=None: calls.append(cmd))
    root = tmp_path / "new"
    bench.collect(
        task="battery_slot",
        root=root,
        state_only=False,
        episodes=2,
        log=tmp_path / "c.log",
        camera=[640, 480],
    )
    assert calls[-1][0].endswith("curveflow-kinova-collect") and "--camera-width=640" in calls[-1]
    assert "--camera-height=480" in calls[-1]
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps({"total_episodes": 2}))
    spec = KinovaGen3Config().camera.depth_to_points_spec()  # collected at the default 160 x 120
    write_pointcloud_meta(root=root, step=DepthToPointsStep(cameras=[spec]))
    with pytest.raises(SystemExit, match="160x120 camera, not --camera 640x480"):
        bench.collect(
            task="battery_slot",
            root=root,
            state_only=False,
            episodes=2,
            log=tmp_path / "c.log",
            camera=[640, 480],
        )
    assert (
        bench.collect(task="battery_slot", root=root, state_only=False, episodes=2, log=tmp_path / "c.log")
        == root
    )


def test_a_self_filter_reaches_the_collector_and_the_table(tmp_path, monkeypatch):
    """``--self-filter-margin M``: the demonstrations collected with it, part of the training settings only
    where it is given (older tables still match) and never for diffusion (no points); demonstrations
    collected without it (or with another margin) are refused."""
    from lerobot_curveflow.pointcloud.processor import DepthToPointsStep, write_pointcloud_meta
    from lerobot_curveflow.robots.kinova_gen3 import KinovaGen3Config

    assert bench._margin("0.01") == 0.01
    for bad in ("10", "-0.01", "cm"):
        with pytest.raises(argparse.ArgumentTypeError, match="in metres"):
            bench._margin(bad)
    calls, seen, args = _recorded_runs(tmp_path, monkeypatch)
    assert "self_filter" not in bench.settings(args, policy="cf_vn", levels=None)
    args.self_filter_margin = 0.01
    run = bench.one_run(args, task="tool_container", policy="cf_vn")
    assert seen[0]["self_filter"] == 0.01 and run["settings"]["self_filter"] == 0.01
    bench.write_markdown({"runs": {"tool_container|cf_vn": run}, "floors": {}}, tmp_path / "sf.md")
    assert "the arm's points dropped (self filter, margin 0.01 m)" in (tmp_path / "sf.md").read_text()
    diffusion = bench.one_run(args, task="tool_container", policy="diffusion")
    assert seen[-1]["self_filter"] is None and "self_filter" not in diffusion["settings"]
    args.self_filter_margin = None  # the same folder without it: other settings
    with pytest.raises(SystemExit, match="other settings"):
        bench.one_run(args, task="tool_container", policy="cf_vn")

    monkeypatch.undo()
    monkeypatch.setattr(bench, "_run", lambda cmd, *, log, env=None: calls.append(cmd))
    root = tmp_path / "new"
    kw = dict(task="tool_container", root=root, state_only=False, episodes=2, log=tmp_path / "c.log")
    bench.collect(**kw, self_filter=0.01)
    assert calls[-1][0].endswith("curveflow-kinova-collect") and "--self-filter-margin=0.01" in calls[-1]
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps({"total_episodes": 2}))
    spec = KinovaGen3Config().camera.depth_to_points_spec()
    write_pointcloud_meta(root=root, step=DepthToPointsStep(cameras=[spec]))  # collected without it
    with pytest.raises(SystemExit, match="with no self filter, not --self-filter-margin 0.01"):
        bench.collect(**kw, self_filter=0.01)
    assert bench.collect(**kw) == root
    step = DepthToPointsStep(cameras=[spec], self_filter={"robot": "kinova_gen3", "margin": 0.02})
    write_pointcloud_meta(root=root, step=step)
    with pytest.raises(SystemExit, match="with --self-filter-margin 0.02, not --self-filter-margin 0.01"):
        bench.collect(**kw, self_filter=0.01)
    with pytest.raises(SystemExit, match="with --self-filter-margin 0.02, not no self filter"):
        bench.collect(**kw)
