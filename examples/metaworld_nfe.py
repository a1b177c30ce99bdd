"""Success against the sampler's number of steps (NFE) on Meta-World, for checkpoints the benchmark trained.

    uv run python examples/metaworld_nfe.py --tasks dial-turn hammer --nfes 1 2 4

Each CurveFlow run that ``examples/metaworld_benchmark.py`` finished (``--output``/<task>/curveflow_<frame>_seed<s>)
has its final checkpoint evaluated again with ``--policy.num_inference_steps=K`` on the benchmark's own
layouts (1000.., ``--episodes`` of them, 50 by default, the final evaluation's episodes): the same weights,
only the ODE sampler's step count changes. The benchmark's own final evaluation (the NFE the run was trained
with, 10) is read back, not redone. Writes ``--results``.json / .md (default ``results/metaworld_nfe``);
evaluations already done are kept under each run's folder (``eval_nfe<K>``) and read back on a rerun.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from datetime import UTC, datetime
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from metaworld_benchmark import _git_commit, _successes, evaluate  # noqa: E402

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def final_checkpoint(run_dir: Path) -> tuple[Path, str]:
    """The run's last checkpoint (its pretrained_model folder) and its folder name (the step, as LeRobot
    writes it)."""
    checkpoints = run_dir / "train" / "checkpoints"
    names = (
        sorted((p.name for p in checkpoints.iterdir() if p.name.isdigit()), key=int)
        if checkpoints.exists()
        else []
    )
    if not names:
        raise FileNotFoundError(
            f"no checkpoint under {checkpoints}: train the run with metaworld_benchmark.py first"
        )
    return checkpoints / names[-1] / "pretrained_model", names[-1]


def evaluate_at(
    *, checkpoint: Path, task: str, nfe: int, episodes: int, out: Path, threads: int | None
) -> list[bool]:
    """Per-episode successes of the checkpoint sampled with ``nfe`` Euler steps (read back when done)."""
    env = {"OMP_NUM_THREADS": str(threads)} if threads else {}
    flags = (f"--policy.num_inference_steps={nfe}", "--policy.inference_time_grid=null")
    return evaluate(
        checkpoint=checkpoint,
        task=task,
        episodes=episodes,
        out=out,
        env=env,
        log=out.with_suffix(".log"),
        extra=flags,
    )[:episodes]


def write(table: dict, results: Path) -> None:
    results.parent.mkdir(parents=True, exist_ok=True)
    results.with_suffix(".json").write_text(json.dumps(table, indent=2) + "\n")
    nfes = sorted({int(k) for row in table["rows"].values() for k in row["success"]})
    lines = [
        "# Meta-World: success against the sampler's steps (NFE)",
        "",
        "Written by `examples/metaworld_nfe.py` (do not edit by hand). The final checkpoint of each CurveFlow "
        "run of `results/metaworld.md`, evaluated on the same layouts (1000..) with the ODE sampler's step "
        "count changed and nothing else; the trained NFE's column is the benchmark's own final evaluation.",
        "",
        "| task | frame | seed | step | " + " | ".join(f"NFE {k}" for k in nfes) + " |",
        "|---|---|---|---|" + "---|" * len(nfes),
    ]
    for key, row in sorted(table["rows"].items()):
        cells = []
        for k in nfes:
            s = row["success"].get(str(k))
            cells.append("-" if s is None else f"{100 * sum(s) / len(s):.0f}% ({len(s)})")
        task, _, frame, seed = key.split("|")
        lines.append(
            f"| {task} | {frame} | {seed.removeprefix('seed')} | {row['step']} | " + " | ".join(cells) + " |"
        )
    lines += ["", f"Commit {table['commit']}, {table['date']}; cells: success (episodes)."]
    results.with_suffix(".md").write_text("\n".join(lines) + "\n")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", required=True)
    p.add_argument("--frame", default="gripper", help="CurveFlow's frame variant of the runs")
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--nfes", nargs="+", type=int, default=[1, 2, 4])
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--threads", type=int, default=None, help="OMP_NUM_THREADS of each evaluation")
    p.add_argument(
        "--output",
        nargs="+",
        type=Path,
        default=[Path("outputs/metaworld")],
        help="the benchmark's --output folder(s); each task is looked up in them in turn",
    )
    p.add_argument("--results", type=Path, default=Path("results/metaworld_nfe"))
    args = p.parse_args()

    path = args.results.with_suffix(".json")
    table = json.loads(path.read_text()) if path.exists() else {"rows": {}}
    for task in args.tasks:
        for seed in args.seeds:
            name = f"curveflow_{args.frame}_seed{seed}"
            run_dir = next(
                (o / task / name for o in args.output if (o / task / name / "train").exists()), None
            )
            if run_dir is None:
                raise SystemExit(f"no finished run {task}/{name} under {[str(o) for o in args.output]}")
            checkpoint, step = final_checkpoint(run_dir)
            trained = json.loads((checkpoint / "config.json").read_text())["num_inference_steps"]
            key = f"{task}|curveflow|{args.frame}|seed{seed}"
            row = table["rows"].setdefault(key, {"step": int(step), "success": {}})
            row["step"] = int(step)
            own = run_dir / f"eval_{step}"
            if (own / "eval_info.json").exists():
                row["success"][str(trained)] = _successes(own)[: args.episodes]
            for nfe in args.nfes:
                if nfe == trained and str(nfe) in row["success"]:
                    continue
                print(f"[{task} seed {seed}] NFE {nfe} on {args.episodes} episodes", flush=True)
                row["success"][str(nfe)] = evaluate_at(
                    checkpoint=checkpoint,
                    task=task,
                    nfe=nfe,
                    episodes=args.episodes,
                    out=run_dir / f"eval_nfe{nfe}",
                    threads=args.threads,
                )
                table.update(commit=_git_commit(), date=datetime.now(UTC).date().isoformat())
                write(table, args.results)
    table.update(commit=_git_commit(), date=datetime.now(UTC).date().isoformat())
    write(table, args.results)
    print(args.results.with_suffix(".md").read_text())


if __name__ == "__main__":
    main()
