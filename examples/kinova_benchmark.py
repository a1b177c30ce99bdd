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
   (``unseen``). Doing nothing never succeeds: every task starts with its object outside the target.

Policies (``--policies``):
- ``cf_vn``: CurveFlow with ``configs/kinova_gen3_twin.yaml`` (the CPU sizes; the VN frame network, a yaw
  about gravity estimated from the points, at the tool);
- ``cf_norot``: the same with ``--policy.use_canonical=false`` (points and actions translated to the tool,
  never turned): the ablation of the paper's claim that the frame makes random-yaw tasks learnable;
- ``diffusion``: LeRobot's diffusion on the robot's state and the privileged poses (more than the camera
  gives), with the changes to LeRobot's defaults of ``metaworld_benchmark.py`` (``DIFFUSION_CHANGES``) and
  its learning rate at ``--diffusion-lr`` (3e-4, the best of the Meta-World sweep; LeRobot's default 1e-4).

A finished run is never redone (the table is resumed); results go to ``--results``.json / .md / .png.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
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
    get_step_identifier,
    step_seconds,
)

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

CONFIG = "configs/kinova_gen3_twin.yaml"
POLICIES = {
    "cf_vn": [f"--config_path={CONFIG}"],
    "cf_norot": [f"--config_path={CONFIG}", "--policy.use_canonical=false"],
    "diffusion": list(DIFFUSION_FLAGS),
}
LABELS = {
    "cf_vn": "CurveFlow (VN frame)",
    "cf_norot": "CurveFlow, no rotation",
    "diffusion": "LeRobot diffusion (state + object poses)",
}
SPLITS = ("train", "unseen")
EVAL_SEED = 1000
TRAIN_FLAGS = [
    "--batch_size=32",
    "--num_workers=0",
    "--env_eval_freq=0",
    "--seed=0",
    "--wandb.enable=false",
    "--policy.push_to_hub=false",
    "--policy.device=cpu",
]


def run_name(policy: str, *, diffusion_lr: str) -> str:
    """The run's folder and table key: ``diffusion`` carries its learning rate (``diffusion_lr3e-4``)."""
    return f"diffusion_lr{diffusion_lr}" if policy == "diffusion" else policy


def policy_flags(policy: str, *, diffusion_lr: str) -> list[str]:
    if policy not in POLICIES:
        raise ValueError(f"policy must be one of {list(POLICIES)}, got '{policy}'")
    flags = list(POLICIES[policy])
    if policy == "diffusion":
        flags.append(f"--policy.optimizer_lr={float(diffusion_lr)}")
    return flags


def data_root(output: Path, task: str, *, state_only: bool) -> Path:
    return output / "data" / (f"kinova_{task}_state" if state_only else f"kinova_{task}")


def collect(*, task: str, root: Path, state_only: bool, episodes: int, log: Path) -> Path:
    """The task's demonstrations (twin seeds 0..), collected once and reused; returns the dataset root."""
    if (root / "meta" / "curveflow_pointcloud.json").exists():
        return root
    cmd = [_bin("curveflow-kinova-collect"), f"--task={task}", f"--episodes={episodes}", f"--root={root}"]
    if state_only:
        cmd.append("--layout=state_only")
    _run([*cmd, "--overwrite"], log=log)
    return root


def train_command(*, flags: list[str], data: Path, out: Path, steps: int, pilot: bool) -> list[str]:
    """``lerobot-train`` for a run (``pilot``: the 30 timed steps)."""
    return [
        _bin("lerobot-train"),
        *flags,
        f"--dataset.repo_id=local/{data.name}",
        f"--dataset.root={data}",
        *TRAIN_FLAGS,
        f"--steps={steps}",
        f"--save_freq={steps if pilot else steps // 2}",
        f"--output_dir={out}",
        f"--log_freq={5 if pilot else 100}",
    ]


def budget_steps(*, minutes: float, step_s: float) -> int:
    """The budget in steps, rounded down to hundreds (at least 200: checkpoints at half and the end)."""
    return max(200, int(60.0 * minutes / step_s) // 100 * 100)


def eval_command(*, checkpoint: Path, task: str, split: str, episodes: int, out: Path) -> list[str]:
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
    ]


def one_run(args, *, task: str, policy: str) -> dict:
    commit = _git_commit()
    name = run_name(policy, diffusion_lr=args.diffusion_lr)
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
    )
    flags = policy_flags(policy, diffusion_lr=args.diffusion_lr)
    plan_path, done_path = run_dir / "plan.json", run_dir / "train_done.json"
    if done_path.exists():
        plan = json.loads(plan_path.read_text())
        if plan["flags"] != flags or plan["minutes"] != args.minutes:
            raise SystemExit(f"{run_dir} was trained with other settings ({plan}); delete it to train again")
        trained = json.loads(done_path.read_text())
    else:
        pilot = run_dir / "pilot"
        shutil.rmtree(pilot, ignore_errors=True)
        cmd = train_command(flags=flags, data=data, out=pilot, steps=PILOT_STEPS, pilot=True)
        _run(cmd, log=run_dir / "pilot.log", env=env)
        step_s = step_seconds((run_dir / "pilot.log").read_text())
        steps = budget_steps(minutes=args.minutes, step_s=step_s)
        plan = {"pilot_step_s": step_s, "steps": steps, "minutes": args.minutes, "flags": flags}
        plan_path.write_text(json.dumps(plan))
        print(f"[{task} {name}] {step_s:.3f} s/step -> {steps} steps for {args.minutes} min", flush=True)
        shutil.rmtree(run_dir / "train", ignore_errors=True)
        cmd = train_command(flags=flags, data=data, out=run_dir / "train", steps=steps, pilot=False)
        trained = {"train_wall_s": _run(cmd, log=run_dir / "train.log", env=env)}
        done_path.write_text(json.dumps(trained))
    steps = plan["steps"]
    checkpoint = run_dir / "train" / "checkpoints" / get_step_identifier(steps, steps) / "pretrained_model"
    success = {}
    for split in SPLITS:
        out = run_dir / f"eval_{split}"
        if not (out / "eval_info.json").exists():
            shutil.rmtree(out, ignore_errors=True)
            cmd = eval_command(checkpoint=checkpoint, task=task, split=split, episodes=args.episodes, out=out)
            _run(cmd, log=run_dir / f"eval_{split}.log", env={"OMP_NUM_THREADS": str(args.threads)})
        succ = _successes(out)
        success[split] = {"success": 100.0 * sum(succ) / len(succ), "episodes": len(succ)}
    return {
        "task": task,
        "policy": policy,
        "name": name,
        "demos": args.demos,
        "minutes_budget": args.minutes,
        "steps": steps,
        "pilot_step_s": plan["pilot_step_s"],
        "train_wall_s": trained["train_wall_s"],
        "flags": flags,
        "changes_to_defaults": DIFFUSION_CHANGES if policy == "diffusion" else None,
        "threads": args.threads,
        "success": success,
        "commit": commit,
        "date": datetime.now(UTC).strftime("%Y-%m-%d"),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, CPU",
    }


# ---------- the table ----------
def load_table(results: Path) -> dict:
    path = results.with_suffix(".json")
    return json.loads(path.read_text()) if path.exists() else {"runs": {}}


def save_run(results: Path, key: str, run: dict) -> dict:
    with _locked(results):
        table = load_table(results)
        table["runs"][key] = run
        tmp = results.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(table, indent=2))
        os.replace(tmp, results.with_suffix(".json"))
        write_markdown(table, results.with_suffix(".md"))
        plot(table, results.with_suffix(".png"))
    return table


def _columns(table: dict) -> tuple[list[str], list[str]]:
    """(tasks, run names) in first-seen order, the policies in ``POLICIES`` order."""
    runs = list(table["runs"].values())
    tasks = list(dict.fromkeys(r["task"] for r in runs))
    order = {p: i for i, p in enumerate(POLICIES)}
    names = sorted(dict.fromkeys(r["name"] for r in runs), key=lambda n: (order.get(n.split("_lr")[0], 9), n))
    return tasks, names


def _label(run: dict) -> str:
    label = LABELS.get(run["policy"], run["policy"])
    return f"{label}, lr {run['name'].split('_lr')[1]}" if "_lr" in run["name"] else label


def write_markdown(table: dict, path: Path) -> None:
    tasks, names = _columns(table)
    runs = {(r["task"], r["name"]): r for r in table["runs"].values()}
    labels = {n: _label(next(r for r in table["runs"].values() if r["name"] == n)) for n in names}
    lines = [
        "# The Kinova twin: success on held-out layouts",
        "",
        "Written by `examples/kinova_benchmark.py` (do not edit by hand). Each cell: success with the "
        "training objects / with unseen objects, 20 held-out layouts each (twin seeds 1000..), and the "
        "run's steps and training minutes. 50 demonstrations per task, the same for every policy; doing "
        "nothing: 0% on every task.",
        "",
        "| task | " + " | ".join(labels[n] for n in names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for task in tasks:
        cells = []
        for n in names:
            r = runs.get((task, n))
            if r is None:
                cells.append("-")
                continue
            s = r["success"]
            cells.append(
                f"**{s['train']['success']:.0f}** / **{s['unseen']['success']:.0f}%** "
                f"({r['steps']} steps, {r['train_wall_s'] / 60:.0f} min)"
            )
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    lines += ["", "Runs (commit, date, machine, seconds per step in the pilot):", ""]
    for r in table["runs"].values():
        lines.append(
            f"- {r['task']}, {labels[r['name']]}: {r['commit']}, {r['date']}, {r['machine']}, "
            f"{r['pilot_step_s']:.3f} s/step, {r['threads']} thread(s); flags `{' '.join(r['flags'])}`"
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
    runs = {(r["task"], r["name"]): r for r in table["runs"].values()}
    fig, ax = plt.subplots(figsize=(max(6, 1.6 * len(tasks) + 3), 4.2))
    bars = [(n, split) for n in names for split in SPLITS]
    width = 0.8 / len(bars)
    x = np.arange(len(tasks))
    colours = {"cf_vn": "tab:blue", "cf_norot": "tab:cyan", "diffusion": "tab:orange"}
    for i, (n, split) in enumerate(bars):
        vals = [runs[(t, n)]["success"][split]["success"] if (t, n) in runs else 0.0 for t in tasks]
        policy = n.split("_lr")[0]
        label = _label(next(r for r in table["runs"].values() if r["name"] == n)) + f" ({split} objects)"
        ax.bar(
            x + (i - (len(bars) - 1) / 2) * width,
            vals,
            width,
            label=label,
            color=colours.get(policy, "tab:gray"),
            alpha=1.0 if split == "train" else 0.55,
            hatch=None if split == "train" else "//",
        )
    ax.set_xticks(x, tasks)
    ax.set_ylabel("success (%), 20 held-out layouts")
    ax.set_ylim(0, 105)
    ax.set_title("Kinova twin, 50 demos per task (2-core CPU)", fontsize=10)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    from lerobot_curveflow.robots.kinova_gen3.tasks import TASK_NAMES

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=list(TASK_NAMES), choices=TASK_NAMES)
    p.add_argument("--policies", nargs="+", default=list(POLICIES), choices=list(POLICIES))
    p.add_argument("--minutes", type=float, default=15.0, help="training wall-clock budget per run")
    p.add_argument("--demos", type=int, default=50)
    p.add_argument("--episodes", type=int, default=20, help="evaluation layouts per object split")
    p.add_argument("--threads", type=int, default=1, help="OMP_NUM_THREADS of each process")
    p.add_argument(
        "--diffusion-lr", default="3e-4", help="diffusion's learning rate (LeRobot's default: 1e-4)"
    )
    p.add_argument("--output", type=Path, default=Path("outputs/kinova"))
    p.add_argument("--results", type=Path, default=Path("results/kinova"))
    args = p.parse_args(argv)
    float(args.diffusion_lr)  # a clear error for a bad number
    for task in args.tasks:
        for policy in args.policies:
            key = f"{task}|{run_name(policy, diffusion_lr=args.diffusion_lr)}"
            if key in load_table(args.results)["runs"]:
                print(f"[{key}] in the table already: skipped", flush=True)
                continue
            start = time.perf_counter()
            run = one_run(args, task=task, policy=policy)
            run["wall_s"] = round(time.perf_counter() - start, 1)
            save_run(args.results, key, run)
            s = run["success"]
            print(
                f"RESULT {key}: {s['train']['success']:.0f}% (training objects), "
                f"{s['unseen']['success']:.0f}% (unseen objects), {run['steps']} steps",
                flush=True,
            )


if __name__ == "__main__":
    main()
