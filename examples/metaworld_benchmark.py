"""Meta-World under DP3's protocol: collect 10 demonstrations per task, train for a wall-clock budget, evaluate.

    uv run python examples/metaworld_benchmark.py --tasks reach push --minutes 30 --seeds 0
    uv run --extra reference python examples/metaworld_benchmark.py --policies diffusion --tasks reach push

Per task, policy, frame variant and training seed (a "run"):

1. ``curveflow-collect --suite metaworld``: 10 scripted-expert demonstrations (DP3's filter: >= 5 solved
   steps) on layouts 0.., shared by every run of the task (a depth-video dataset for CurveFlow and, with the
   same seeds and so the same trajectories, a state-only copy for state-based references).
2. ``lerobot-train`` for a wall-clock budget: a short pilot run measures the seconds per step on this
   machine, and the run's step count is the budget divided by it (so the learning-rate schedule ends with
   the budget); ``--steps N`` instead trains N steps with no pilot, to give a run the steps another run had
   when the machine's load differs (the run's line in the table says so). Both policies read their demos
   through the package's in-memory reader (``CURVEFLOW_FAST_READER=1``, which also serves state-only
   datasets).
3. ``lerobot-eval`` of the checkpoints: ``--protocol-checkpoints`` regular checkpoints on 20 episodes each
   (layouts 1000-1019), DP3's number being the mean of the best 5 evaluations; the final checkpoint on
   ``--eval-episodes`` (50) layouts 1000.., whose first 20 are its protocol evaluation. Doing nothing on the
   same layouts is the floor.

The table is ``--results``.json / .md / .png (default ``results/metaworld``). A finished run is never
redone: the command resumes a partly finished table (its training and evaluations are kept under
``--output``), so the suite can run across days and several commands can share one table (a file lock
guards it). The published numbers are DP3's paper table (10 demos, 3 seeds, Meta-World v2 with older
experts and 84-128 px cameras): references, not the same simulator.

Policies: ``curveflow`` (the frame: ``--frame``) and ``diffusion`` (LeRobot's own, on the state and the
privileged object and goal poses, which the points do not give; needs ``--extra reference``). Diffusion
runs at LeRobot's defaults (learning rate 1e-4, its warmup and cosine schedule, min-max normalisation of
state and action; LeRobot's mapping leaves ``observation.environment_state`` unnormalised, metres and
quaternions) except for what is stated in each run (``DIFFUSION_CHANGES``): Diffusion Policy's own horizon 16
with 8 executed actions (its paper's and DP3's Meta-World setting) instead of LeRobot's 64 / 32, which on
these 50-110-frame demonstrations would be mostly padding; CurveFlow's U-Net widths (64, 128, 256) instead
of (512, 1024, 2048) (at (256, 512, 1024) one step took 5.9 s on one thread: 200 steps in 20 minutes); DDIM
with 10 steps instead of DDPM with 100 (DP3's own sampler).

Demonstrations end 10 frames after their first solved frame, so DP3's ">= 5 solved steps" is judged over
those frames (DP3 records up to 200 steps); evaluation episodes end at the first success.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import json
import os
import platform
import re
import shutil
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from main_job import _bin, _run  # noqa: E402

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

# DP3 paper (arXiv 2403.03954), per-task table: 10 demos, 3 seeds, mean of the best 5 of 20-episode evaluations.
PUBLISHED = {
    "reach": {"DP3": 24, "Diffusion Policy": 18},
    "dial-turn": {"DP3": 66, "Diffusion Policy": 63},
    "lever-pull": {"DP3": 79, "Diffusion Policy": 49},
    "hammer": {"DP3": 76, "Diffusion Policy": 15},
    "peg-insert-side": {"DP3": 69, "Diffusion Policy": 34},
    "assembly": {"DP3": 99, "Diffusion Policy": 15},
    "pick-place": {"DP3": 12, "Diffusion Policy": 0},
    "push": {"DP3": 51, "Diffusion Policy": 30},
    "stick-pull": {"DP3": 27, "Diffusion Policy": 11},
    "pick-place-wall": {"DP3": 35, "Diffusion Policy": 5},
}
PROTOCOL_EPISODES = 20
PROTOCOL_BEST = 5
EVAL_SEED = 1000
PILOT_STEPS = 30

# CurveFlow at the main job's CPU sizes, N = 512 points (DP3's), replanning every 4.
CURVEFLOW_FLAGS = [
    "--policy.type=curveflow",
    "--policy.down_dims=[64,128,256]",
    "--policy.dp3_channels=[32,64,128]",
    "--policy.encoder_num_layers=1",
    "--policy.num_points=512",
    "--policy.time_embed_dim=64",
    "--policy.optimizer_lr=1e-3",
    "--policy.scheduler_warmup_steps=200",
]
# The frame of the canonical point cloud (README, "The frame"):
FRAMES = {
    "none": ["--policy.use_canonical=false"],  # translation to the end-effector, no rotation
    "vn": ["--policy.canonical_network=pointnet"],  # the VN frame network (yaw about gravity)
    "gripper": ["--policy.canonical_network=state"],  # yaw of end-effector -> right finger pad
}
# LeRobot's diffusion at its defaults, except the changes the module docstring gives reasons for.
DIFFUSION_FLAGS = [
    "--policy.type=diffusion",
    "--policy.horizon=16",
    "--policy.n_action_steps=8",
    "--policy.down_dims=[64,128,256]",
    "--policy.noise_scheduler_type=DDIM",
    "--policy.num_inference_steps=10",
]
DIFFUSION_CHANGES = (
    "horizon 16 / 8 executed (Diffusion Policy's) instead of 64 / 32; U-Net widths (64, 128, 256) (CurveFlow's) "
    "instead of (512, 1024, 2048); DDIM 10 steps instead of DDPM 100"
)


def _git_commit(checkout: Path | None = None) -> str:
    """The short commit of ``checkout`` (this file's), "+dirty" when a file other than ``results/`` differs
    (``lerobot_curveflow.provenance.git_commit``)."""
    from lerobot_curveflow.provenance import git_commit

    return git_commit(checkout or Path(__file__).resolve().parent)


@contextlib.contextmanager
def _locked(path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_suffix(".lock"), "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def load_table(results: Path) -> dict:
    path = results.with_suffix(".json")
    return json.loads(path.read_text()) if path.exists() else {"runs": {}}


def write_json(results: Path, table: dict) -> None:
    """``results``.json, replaced whole: a reader never sees half a file."""
    results.parent.mkdir(parents=True, exist_ok=True)
    tmp = results.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(table, indent=2))
    os.replace(tmp, results.with_suffix(".json"))


def save_run(results: Path, key: str, run: dict) -> dict:
    """Add one run to the table under the file lock (other commands may write other runs) and redraw it."""
    with _locked(results):
        table = load_table(results)
        table["runs"][key] = run
        write_json(results, table)
        write_markdown(table, results.with_suffix(".md"))
        plot(table, results.with_suffix(".png"))
    return table


def claim_run(results: Path, key: str, claim: Path, *, replace: bool = False) -> bool:
    """Under the table's lock: False when the run is in the table (unless ``replace``: a row to redo) or
    another live command has claimed it; else claim it (a file with this process's id, removed when the run
    is saved)."""
    with _locked(results):
        if not replace and key in load_table(results)["runs"]:
            return False
        if claim.exists():
            try:
                os.kill(int(claim.read_text()), 0)
                return False  # another command is running it
            except (ValueError, ProcessLookupError, PermissionError):
                pass  # a stale claim of a command that died: take it over (its training is resumed or redone)
        claim.parent.mkdir(parents=True, exist_ok=True)
        claim.write_text(str(os.getpid()))
        return True


def run_key(*, task: str, policy: str, variant: str, seed: int) -> str:
    return f"{task}|{policy}|{variant}|seed{seed}"


def protocol_number(evaluations: list[float], *, best: int = PROTOCOL_BEST) -> float:
    """DP3's score: the mean of the best ``best`` evaluations (all of them when there are fewer)."""
    if not evaluations:
        raise ValueError("no evaluation")
    top = sorted(evaluations, reverse=True)[:best]
    return sum(top) / len(top)


def step_seconds(log_text: str) -> float:
    """Mean update + data seconds per step of a lerobot-train log, from its logged lines after the first."""
    rows = re.findall(r"updt_s:([0-9.]+) data_s:([0-9.]+)", log_text)
    if not rows:
        raise ValueError("no 'updt_s:' line in the training log")
    rows = rows[1:] or rows  # the first logged window holds the warm-up steps
    return sum(float(u) + float(d) for u, d in rows) / len(rows)


def _successes(eval_dir: Path) -> list[bool]:
    info = json.loads((eval_dir / "eval_info.json").read_text())
    return [bool(s) for task in info["per_task"] for s in task["metrics"]["successes"]]


def collect_demos(*, task: str, root: Path, layout: str, episodes: int, num_points: int, log: Path) -> Path:
    """The task's demonstrations (layouts 0..), collected once and reused; returns the dataset root."""
    if (root / "meta" / "curveflow_pointcloud.json").exists():
        return root
    cmd = [
        _bin("curveflow-collect"),
        "--suite=metaworld",
        f"--task={task}",
        f"--episodes={episodes}",
        f"--root={root}",
        f"--layout={layout}",
        f"--num-points={num_points}",
        "--overwrite",
    ]
    _run(cmd, log=log)
    return root


def train(
    *, flags: list[str], data: Path, out: Path, steps: int, save_every: int, seed: int, env: dict, log: Path
):
    shutil.rmtree(out, ignore_errors=True)
    cmd = [
        _bin("lerobot-train"),
        *flags,
        f"--dataset.repo_id=local/{data.name}",
        f"--dataset.root={data}",
        f"--output_dir={out}",
        f"--steps={steps}",
        "--batch_size=32",
        f"--save_freq={save_every}",
        f"--log_freq={max(1, min(steps // 20, 200))}" if steps > PILOT_STEPS else "--log_freq=5",
        "--env_eval_freq=0",
        "--num_workers=0",
        f"--seed={seed}",
        "--wandb.enable=false",
        "--policy.push_to_hub=false",
        "--policy.device=cpu",
    ]
    return _run(cmd, log=log, env=env)


def evaluate(
    *,
    checkpoint: Path,
    task: str,
    episodes: int,
    out: Path,
    env: dict,
    log: Path,
    extra: tuple[str, ...] = (),
    env_flags: tuple[str, ...] = (),
) -> list[bool]:
    """Per-episode successes of ``lerobot-eval`` on layouts EVAL_SEED.. (kept: a rerun reads them back);
    ``extra``: more ``lerobot-eval`` flags (e.g. ``--policy.num_inference_steps=2``), ``env_flags`` more
    ``--env.*`` ones (after the env's type, e.g. ``--env.noise_std=0.01``)."""
    if (out / "eval_info.json").exists():
        return _successes(out)
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    cmd = [
        _bin("lerobot-eval"),
        f"--policy.path={checkpoint}",
        *extra,
        "--env.type=curveflow_metaworld",
        f"--env.task={task}",
        *env_flags,
        f"--eval.n_episodes={episodes}",
        "--eval.batch_size=1",
        f"--seed={EVAL_SEED}",
        f"--output_dir={tmp}",
        "--policy.device=cpu",
    ]
    _run(cmd, log=log, env=env)
    tmp.rename(out)
    return _successes(out)


def get_step_identifier(step: int, total_steps: int) -> str:
    """LeRobot's checkpoint folder name of a step."""
    from lerobot.common.train_utils import get_step_identifier as lerobot_identifier

    return lerobot_identifier(step, total_steps)


def one_run(args, *, task: str, policy: str, variant: str, frame: str, seed: int, floor: float) -> dict:
    """Collect (once per task), train and evaluate one run; ``variant`` names its folder and table key,
    ``frame`` is CurveFlow's frame ("-" for other policies)."""
    from lerobot_curveflow.envs.metaworld import task_level

    commit = _git_commit()  # the code the run starts with
    base = args.output / task
    run_dir = base / f"{policy}_{variant}_seed{seed}"
    run_dir.mkdir(parents=True, exist_ok=True)
    threads = {"OMP_NUM_THREADS": str(args.threads)} if args.threads else {}
    env = {"CURVEFLOW_FAST_READER": "1", **threads}
    if policy == "curveflow":
        data = collect_demos(
            task=task,
            root=base / "data" / f"metaworld_{task}",
            layout="depth_video",
            episodes=args.demos,
            num_points=512,
            log=base / "collect.log",
        )
        flags = [*CURVEFLOW_FLAGS, *FRAMES[frame], *args.extra]
    else:
        data = collect_demos(
            task=task,
            root=base / "data" / f"metaworld_{task}_state",
            layout="state_only",
            episodes=args.demos,
            num_points=512,
            log=base / "collect_state.log",
        )
        flags = [*DIFFUSION_FLAGS, *args.extra]
    if args.lr is not None:
        key = "--policy.optimizer_lr"
        flags = [f for f in flags if not f.startswith(key)] + [f"{key}={args.lr}"]
    budget_s = 60.0 * args.minutes
    train_dir = run_dir / "train"
    done_marker = run_dir / "train_done.json"
    settings = {"flags": flags, "protocol_checkpoints": args.protocol_checkpoints}
    if args.steps:
        settings["steps"] = args.steps  # matched to another run's steps: no pilot, no budget
    else:
        settings["minutes"] = args.minutes
    if done_marker.exists():
        trained = json.loads(done_marker.read_text())
        before = dict(trained.get("settings") or {})
        if before.get("steps"):
            before.pop("minutes", None)  # older --steps runs recorded the unused budget too
        if before != settings:
            raise SystemExit(
                f"{run_dir} was trained with other settings ({trained.get('settings')}); give this run "
                "another --tag, or delete the folder to train it again"
            )
    else:
        if settings.get("steps"):
            sec, steps = None, settings["steps"]
        else:
            print(
                f"[{task} {policy} {variant} seed {seed}] pilot: {PILOT_STEPS} steps to time a step",
                flush=True,
            )
            train(
                flags=flags,
                data=data,
                out=run_dir / "pilot",
                steps=PILOT_STEPS,
                save_every=PILOT_STEPS,
                seed=seed,
                env=env,
                log=run_dir / "pilot.log",
            )
            sec = step_seconds((run_dir / "pilot.log").read_text())
            shutil.rmtree(run_dir / "pilot", ignore_errors=True)
            steps = max(args.protocol_checkpoints * 10, int(budget_s / sec))
        steps -= steps % args.protocol_checkpoints
        how = "--steps, no pilot" if sec is None else f"{sec:.3f} s/step for {args.minutes} min"
        print(f"[{task} {policy} {variant} seed {seed}] {steps} steps ({how})", flush=True)
        wall = train(
            flags=flags,
            data=data,
            out=train_dir,
            steps=steps,
            save_every=steps // args.protocol_checkpoints,
            seed=seed,
            env=env,
            log=run_dir / "train.log",
        )
        trained = {
            "steps": steps,
            "pilot_step_s": sec,
            "train_wall_s": wall,
            "settings": settings,
            "commit": commit,
        }
        done_marker.write_text(json.dumps(trained))
    steps = trained["steps"]
    every = steps // args.protocol_checkpoints
    evaluations = []
    for k in range(1, args.protocol_checkpoints + 1):
        step = every * k
        ckpt = train_dir / "checkpoints" / get_step_identifier(step, steps) / "pretrained_model"
        final = k == args.protocol_checkpoints
        n = args.eval_episodes if final else PROTOCOL_EPISODES
        print(f"[{task} {policy} {variant}] evaluating step {step} on {n} episodes", flush=True)
        succ = evaluate(
            checkpoint=ckpt,
            task=task,
            episodes=n,
            out=run_dir / f"eval_{step:06d}",
            env=threads,
            log=run_dir / f"eval_{step:06d}.log",
        )
        evaluations.append(
            {
                "step": step,
                "minutes": round(trained["train_wall_s"] / 60.0 * k / args.protocol_checkpoints, 2),
                "success_20": 100.0 * sum(succ[:PROTOCOL_EPISODES]) / min(len(succ), PROTOCOL_EPISODES),
                "episodes": len(succ),
                "success": 100.0 * sum(succ) / len(succ),
            }
        )
    return {
        "task": task,
        "level": task_level(task),
        "policy": policy,
        "variant": variant,
        "frame": frame,
        "train_seed": seed,
        "demos": args.demos,
        "minutes_budget": None if trained.get("pilot_step_s") is None else args.minutes,  # None: --steps
        **{k: v for k, v in trained.items() if k != "settings"},
        "flags": flags,
        "changes_to_defaults": DIFFUSION_CHANGES if policy == "diffusion" else None,
        "threads": args.threads or os.cpu_count(),
        "evaluations": evaluations,
        "final_success": evaluations[-1]["success"],
        "final_episodes": evaluations[-1]["episodes"],
        "protocol": protocol_number([e["success_20"] for e in evaluations]),
        "zero_action": floor,
        # the code the run trained with (a resumed run's own; None: trained before markers recorded it) and
        # the code its evaluations started with
        "commit": trained.get("commit"),
        "eval_commit": commit,
        "date": datetime.now(UTC).strftime("%Y-%m-%d"),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, CPU",
    }


# ---------- the table ----------
FRAME_LABELS = {"gripper": "gripper frame", "vn": "VN frame", "none": "no rotation"}


def _label(policy: str, variant: str) -> str:
    """A column's name: the policy, CurveFlow's frame, and a run's ``--tag`` (e.g. a sweep's learning rate)."""
    base, _, tag = variant.partition("+")
    if policy == "curveflow":
        name = "CurveFlow" + (f" ({FRAME_LABELS.get(base, base + ' frame')})" if base != "-" else "")
    else:
        name = {"diffusion": "LeRobot diffusion (state + object poses)"}.get(policy, policy)
    return f"{name}, {tag}" if tag else name


def _grouped(table: dict) -> dict[tuple[str, str], dict[str, list[dict]]]:
    """{(policy, variant): {task: [runs over seeds]}}."""
    out: dict = {}
    for run in table["runs"].values():
        out.setdefault((run["policy"], run["variant"]), {}).setdefault(run["task"], []).append(run)
    return out


def _mean(xs: list[float]) -> float:
    return sum(xs) / len(xs)


def _tasks(n: int) -> str:
    return f"{n} task" + ("" if n == 1 else "s")


def _mean_row(tasks: list[str], groups: dict, methods: list[tuple[str, str]]) -> str:
    """The table's last row: each column's mean over the tasks it ran, next to DP3's published mean on those."""

    def published_mean(ts: list[str], key: str) -> str:
        vals = [PUBLISHED[t][key] for t in ts if key in PUBLISHED.get(t, {})]
        return f"{_mean(vals):.1f}" if vals else "-"

    cells = []
    for m in methods:
        ran = [t for t in tasks if groups[m].get(t)]
        p = _mean([_mean([r["protocol"] for r in groups[m][t]]) for t in ran])
        f = _mean([_mean([r["final_success"] for r in groups[m][t]]) for t in ran])
        cells.append(f"**{p:.1f}** / {f:.1f}% ({_tasks(len(ran))}; DP3 {published_mean(ran, 'DP3')} on them)")
    return (
        f"| mean ({_tasks(len(tasks))}) | | | {published_mean(tasks, 'DP3')} | "
        f"{published_mean(tasks, 'Diffusion Policy')} | " + " | ".join(cells) + " |"
    )


def _pair(mine: list[dict], theirs: list[dict], key: str, digits: int) -> str:
    """``mean(mine) / mean(theirs) (difference)`` of one record field; the means are rounded first, so that the
    difference shown is the difference of the numbers shown."""
    a, b = (round(_mean([r[key] for r in rs]), digits) for rs in (mine, theirs))
    return f"{a:.{digits}f} / {b:.{digits}f} ({a - b:+.{digits}f})"


def _ablation_pairs(
    table: dict, tasks: list[str]
) -> dict[tuple[str, str], list[tuple[str, int, dict, dict]]]:
    """{(frame, tag): [(task, training seed, ablation run, default run)]}: each of CurveFlow's tagged variants
    (``--tag``) next to the untagged run of the same frame, task and training seed, in the order of ``tasks``
    and then of the seeds (no entry for a tag without such a partner)."""
    runs = {
        # a run's seed is in its key too ("...|seedN"), for records older than the "train_seed" field
        (r["task"], r["variant"], r.get("train_seed", int(key.rpartition("|seed")[2]))): r
        for key, r in table["runs"].items()
        if r["policy"] == "curveflow"
    }
    order = {t: i for i, t in enumerate(tasks)}
    pairs: dict[tuple[str, str], list[tuple[str, int, dict, dict]]] = {}
    for task, variant, seed in sorted(
        (k for k in runs if "+" in k[1]), key=lambda k: (order[k[0]], k[1], k[2])
    ):
        base, _, tag = variant.partition("+")
        if (task, base, seed) in runs:
            pairs.setdefault((base, tag), []).append(
                (task, seed, runs[(task, variant, seed)], runs[(task, base, seed)])
            )
    return pairs


def _paired_ablations(table: dict, tasks: list[str]) -> list[str]:
    """The ablations of ``_ablation_pairs`` as a markdown section: its heading text and table, one row per task
    and variant in the order of ``tasks``, then an "all" row per frame and tag paired on two or more tasks
    (no lines when no tagged run has a partner)."""
    pairs = _ablation_pairs(table, tasks)
    order = {t: i for i, t in enumerate(tasks)}
    rows = []
    for task, base, tag in sorted(
        {(t, b, g) for (b, g), ps in pairs.items() for t, _, _, _ in ps},
        key=lambda x: (order[x[0]], f"{x[1]}+{x[2]}"),
    ):
        ps = [(s, a, b) for t, s, a, b in pairs[(base, tag)] if t == task]
        mine, theirs = [a for _, a, _ in ps], [b for _, _, b in ps]
        rows.append(
            f"| {task} | {tag} | {_label('curveflow', base)} | {', '.join(str(s) for s, _, _ in ps)} | "
            f"{_pair(mine, theirs, 'protocol', 1)} | {_pair(mine, theirs, 'final_success', 1)} | "
            f"{_pair(mine, theirs, 'steps', 0)} |"
        )
    if not rows:
        return []
    for (base, tag), ps in sorted(pairs.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        n_tasks = len({t for t, _, _, _ in ps})
        if n_tasks < 2:
            continue  # the task's own row says it all
        # every (task, seed) pair weighs the same; the counts say in how many pairs the ablation is lower / equal
        mine, theirs = [a for _, _, a, _ in ps], [b for _, _, _, b in ps]

        def counts(key: str, mine=mine, theirs=theirs) -> str:
            lower = sum(a[key] < b[key] for a, b in zip(mine, theirs, strict=True))
            equal = sum(a[key] == b[key] for a, b in zip(mine, theirs, strict=True))
            return f"lower in {lower}, equal in {equal}"

        rows.append(
            f"| all ({_tasks(n_tasks)}) | {tag} | {_label('curveflow', base)} | {len(ps)} pairs; protocol "
            f"{counts('protocol')}; final {counts('final_success')} | "
            f"{_pair(mine, theirs, 'protocol', 1)} | {_pair(mine, theirs, 'final_success', 1)} | "
            f"{_pair(mine, theirs, 'steps', 0)} |"
        )
    return [
        "",
        "Ablations seed by seed: each tagged CurveFlow variant next to the untagged run of the same frame on the"
        " same task and the same training seeds (means over those seeds; in brackets the ablation minus the"
        ' default). The columns above average each variant over all of its own seeds. The rows "all" average'
        " every (task, seed) pair of a tag and frame on two or more tasks with equal weight, and count the pairs"
        " where the ablation is lower and equal.",
        "",
        "| task | ablation (tag) | next to | training seeds | protocol: ablation / default | final: ablation / default"
        " | steps: ablation / default |",
        "|---|---|---|---|---|---|---|",
        *rows,
    ]


def write_markdown(table: dict, path: Path) -> None:
    from lerobot_curveflow.envs.metaworld import task_level

    groups = _grouped(table)
    tasks = [t for t in PUBLISHED if any(t in g for g in groups.values())]
    tasks += sorted({t for g in groups.values() for t in g} - set(tasks))
    methods = sorted(groups)
    lines = [
        "# Meta-World under DP3's protocol",
        "",
        "Written by `examples/metaworld_benchmark.py` (do not edit by hand). Each cell: **DP3's protocol number**"
        " (mean of the best 5 of the 20-episode evaluations at regular checkpoints) / success of the final"
        " checkpoint on its episodes; the mean over training seeds when there are several (n = seeds)."
        " Published numbers: DP3 paper, Meta-World v2, 3 seeds, the same protocol.",
        "",
        "| task | level | doing nothing | DP3 (published) | Diffusion Policy (published, 2-D) | "
        + " | ".join(_label(*m) for m in methods)
        + " |",
        "|---|---|---|---|---|" + "---|" * len(methods),
    ]
    for t in tasks:
        floor = next((r["zero_action"] for g in groups.values() for r in g.get(t, [])), None)
        pub = PUBLISHED.get(t, {})
        cells = []
        for m in methods:
            runs = groups[m].get(t, [])
            if not runs:
                cells.append("-")
                continue
            p = _mean([r["protocol"] for r in runs])
            f = _mean([r["final_success"] for r in runs])
            n = len(runs)
            mins = _mean([r["train_wall_s"] / 60 for r in runs])
            cells.append(f"**{p:.0f}** / {f:.0f}% ({mins:.0f} min{'' if n == 1 else f', n={n}'})")
        lines.append(
            f"| {t} | {task_level(t)} | {'-' if floor is None else f'{floor:.0f}%'} | {pub.get('DP3', '-')} | "
            f"{pub.get('Diffusion Policy', '-')} | " + " | ".join(cells) + " |"
        )
    lines.append(_mean_row(tasks, groups, methods))
    lines += _paired_ablations(table, tasks)
    lines += ["", "Runs (one line each):", ""]
    for key, r in sorted(table["runs"].items()):
        evals = ", ".join(f"{e['step']}: {e['success_20']:.0f}%" for e in r["evaluations"])
        lines.append(
            f"- `{key}`: {r['steps']} steps in {r['train_wall_s'] / 60:.1f} min ("
            + (
                f"{r['pilot_step_s']:.3f} s/step in the pilot"
                if r.get("pilot_step_s") is not None
                else "steps set with --steps, no pilot"
            )
            + f"), {r['threads']} thread(s); 20-episode evaluations {evals}; final {r['final_success']:.0f}% "
            f"on {r['final_episodes']}; commit {r['commit'] or 'not recorded'}"
            + (
                f" (evaluated at {r['eval_commit']})"
                if r.get("eval_commit", r["commit"]) != r["commit"]
                else ""
            )
            + f", {r['date']}, {r['machine']}"
            + (
                f"; changes to LeRobot's defaults: {r['changes_to_defaults']}"
                if r.get("changes_to_defaults")
                else ""
            )
        )
    path.write_text("\n".join(lines) + "\n")


COLOURS = {"DP3 (published)": "#9e9e9e", "curveflow": "#1f77b4", "diffusion": "#ff7f0e"}
# Every CurveFlow frame (``FRAMES``) has its own colour; a policy without one of its own takes OTHER_COLOUR.
FRAME_COLOURS = {"gripper": "#1f77b4", "none": "#9467bd", "vn": "#2ca02c"}
OTHER_COLOUR = "#17becf"
# The ablations' colours, one per (frame, tag) in the order of (tag, frame), none of them the columns' above;
# past the last the colours start again with the next marker.
ABLATION_COLOURS = ("#d62728", "#8c564b", "#e377c2", "#bcbd22", "#000000")
ABLATION_MARKERS = ("o", "s", "^", "D")
# How strongly a column takes its colour: the variants that share one colour (a policy's sweep tags) step down
# this list, the one run on the most tasks first (the reference carried forward, not a two-task sweep point),
# so that no two of the first four share a shade (a fifth and later take the palest).
SHADES = (1.0, 0.6, 0.35, 0.2)


def _family(policy: str, variant: str) -> str:
    """The colour a column takes: its CurveFlow frame's, else its policy's."""
    if policy == "curveflow":
        return FRAME_COLOURS.get(variant.partition("+")[0], OTHER_COLOUR)
    return COLOURS.get(policy, OTHER_COLOUR)


def _shades(groups: dict[tuple[str, str], dict[str, list[dict]]]) -> dict[tuple[str, str], float]:
    """{(policy, variant): shade}; the variants of one colour by the number of tasks they ran, most first."""
    out: dict = {}
    for fam in sorted({_family(*m) for m in groups}):
        variants = sorted((m for m in groups if _family(*m) == fam), key=lambda m: (-len(groups[m]), m))
        for i, m in enumerate(variants):
            out[m] = SHADES[min(i, len(SHADES) - 1)]
    return out


def _columns(table: dict, pairs: dict) -> dict[tuple[str, str], dict[str, list[dict]]]:
    """The bar chart's columns, ``_grouped`` over every run except the ablation runs in ``pairs`` (those are
    drawn as differences from their default, below the bars); an ablation's runs without a default on their
    task and seed stay a column."""
    paired = {id(a) for ps in pairs.values() for _, _, a, _ in ps}
    return _grouped({"runs": {k: r for k, r in table["runs"].items() if id(r) not in paired}})


def plot(table: dict, path: Path) -> None:
    """Top: DP3's protocol number per task for DP3 (published) and each column of ``_columns``. Below, when
    there are ablations: each ablation minus its default on the same task and training seed (percentage
    points), one dot per seed and a line at their mean, for DP3's protocol number (left) and the final
    checkpoint (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.colors as mcolors
    import matplotlib.pyplot as plt
    import numpy as np

    groups = _grouped(table)
    tasks = [t for t in PUBLISHED if any(t in g for g in groups.values())]
    tasks += sorted({t for g in groups.values() for t in g} - set(tasks))
    if not tasks:
        return
    pairs = _ablation_pairs(table, tasks)
    columns = _columns(table, pairs)
    shades = _shades(columns)
    series = [
        (
            "DP3 (published)",
            [PUBLISHED.get(t, {}).get("DP3", np.nan) for t in tasks],
            COLOURS["DP3 (published)"],
        )
    ]
    for m in sorted(columns):
        vals = [_mean([r["protocol"] for r in columns[m][t]]) if t in columns[m] else np.nan for t in tasks]
        base = np.array(mcolors.to_rgb(_family(*m)))
        label = _label(*m)
        if m[0] == "curveflow" and tuple(m[1].partition("+")[::2]) in pairs:
            label += " (runs without a default on their seed)"
        series.append((label, vals, tuple(1 - shades[m] * (1 - base))))
    width_in = max(7, 1.1 * len(tasks) + 3)
    if pairs:
        fig = plt.figure(figsize=(width_in, 8.5))
        grid = fig.add_gridspec(2, 2, height_ratios=(1.25, 1))
        ax = fig.add_subplot(grid[0, :])
        diffs = [fig.add_subplot(grid[1, 0]), fig.add_subplot(grid[1, 1])]
    else:
        fig, ax = plt.subplots(figsize=(width_in, 4.5))
        diffs = []
    width = 0.8 / len(series)
    x = np.arange(len(tasks))
    for i, (name, vals, colour) in enumerate(series):
        ax.bar(x + (i - (len(series) - 1) / 2) * width, vals, width, label=name, color=colour)
    ax.set_xticks(x, tasks, rotation=30, ha="right")
    ax.set_ylabel("success (%), DP3's protocol number")
    ax.set_ylim(0, 105)
    ax.set_title(
        "Meta-World, 10 demos per task (this package: 2-core CPU, v3; DP3: published, v2)", fontsize=10
    )
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    if pairs:
        ab_tasks = [t for t in tasks if any(t == p[0] for ps in pairs.values() for p in ps)]
        keys = sorted(pairs, key=lambda k: (k[1], k[0]))
        step = 0.8 / len(keys)
        for j, key in enumerate(keys):
            colour = ABLATION_COLOURS[j % len(ABLATION_COLOURS)]
            marker = ABLATION_MARKERS[(j // len(ABLATION_COLOURS)) % len(ABLATION_MARKERS)]
            centre = (j - (len(keys) - 1) / 2) * step
            label = f"{key[1]} ({FRAME_LABELS.get(key[0], key[0] + ' frame')})"
            for d_ax, field in zip(diffs, ("protocol", "final_success"), strict=True):
                for n, t in enumerate(t for t in ab_tasks if any(p[0] == t for p in pairs[key])):
                    d = [a[field] - b[field] for task, _, a, b in pairs[key] if task == t]
                    at = ab_tasks.index(t) + centre
                    # the seeds spread across the ablation's slot, so that equal differences stay countable
                    spread = np.linspace(-0.3, 0.3, len(d)) * step if len(d) > 1 else np.zeros(1)
                    d_ax.scatter(at + spread, d, s=14, color=colour, marker=marker, alpha=0.8, zorder=3)
                    d_ax.hlines(
                        _mean(d),
                        at - step / 2,
                        at + step / 2,
                        color=colour,
                        lw=2,
                        label=label if n == 0 else None,
                    )
        for d_ax, what in zip(diffs, ("DP3's protocol number", "final checkpoint"), strict=True):
            d_ax.axhline(0, color="black", lw=0.8)
            d_ax.set_xticks(range(len(ab_tasks)), ab_tasks, rotation=30, ha="right")
            d_ax.set_ylabel("ablation - default (percentage points)", fontsize=8)
            d_ax.set_title(
                f"{what}: CurveFlow's ablations, same task and seed (dots: seeds; lines: mean)", fontsize=8
            )
        diffs[1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    from lerobot_curveflow.envs.metaworld import canonical_task, zero_action_success

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--tasks", nargs="+", default=list(PUBLISHED), help="Meta-World v3 tasks (default: the ten)"
    )
    p.add_argument("--policies", nargs="+", default=["curveflow"], choices=["curveflow", "diffusion"])
    p.add_argument(
        "--frame", nargs="+", default=["gripper"], choices=sorted(FRAMES), help="CurveFlow's frame(s)"
    )
    p.add_argument("--minutes", type=float, default=30.0, help="training wall-clock budget per run")
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help="train this many steps (rounded down to a multiple of --protocol-checkpoints) instead of the "
        "pilot's wall-clock budget, to match another run's steps when the machine's load differs (the run "
        "records it; --minutes is then not used)",
    )
    p.add_argument("--seeds", nargs="+", type=int, default=[0], help="training seeds")
    p.add_argument("--demos", type=int, default=10)
    p.add_argument("--eval-episodes", type=int, default=50, help="episodes of the final checkpoint (>= 20)")
    p.add_argument("--protocol-checkpoints", type=int, default=10, help="evaluations over the run (DP3: 15)")
    p.add_argument("--threads", type=int, default=None, help="OMP_NUM_THREADS of each process (default: all)")
    p.add_argument("--lr", type=float, default=None, help="learning rate override (a sweep's point)")
    p.add_argument("--tag", default=None, help="suffix of the run's variant name (e.g. lr3e-4)")
    p.add_argument("--output", type=Path, default=Path("outputs/metaworld"))
    p.add_argument("--results", type=Path, default=Path("results/metaworld"))
    p.add_argument("extra", nargs="*", help="more lerobot-train flags for every run")
    args = p.parse_args(argv)
    if args.eval_episodes < PROTOCOL_EPISODES or args.protocol_checkpoints < 1:
        p.error(f"--eval-episodes must be >= {PROTOCOL_EPISODES} and --protocol-checkpoints >= 1")
    if args.steps is not None and args.steps < args.protocol_checkpoints:
        p.error(f"--steps must be >= --protocol-checkpoints ({args.protocol_checkpoints}), got {args.steps}")
    if args.tag is not None and (
        not args.tag or any(c in args.tag for c in "|+/") or args.tag != args.tag.strip()
    ):
        p.error(
            f"--tag must be a non-empty name without '|', '+', '/' or surrounding spaces, got {args.tag!r}"
        )
    tasks = [canonical_task(t) for t in args.tasks]
    seeds = list(range(EVAL_SEED, EVAL_SEED + args.eval_episodes))
    for task in tasks:
        floor = None
        for policy in args.policies:
            for variant in args.frame if policy == "curveflow" else ["-"]:
                name = variant if args.tag is None else f"{variant}+{args.tag}"
                for seed in args.seeds:
                    key = run_key(task=task, policy=policy, variant=name, seed=seed)
                    claim = args.output / task / f"{policy}_{name}_seed{seed}" / "claimed_by_pid"
                    if not claim_run(args.results, key, claim):
                        print(f"[{key}] in the table already (or running elsewhere): skipped", flush=True)
                        continue
                    if floor is None:
                        floor = 100.0 * zero_action_success(task=task, seeds=seeds)
                    start = time.perf_counter()
                    run = one_run(
                        args, task=task, policy=policy, variant=name, frame=variant, seed=seed, floor=floor
                    )
                    run["wall_s"] = round(time.perf_counter() - start, 1)
                    save_run(args.results, key, run)
                    claim.unlink(missing_ok=True)
                    print(
                        f"RESULT {key}: DP3 protocol {run['protocol']:.1f}%, final {run['final_success']:.1f}% "
                        f"on {run['final_episodes']} episodes (doing nothing {floor:.1f}%)",
                        flush=True,
                    )


if __name__ == "__main__":
    main()
