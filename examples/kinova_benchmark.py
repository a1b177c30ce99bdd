"""The paper's Kinova experiment in the twin: per task, CurveFlow, its no-rotation ablation and LeRobot's
diffusion on the same 50 demonstrations and wall-clock budget, each evaluated on held-out layouts with the
training objects and with unseen ones.

    uv run --extra reference python examples/kinova_benchmark.py --tasks battery_slot --minutes 15

Per task:

1. ``curveflow-kinova-collect``: 50 scripted-expert demonstrations on layouts (twin seeds) 0.., as the
   package's masked depth video for CurveFlow and, with the same seeds and so the same episodes, a
   ``state_only`` copy that carries the simulator's object and target poses instead of a camera
   (``observation.environment_state``) for the state-based reference.
2. Per policy (a "run"), ``lerobot-train`` for ``--minutes`` of wall-clock: a 30-step pilot times a step on
   this machine and the run's steps are the budget divided by it, in hundreds (so the learning-rate
   schedule ends with the budget); every run reads its demonstrations through the package's in-memory
   reader (``CURVEFLOW_FAST_READER=1``). Checkpoints at half and at the end.
3. ``lerobot-eval --env.type=curveflow_kinova`` of the final checkpoint on ``--episodes`` held-out layouts
   (twin seeds 1000..), with the training objects (``--env.task_split=train``) and the unseen ones
   (``unseen``), every policy's gripper commands rounded to ``--gripper-levels`` (default: the distinct
   openings the task's demonstrations commanded, e.g. 0, 0.5 and 1 on ``battery_slot``; ``none``: as
   predicted). Success, and the mean progress stage (0-3: held and lifted, over the target, success;
   ``envs/kinova.py``). Doing nothing (the arm held still for an episode's 15 s on the
   same layouts) is the floor.

Policies (``--policies``; by default all but ``cf_tool`` and ``cf_vn_base``):
- ``cf_vn``: CurveFlow with ``configs/kinova_gen3_twin.yaml`` (the CPU sizes) and ``--policy.use_canonical=true``:
  the VN frame network, a yaw about gravity estimated from the points, at the tool (the paper's frame; the
  twin config's default until the runs of results/README.md, section 9, measured no rotation ahead);
- ``cf_norot``: the same with ``--policy.use_canonical=false``, the twin config's default now (points and
  actions translated to the tool, never turned): the ablation of the paper's claim that the frame makes
  random-yaw tasks learnable;
- ``cf_tool``: the VN run with ``--policy.canonical_network=state``: no frame network, the frame turned with
  the gripper's own yaw (from the state's rotation), the Kinova counterpart of the gripper frame that won on
  Meta-World (there the end-effector -> finger-pad direction);
- ``cf_vn_base``: the VN frame with ``--policy.canonical_origin=base``: the yaw estimated from the points about
  the robot base, not about the tool (a static scene gives a static frame: ``benchmarks/frame_stability.py
  --dataset``), and positions relative to the base;
- ``diffusion``: LeRobot's diffusion on the robot's state and the privileged object and target poses
  (more than the camera gives; LeRobot leaves ``observation.environment_state`` unnormalised: metres and
  raw yaw angles), with the changes to LeRobot's defaults of ``metaworld_benchmark.py``
  (``DIFFUSION_CHANGES``), the state unscaled too (``DIFFUSION_NORMALIZATION``: LeRobot's min-max turns the
  all-but-constant rotation entries of some tasks' demonstrations into huge inputs at rollout) and its learning rate at ``--diffusion-lr`` (3e-4, the best of the Meta-World
  sweep; LeRobot's default 1e-4).

``--steps N`` trains every run of the command for N steps instead of the pilot-timed budget (no pilot): a
comparison at equal steps with a run trained before, on a CPU that other jobs share. ``--train-seed N``
trains with ``lerobot-train --seed=N`` on the same demonstrations and evaluates on the same layouts; a seed
other than 0 is a run of its own (``cf_vn_seed1``, ``diffusion_lr3e-4_seed1``), beside seed 0 in the table.

``--camera 640x480`` collects, trains and evaluates with the twin camera's depth stream at that size instead of
the robot's 160 x 120 (the same field of view and pose: finer pixels on the same scene); give it its own
``--output`` and ``--results``, as its demonstrations and runs are its own (the run names do not carry the
camera). ``diffusion``, which reads no camera, trains on its state-only copy and is evaluated as without it.
``--self-filter-margin 0.01`` collects the demonstrations with the arm's own points dropped by their depth ->
points step (``curveflow-kinova-collect --self-filter-margin``): the points go to the scene; like ``--camera``,
give it its own ``--output`` and ``--results``.

A finished run is never redone (the table is resumed); a run whose training settings (minutes, demos,
threads, flags, the YAML config's text, the training seed, the camera, the self filter) differ from the command's is an error, not a reuse; a trained run
whose evaluations had other settings (episodes, gripper levels, progress stages) keeps its training and is
evaluated again.
Results go to ``--results``.json / .md / .png. Run it from the repository root (``configs/`` is relative).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import re
import shlex
import shutil
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from main_job import _bin, _run  # noqa: E402
from metaworld_benchmark import (  # noqa: E402
    DIFFUSION_CHANGES,
    DIFFUSION_FLAGS,
    PILOT_STEPS,
    _git_commit,
    _locked,
    _successes,
    claim_run,
    get_step_identifier,
    step_seconds,
    write_json,
)

from lerobot_curveflow.robots.kinova_gen3.tasks import SPLITS  # noqa: E402 (train, unseen objects)

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

CONFIG = "configs/kinova_gen3_twin.yaml"
# LeRobot's diffusion min-max scales its state per dimension. The Kinova state carries the tool's rotation6d,
# which some tasks' demonstrations hold all but constant (ring_peg: two entries exactly, the others within
# 0.003-0.014; LeRobot then divides by 1e-8 or by that range), so the small tilt of a rollout reads as values
# of hundreds or more. The state (metres, rotation6d entries, gripper opening, joint radians) is already of
# order 1, so it enters unscaled, as LeRobot leaves the environment state; actions stay min-max.
DIFFUSION_NORMALIZATION = {"VISUAL": "MEAN_STD", "STATE": "IDENTITY", "ACTION": "MIN_MAX"}
KINOVA_DIFFUSION_CHANGES = f"{DIFFUSION_CHANGES}; the state unscaled instead of min-max"
POLICIES = {
    # the twin config has no rotation (its measured best); the frames turn it on
    "cf_vn": [f"--config_path={CONFIG}", "--policy.use_canonical=true"],
    "cf_norot": [f"--config_path={CONFIG}", "--policy.use_canonical=false"],
    "cf_tool": [f"--config_path={CONFIG}", "--policy.use_canonical=true", "--policy.canonical_network=state"],
    "cf_vn_base": [
        f"--config_path={CONFIG}",
        "--policy.use_canonical=true",
        "--policy.canonical_origin=base",
    ],
    "diffusion": [*DIFFUSION_FLAGS, f"--policy.normalization_mapping={json.dumps(DIFFUSION_NORMALIZATION)}"],
}
DEFAULT_POLICIES = ("cf_vn", "cf_norot", "diffusion")  # cf_tool and cf_vn_base on request (--policies)
LABELS = {
    "cf_vn": "CurveFlow (VN frame)",
    "cf_norot": "CurveFlow, no rotation",
    "cf_tool": "CurveFlow (the gripper's yaw)",
    "cf_vn_base": "CurveFlow (VN frame about the robot base)",
    "diffusion": "LeRobot diffusion (state + object and target poses)",
}
EVAL_SEED = 1000
TRAIN_FLAGS = [
    "--batch_size=32",
    "--num_workers=0",
    "--env_eval_freq=0",
    "--wandb.enable=false",
    "--policy.push_to_hub=false",
    "--policy.device=cpu",
]


def _train_seed(args) -> int:
    """The command's ``--train-seed`` (0 for namespaces built before the flag existed)."""
    return int(getattr(args, "train_seed", 0) or 0)


def run_name(policy: str, *, diffusion_lr: str, train_seed: int = 0) -> str:
    """The run's folder and table key: ``diffusion`` carries its learning rate (``diffusion_lr3e-4``), a
    training seed other than 0 its number (``cf_vn_seed1``)."""
    name = f"diffusion_lr{diffusion_lr}" if policy == "diffusion" else policy
    return f"{name}_seed{int(train_seed)}" if train_seed else name


def policy_flags(policy: str, *, diffusion_lr: str) -> list[str]:
    if policy not in POLICIES:
        raise ValueError(f"policy must be one of {list(POLICIES)}, got '{policy}'")
    flags = list(POLICIES[policy])
    if policy == "diffusion":
        flags.append(f"--policy.optimizer_lr={float(diffusion_lr)}")
    return flags


def data_root(output: Path, task: str, *, state_only: bool) -> Path:
    return output / "data" / (f"kinova_{task}_state" if state_only else f"kinova_{task}")


def _episodes_in(root: Path) -> int:
    return int(json.loads((root / "meta" / "info.json").read_text())["total_episodes"])


def _camera(args) -> list[int] | None:
    """The command's ``--camera`` as [width, height] (None: the robot camera's default size)."""
    return getattr(args, "camera", None)


def camera_flags(camera: list[int] | None, *, env: bool) -> list[str]:
    """The camera size for ``lerobot-eval``'s env (``env``) or for the collector; none for the default."""
    if camera is None:
        return []
    w, h = camera
    return (
        [f"--env.camera_width={w}", f"--env.camera_height={h}"]
        if env
        else [f"--camera-width={w}", f"--camera-height={h}"]
    )


def _self_filter(args) -> float | None:
    """The command's ``--self-filter-margin`` in metres (None: the arm's points kept)."""
    return getattr(args, "self_filter_margin", None)


def collected_self_filter(root: Path) -> float | None:
    """The margin of the self filter the demonstrations at ``root`` were collected with (None: none)."""
    from lerobot_curveflow.pointcloud.processor import depth_to_points_step_from_dataset_meta

    step = depth_to_points_step_from_dataset_meta(root)
    return None if step is None or step.self_filter is None else float(step.self_filter["margin"])


def collected_camera(root: Path) -> list[int] | None:
    """[width, height] of the depth camera the demonstrations at ``root`` were collected with."""
    from lerobot_curveflow.pointcloud.processor import depth_to_points_step_from_dataset_meta

    step = depth_to_points_step_from_dataset_meta(root)
    return None if step is None else [int(step.cameras[0]["width"]), int(step.cameras[0]["height"])]


def collect(
    *,
    task: str,
    root: Path,
    state_only: bool,
    episodes: int,
    log: Path,
    camera: list[int] | None = None,
    self_filter: float | None = None,
) -> Path:
    """The task's demonstrations (twin seeds 0..), collected once and reused; returns the dataset root.
    ``camera``: [width, height] of the twin camera (None: the default); a state-only copy has no camera.
    ``self_filter``: the margin (m) of the self filter their depth -> points step gets (None: none)."""
    from lerobot_curveflow.robots.kinova_gen3.config_kinova_gen3 import KinovaGen3CameraConfig

    if (root / "meta" / "curveflow_pointcloud.json").exists():
        if (held := _episodes_in(root)) != episodes:
            raise SystemExit(
                f"{root} holds {held} demonstrations, not --demos {episodes}: "
                "delete it to collect again, or pass its number"
            )
        default = KinovaGen3CameraConfig()
        wanted = camera or [default.width, default.height]
        if not state_only and (have := collected_camera(root)) != wanted:
            seen = "no depth camera" if have is None else f"a {have[0]}x{have[1]} camera"
            raise SystemExit(
                f"{root} was collected with {seen}, not --camera {wanted[0]}x{wanted[1]}: "
                "give another --output, or delete it to collect again"
            )
        if not state_only and (have := collected_self_filter(root)) != self_filter:
            said = "no self filter" if have is None else f"--self-filter-margin {have}"
            asked = "no self filter" if self_filter is None else f"--self-filter-margin {self_filter}"
            raise SystemExit(
                f"{root} was collected with {said}, not {asked}: give another --output, or delete it to "
                "collect again"
            )
        return root
    cmd = [_bin("curveflow-kinova-collect"), f"--task={task}", f"--episodes={episodes}", f"--root={root}"]
    if state_only:
        cmd.append("--layout=state_only")
    else:
        cmd += camera_flags(camera, env=False)
        if self_filter is not None:
            cmd.append(f"--self-filter-margin={self_filter}")
    _run([*cmd, "--overwrite"], log=log)
    return root


def train_command(
    *, flags: list[str], data: Path, out: Path, steps: int, pilot: bool, seed: int = 0
) -> list[str]:
    """``lerobot-train`` for a run (``pilot``: the 30 timed steps; ``seed``: the training seed)."""
    return [
        _bin("lerobot-train"),
        *flags,
        f"--dataset.repo_id=local/{data.name}",
        f"--dataset.root={data}",
        *TRAIN_FLAGS,
        f"--seed={int(seed)}",
        f"--steps={steps}",
        f"--save_freq={steps if pilot else steps // 2}",
        f"--output_dir={out}",
        f"--log_freq={5 if pilot else 100}",
    ]


def budget_steps(*, minutes: float, step_s: float) -> int:
    """The budget in steps, rounded down to hundreds (at least 200: checkpoints at half and the end)."""
    return max(200, int(60.0 * minutes / step_s + 1e-6) // 100 * 100)  # 1e-6: 900 / 0.6 is 1499.99...


# What the training depends on ("steps" only where --steps replaced the budget; .get: older runs lack it).
# "train_seed" only where it is not 0, so that the tables written before it existed still match.
# "camera" only where --camera is not the robot's default size, "self_filter" only where one is given.
TRAIN_SETTINGS = (
    "flags", "config_sha256", "minutes", "steps", "demos", "threads", "train_seed", "camera", "self_filter",
)  # fmt: skip


def _train_settings(stored: dict) -> dict:
    return {k: stored.get(k) for k in TRAIN_SETTINGS}


def settings(args, *, policy: str, levels: list[float] | None) -> dict:
    """What a run's numbers depend on; a stored run with other training settings is not reused (a trained
    run with other evaluation settings, ``eval_settings``, is evaluated again)."""
    flags = policy_flags(policy, diffusion_lr=args.diffusion_lr)
    config = next((f.split("=", 1)[1] for f in flags if f.startswith("--config_path=")), None)
    steps = getattr(args, "steps", None)
    seed = _train_seed(args)
    return {
        "flags": flags,
        "config_sha256": hashlib.sha256(Path(config).read_bytes()).hexdigest()[:16] if config else None,
        **({"minutes": None, "steps": int(steps)} if steps else {"minutes": float(args.minutes)}),
        "demos": int(args.demos),
        "threads": int(args.threads),
        **({"train_seed": seed} if seed else {}),
        # a camera only for the runs that read one (diffusion trains on the state-only copy)
        **({"camera": _camera(args)} if _camera(args) and policy != "diffusion" else {}),
        **(
            {"self_filter": _self_filter(args)}
            if _self_filter(args) is not None and policy != "diffusion"
            else {}
        ),
        **eval_settings(args, levels=levels),
    }


def eval_settings(args, *, levels: list[float] | None) -> dict:
    from lerobot_curveflow.envs.kinova import LIFT_M, OVER_TARGET_M

    return {
        "episodes": int(args.episodes),
        "gripper_levels": levels,
        "progress_stages": {"lift_m": LIFT_M, "over_target_m": OVER_TARGET_M, "held": True},
    }


MAX_LEVELS = 6  # more distinct gripper commands in the demos than this: a continuous gripper, not rounded


def demo_gripper_levels(root: Path) -> list[float] | None:
    """The distinct gripper openings the demonstrations at ``root`` commanded (to 1e-4), or None when
    there are more than ``MAX_LEVELS`` of them."""
    import numpy as np
    import pandas as pd

    from lerobot_curveflow.robots.kinova_gen3.schema import ACTION_KEYS, GRIPPER_KEY

    files = sorted((root / "data").rglob("*.parquet"))
    if not files:
        raise SystemExit(f"{root}: no demonstrations (data/*.parquet) to read the gripper's openings from")
    actions = np.concatenate([np.stack(pd.read_parquet(f, columns=["action"])["action"]) for f in files])
    values = sorted({round(float(v), 4) for v in actions[:, ACTION_KEYS.index(GRIPPER_KEY)]})
    return values if len(values) <= MAX_LEVELS else None


def run_levels(args, *, data: Path) -> list[float] | None:
    """``--gripper-levels`` for a run on the demos at ``data`` (its own copy, collected): the given openings,
    None, or (``demos``) the ones those demonstrations commanded (both copies hold the same actions)."""
    if args.gripper_levels != "demos":
        return args.gripper_levels
    if not (data / "meta" / "curveflow_pointcloud.json").exists():  # written once the collection is done
        raise SystemExit(f"{data}: the demonstrations are not (fully) collected; collect them again")
    return demo_gripper_levels(data)


def zero_action_success(*, task: str, split: str, episodes: int) -> float:
    """% of the held-out layouts solved with the arm held still for a whole episode (the floor)."""
    from lerobot_curveflow.envs.kinova import MAX_EPISODE_STEPS, KinovaTwinEnv

    env = KinovaTwinEnv(task=task, task_split=split)
    try:
        solved = 0
        for seed in range(EVAL_SEED, EVAL_SEED + episodes):
            env.reset(seed=seed)
            env.robot.advance_twin(MAX_EPISODE_STEPS)
            solved += bool(env.twin.is_success())
    finally:
        env.close()
    return 100.0 * solved / episodes


def eval_command(
    *,
    checkpoint: Path,
    task: str,
    split: str,
    episodes: int,
    out: Path,
    gripper_levels: list[float] | None,
    camera: list[int] | None = None,
) -> list[str]:
    levels = (
        [] if gripper_levels is None else [f"--env.gripper_levels=[{','.join(map(str, gripper_levels))}]"]
    )
    return [
        _bin("lerobot-eval"),
        f"--policy.path={checkpoint}",
        "--env.type=curveflow_kinova",
        f"--env.task={task}",
        f"--env.task_split={split}",
        f"--eval.n_episodes={episodes}",
        "--eval.batch_size=1",
        f"--seed={EVAL_SEED}",
        "--policy.device=cpu",
        f"--output_dir={out}",
        *levels,
        *camera_flags(camera, env=True),
    ]


def one_run(args, *, task: str, policy: str) -> dict:
    seed = _train_seed(args)
    name = run_name(policy, diffusion_lr=args.diffusion_lr, train_seed=seed)
    run_dir = args.output / task / name
    run_dir.mkdir(parents=True, exist_ok=True)
    env = {"CURVEFLOW_FAST_READER": "1", "OMP_NUM_THREADS": str(args.threads)}
    state_only = policy == "diffusion"
    data = collect(
        task=task,
        root=data_root(args.output, task, state_only=state_only),
        state_only=state_only,
        episodes=args.demos,
        log=args.output / task / ("collect_state.log" if state_only else "collect.log"),
        camera=None if state_only else _camera(args),
        self_filter=None if state_only else _self_filter(args),
    )
    # the run's own copy of the demos, complete once collect() returns (a second command may still be
    # writing the other copy)
    levels = run_levels(args, data=data)
    wanted = settings(args, policy=policy, levels=levels)
    flags = wanted["flags"]
    plan_path, done_path = run_dir / "plan.json", run_dir / "train_done.json"
    if done_path.exists():
        plan = json.loads(plan_path.read_text())
        if _train_settings(plan["settings"]) != _train_settings(wanted):
            raise SystemExit(
                f"{run_dir} was trained with other settings ({plan['settings']}, this command: {wanted}); "
                "delete it to train again"
            )
        trained = json.loads(done_path.read_text())
    else:
        for old in (run_dir / "train", *run_dir.glob("eval_*")):  # a retrain's evaluations are its own
            if old.is_dir():
                shutil.rmtree(old)
            elif old.exists():
                old.unlink()
        if wanted.get("steps"):
            step_s, steps = None, wanted["steps"]  # matched to another run's steps: no pilot, no budget
            print(f"[{task} {name}] {steps} steps (--steps, no pilot)", flush=True)
        else:
            pilot = run_dir / "pilot"
            shutil.rmtree(pilot, ignore_errors=True)
            cmd = train_command(flags=flags, data=data, out=pilot, steps=PILOT_STEPS, pilot=True, seed=seed)
            _run(cmd, log=run_dir / "pilot.log", env=env)
            shutil.rmtree(pilot, ignore_errors=True)
            step_s = step_seconds((run_dir / "pilot.log").read_text())
            steps = budget_steps(minutes=args.minutes, step_s=step_s)
            print(f"[{task} {name}] {step_s:.3f} s/step -> {steps} steps for {args.minutes} min", flush=True)
        plan = {
            "pilot_step_s": step_s,
            "steps": steps,
            "commit": _git_commit(),
            "settings": {k: v for k, v in wanted.items() if k in TRAIN_SETTINGS},
        }
        plan_path.write_text(json.dumps(plan))
        cmd = train_command(
            flags=flags, data=data, out=run_dir / "train", steps=steps, pilot=False, seed=seed
        )
        trained = {"train_wall_s": _run(cmd, log=run_dir / "train.log", env=env)}
        done_path.write_text(json.dumps(trained))
    steps = plan["steps"]
    checkpoint = run_dir / "train" / "checkpoints" / get_step_identifier(steps, steps) / "pretrained_model"
    success, eval_commits = {}, {}
    evaluated = eval_settings(args, levels=levels)
    for split in SPLITS:
        out = run_dir / f"eval_{split}"
        stored = out / "eval_settings.json"
        if (
            not (out / "eval_info.json").exists()
            or not stored.exists()
            or json.loads(stored.read_text()) != evaluated
        ):
            shutil.rmtree(out, ignore_errors=True)
            cmd = eval_command(
                checkpoint=checkpoint,
                task=task,
                split=split,
                episodes=args.episodes,
                out=out,
                gripper_levels=levels,
                camera=None if state_only else _camera(args),  # diffusion reads no camera
            )
            commit = _git_commit()  # the code the evaluation starts with
            _run(cmd, log=run_dir / f"eval_{split}.log", env={"OMP_NUM_THREADS": str(args.threads)})
            stored.write_text(json.dumps(evaluated))
            (out / "eval_commit").write_text(commit)
        commit_file = out / "eval_commit"
        eval_commits[split] = commit_file.read_text().strip() if commit_file.exists() else None
        succ, stages = _successes(out), progress_stages(out)
        success[split] = {
            "success": 100.0 * sum(succ) / len(succ),
            "episodes": len(succ),
            "progress": sum(stages) / len(stages),
        }
    changes = None
    if policy == "diffusion":
        changes = f"{KINOVA_DIFFUSION_CHANGES}; learning rate {args.diffusion_lr} instead of 1e-4"
    return {
        "task": task,
        "policy": policy,
        "name": name,
        **{k: plan["settings"][k] for k in ("demos", "threads", "flags", "config_sha256")},
        "minutes_budget": plan["settings"].get("minutes"),
        "steps": steps,
        "pilot_step_s": plan["pilot_step_s"],
        "train_wall_s": trained["train_wall_s"],
        "changes_to_defaults": changes,
        "settings": wanted,  # what a rerun of the command must match
        "success": success,
        "commit": plan["commit"],  # the code the run trained with
        "eval_commits": eval_commits,  # the code each split was evaluated with (None: not recorded)
        "date": datetime.now(UTC).strftime("%Y-%m-%d"),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, CPU",
    }


def progress_stages(eval_dir: Path) -> list[float]:
    """Each episode's progress stage (0-3), from the env's reward (stage / 3; its maximum is the last)."""
    from lerobot_curveflow.envs.kinova import STAGES

    info = json.loads((eval_dir / "eval_info.json").read_text())
    return [STAGES * r for task in info["per_task"] for r in task["metrics"]["max_rewards"]]


# ---------- the table ----------
def load_table(results: Path) -> dict:
    path = results.with_suffix(".json")
    table = json.loads(path.read_text()) if path.exists() else {}
    return {"runs": {}, "floors": {}, **table}


def save_run(results: Path, key: str, run: dict) -> dict:
    """Add one run to the table under the file lock (other commands may write other runs) and redraw it."""
    with _locked(results):
        table = load_table(results)
        table["runs"][key] = run
        write_json(results, table)
        write_markdown(table, results.with_suffix(".md"))
        plot(table, results.with_suffix(".png"))
    return table


def save_floor(results: Path, task: str, floor: dict) -> None:
    """The task's doing-nothing success ({split: %}), measured once per table."""
    with _locked(results):
        table = load_table(results)
        table["floors"][task] = floor
        write_json(results, table)


def _columns(table: dict) -> tuple[list[str], list[str]]:
    """(tasks, run names) in first-seen order, the policies in ``POLICIES`` order."""
    runs = list(table["runs"].values())
    tasks = list(dict.fromkeys(r["task"] for r in runs))
    order = {p: i for i, p in enumerate(POLICIES)}

    def key(name: str) -> tuple:
        policy, lr, seed = _name_parts(name)
        return order.get(policy, 9), policy, lr or "", seed

    names = sorted(dict.fromkeys(r["name"] for r in runs), key=key)
    return tasks, names


def _name_parts(name: str) -> tuple[str, str | None, int]:
    """A run name's (policy, learning rate or None, training seed): ``diffusion_lr3e-4_seed1`` ->
    ``("diffusion", "3e-4", 1)`` (the inverse of ``run_name``)."""
    seed = 0
    if (m := re.fullmatch(r"(.*)_seed(\d+)", name)) is not None:
        name, seed = m.group(1), int(m.group(2))
    policy, _, lr = name.partition("_lr")
    return policy, lr or None, seed


def _label(run: dict) -> str:
    _, lr, seed = _name_parts(run["name"])
    label = LABELS.get(run["policy"], run["policy"])
    label = f"{label}, lr {lr}" if lr else label
    return f"{label}, training seed {seed}" if seed else label


def _labels(table: dict, names: list[str]) -> dict[str, str]:
    return {n: _label(next(r for r in table["runs"].values() if r["name"] == n)) for n in names}


def _bold_best(value: float, best: float, *, unit: str = "") -> str:
    """A success cell, in bold when it is its row's best and something succeeded."""
    text = f"{value:.0f}{unit}"
    return f"**{text}**" if best > 0 and value == best else text


def write_markdown(table: dict, path: Path) -> None:
    tasks, names = _columns(table)
    runs = {(r["task"], r["name"]): r for r in table["runs"].values()}
    labels = _labels(table, names)
    lines = [
        "# The Kinova twin: success on held-out layouts",
        "",
        "Written by `examples/kinova_benchmark.py` (do not edit by hand). Each cell: success with the "
        "training objects / with unseen objects on held-out layouts (twin seeds 1000..), then the "
        "run's mean progress stage per split (0-3: the object held and lifted, carried over the target, success), "
        "evaluation episodes per split, demonstrations, steps and training minutes. Every policy of a "
        "task trains on the same demonstrations (twin seeds 0..) and is evaluated with its gripper commands "
        "rounded to the run's gripper levels (below; by default the openings its demonstrations "
        "commanded). Doing nothing: the arm held still for an episode on the same layouts.",
        "",
        "| task | doing nothing | " + " | ".join(labels[n] for n in names) + " |",
        "|---|---|" + "---|" * len(names),
    ]
    for task in tasks:
        floor = table["floors"].get(task)
        cells = [f"{floor['train']:.0f} / {floor['unseen']:.0f}%" if floor else "-"]
        row = [runs[(task, n)]["success"] for n in names if (task, n) in runs]
        best = {split: max(s[split]["success"] for s in row) for split in SPLITS}

        for n in names:
            r = runs.get((task, n))
            if r is None:
                cells.append("-")
                continue
            s = r["success"]
            progress = (
                f"progress {s['train']['progress']:.2f} / {s['unseen']['progress']:.2f} of 3, "
                if "progress" in s["train"]
                else ""
            )
            cells.append(
                f"{_bold_best(s['train']['success'], best['train'])} / "
                f"{_bold_best(s['unseen']['success'], best['unseen'], unit='%')} "
                f"({progress}{s['train']['episodes']} + {s['unseen']['episodes']} ep., {r['demos']} demos, "
                f"{r['steps']} steps, {r['train_wall_s'] / 60:.0f} min)"
            )
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Runs (the commit each trained with, the one its evaluation ran, date, machine, seconds per step in the "
        "pilot):",
        "",
    ]
    for r in table["runs"].values():
        evaluated = sorted(set(r.get("eval_commits", {}).values()) - {None})
        lines.append(
            f"- {r['task']}, {labels[r['name']]}: {r['commit']}, "
            f"{'evaluated at ' + ', '.join(evaluated) if evaluated else 'the evaluation commit not recorded'}, "
            f"{r['date']}, {r['machine']}, "
            + (
                f"{r['pilot_step_s']:.3f} s/step"
                if r.get("pilot_step_s") is not None
                else f"no pilot ({r['steps']} steps given)"
            )
            + f", {r['threads']} thread(s); flags `{shlex.join(r['flags'])}`; "
            f"gripper levels {_levels_text(r['settings'].get('gripper_levels'))}"
            + (f"; camera {cam[0]}x{cam[1]}" if (cam := r["settings"].get("camera")) else "")
            + (
                f"; the arm's points dropped (self filter, margin {m} m)"
                if (m := r["settings"].get("self_filter")) is not None
                else ""
            )
            + (
                f"; changes to LeRobot's defaults: {r['changes_to_defaults']}"
                if r["changes_to_defaults"]
                else ""
            )
        )
    path.write_text("\n".join(lines) + "\n")


def plot(table: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    tasks, names = _columns(table)
    if not names:  # only floors so far (runs being trained): nothing to draw
        return
    runs = {(r["task"], r["name"]): r for r in table["runs"].values()}
    labels = _labels(table, names)
    fig, ax = plt.subplots(figsize=(max(6, 1.6 * len(tasks) + 3), 4.2))
    bars = [(n, split) for n in names for split in SPLITS]
    width = 0.8 / len(bars)
    x = np.arange(len(tasks))
    colours = {
        "cf_vn": "tab:blue",
        "cf_norot": "tab:cyan",
        "cf_tool": "tab:purple",
        "cf_vn_base": "tab:green",
        "diffusion": "tab:orange",
    }
    for i, (n, split) in enumerate(bars):
        policy, _, seed = _name_parts(n)
        # a run not made yet is a gap, not a 0% bar
        vals = [runs[(t, n)]["success"][split]["success"] if (t, n) in runs else np.nan for t in tasks]
        ax.bar(
            x + (i - (len(bars) - 1) / 2) * width,
            vals,
            width,
            label=f"{labels[n]} ({split} objects)",
            color=colours.get(policy, "tab:gray"),
            alpha=1.0 if split == "train" else 0.55,
            hatch=("//" if split != "train" else "") + ("." * min(seed, 3)) or None,
            edgecolor="black" if seed else None,
        )
    ax.set_xticks(x, tasks)
    ax.set_ylabel("success (%), held-out layouts")
    ax.set_ylim(0, 105)
    machines = sorted({r["machine"] for r in table["runs"].values()})
    ax.set_title(f"Kinova twin, the same demonstrations for every policy ({'; '.join(machines)})", fontsize=9)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")  # the legend sits below the axes
    plt.close(fig)


def _levels_text(levels: list[float] | None) -> str:
    return "none (as predicted)" if levels is None else ", ".join(f"{v:g}" for v in levels)


def _levels(text: str) -> list[float] | None | str:
    if text.strip().lower() in ("none", "demos"):
        return None if text.strip().lower() == "none" else "demos"
    try:
        levels = sorted({float(v) for v in text.split(",")})
    except ValueError:
        levels = []
    if not levels or not all(0.0 <= v <= 1.0 for v in levels):
        raise argparse.ArgumentTypeError(
            f"expected openings in [0, 1] like 0,0.5,1, demos or none, got {text!r}"
        )
    return levels


def _steps(text: str) -> int:
    try:
        steps = int(text)
    except ValueError:
        steps = 0
    if steps < 2:
        raise argparse.ArgumentTypeError(
            f"at least 2 steps (checkpoints at half and at the end), got '{text}'"
        )
    return steps


def _seed(text: str) -> int:
    try:
        seed = int(text)
    except ValueError:
        seed = -1
    if seed < 0:
        raise argparse.ArgumentTypeError(f"a training seed is an integer >= 0, got '{text}'")
    return seed


def _camera_size(text: str) -> list[int] | None:
    """``640x480`` -> [640, 480]; the robot camera's default size -> None (recorded as no --camera)."""
    from lerobot_curveflow.robots.kinova_gen3.config_kinova_gen3 import KinovaGen3CameraConfig

    m = re.fullmatch(r"(\d+)x(\d+)", text.strip())
    if m is None or min(int(m.group(1)), int(m.group(2))) < 1:
        raise argparse.ArgumentTypeError(
            f"a camera size is WIDTHxHEIGHT in pixels, e.g. 640x480, got '{text}'"
        )
    size = [int(m.group(1)), int(m.group(2))]
    default = KinovaGen3CameraConfig()
    return None if size == [default.width, default.height] else size


def _margin(text: str) -> float:
    from lerobot_curveflow.pointcloud.self_filter import MAX_MARGIN_M

    try:
        margin = float(text)
    except ValueError:
        margin = -1.0
    if not 0.0 <= margin <= MAX_MARGIN_M:
        raise argparse.ArgumentTypeError(f"a margin in metres, between 0 and {MAX_MARGIN_M}, got '{text}'")
    return margin


def _learning_rate(text: str) -> str:
    try:
        if float(text) > 0:
            return text
    except ValueError:
        pass
    raise argparse.ArgumentTypeError(f"a positive learning rate, got '{text}'")


def main(argv: list[str] | None = None) -> None:
    from lerobot_curveflow.robots.kinova_gen3.tasks import TASK_NAMES

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=list(TASK_NAMES), choices=TASK_NAMES)
    p.add_argument("--policies", nargs="+", default=list(DEFAULT_POLICIES), choices=list(POLICIES))
    p.add_argument("--minutes", type=float, default=15.0, help="training wall-clock budget per run")
    p.add_argument(
        "--steps",
        type=_steps,
        default=None,
        help="train every run this many steps instead of the pilot-timed --minutes (equal steps with another run)",
    )
    p.add_argument("--demos", type=int, default=50)
    p.add_argument("--episodes", type=int, default=20, help="evaluation layouts per object split")
    p.add_argument("--threads", type=int, default=1, help="OMP_NUM_THREADS of each process")
    p.add_argument(
        "--train-seed",
        type=_seed,
        default=0,
        help="lerobot-train's --seed (the demos and evaluation layouts stay the same); a seed other than 0 is "
        "a run of its own, <run name>_seed<N> (cf_vn_seed1, diffusion_lr3e-4_seed1)",
    )
    p.add_argument(
        "--diffusion-lr", type=_learning_rate, default="3e-4", help="diffusion's (LeRobot's default: 1e-4)"
    )
    p.add_argument(
        "--gripper-levels",
        type=_levels,
        default="demos",
        help="openings every policy's gripper commands are rounded to in evaluation: demos (the default: "
        "the distinct openings the task's demonstrations commanded), a list such as 0,0.5,1, or none",
    )
    p.add_argument(
        "--camera",
        type=_camera_size,
        default=None,
        help="the twin camera's depth stream, WIDTHxHEIGHT (default: the robot's 160x120); demonstrations, "
        "training and evaluation at that size (give it its own --output)",
    )
    p.add_argument(
        "--self-filter-margin",
        type=_margin,
        default=None,
        metavar="M",
        help="collect the demonstrations with the arm's points within M metres of its links dropped by their "
        "depth -> points step (give it its own --output)",
    )
    p.add_argument("--output", type=Path, default=Path("outputs/kinova"))
    p.add_argument("--results", type=Path, default=Path("results/kinova"))
    args = p.parse_args(argv)
    if not Path(CONFIG).exists():
        p.error(f"{CONFIG} not found: run this from the repository root")
    for task in args.tasks:
        if task not in load_table(args.results)["floors"]:
            floor = {s: zero_action_success(task=task, split=s, episodes=args.episodes) for s in SPLITS}
            save_floor(args.results, task, floor)
        for policy in args.policies:
            name = run_name(policy, diffusion_lr=args.diffusion_lr, train_seed=args.train_seed)
            key = f"{task}|{name}"
            stored = load_table(args.results)["runs"].get(key)
            if stored is not None:
                own = data_root(
                    args.output, task, state_only=policy == "diffusion"
                )  # collected: in the table
                wanted = settings(args, policy=policy, levels=run_levels(args, data=own))
                have = stored.get("settings", {})
                if _train_settings(have) != _train_settings(wanted):
                    raise SystemExit(
                        f"[{key}] is in {args.results}.json with other training settings ({have}, this "
                        f"command: {wanted}): delete it there, or give another --results"
                    )
                if have == wanted:
                    print(f"[{key}] in the table already: skipped", flush=True)
                    continue
                print(f"[{key}] in the table with other evaluation settings: evaluated again", flush=True)
            claim = args.output / task / name / "claimed_by_pid"
            if not claim_run(args.results, key, claim, replace=stored is not None):
                print(f"[{key}] running elsewhere: skipped", flush=True)
                continue
            start = time.perf_counter()
            run = one_run(args, task=task, policy=policy)
            run["wall_s"] = round(time.perf_counter() - start, 1)
            save_run(args.results, key, run)
            claim.unlink(missing_ok=True)
            s = run["success"]
            print(
                f"RESULT {key}: {s['train']['success']:.0f}% (training objects), "
                f"{s['unseen']['success']:.0f}% (unseen objects), {run['steps']} steps",
                flush=True,
            )


if __name__ == "__main__":
    main()
