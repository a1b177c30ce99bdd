"""Success with one point-cloud frame in every two perturbed, on Meta-World checkpoints the benchmark trained.

    uv run python examples/metaworld_perturbed.py --tasks lever-pull --variants gripper gripper+obs1 --seeds 1 2

The paper's Table III asks whether the observation window helps when one frame of it is bad. Each finished
CurveFlow run of ``examples/metaworld_benchmark.py`` (``--output``/<task>/curveflow_<variant>_seed<s>, the
variant being its frame and ``--tag``, e.g. ``gripper+obs1``) has its final checkpoint evaluated again on the
benchmark's layouts (1000.., ``--episodes``) with one frame in every two perturbed (``--env.perturb_every=2``):
1 cm Gaussian noise on every point (``--env.noise_std=0.01``) or 30% of its points dropped and refilled by
repeating kept ones (``--env.drop_fraction=0.3``). The policy replans every ``n_action_steps`` (4) steps, so
which frames it plans from is fixed: phase 0 (``--env.perturb_phase=0``) perturbs the latest frame of every
window it plans from, phase 1 the frames between, which a window of two holds as its older frame and a window
of one never sees. An evaluation that cannot see a perturbed frame is not run (its number is the clean one).
The clean column is the benchmark's own final evaluation, read back. Writes ``--results``.json / .md
(default ``results/metaworld_perturbed``); evaluations are kept under each run's folder
(``eval_perturb_<kind>_phase<p>``) and read back on a rerun.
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
from metaworld_nfe import final_checkpoint  # noqa: E402

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

PERTURB_EVERY = 2
EPISODE_LENGTH = 200  # Meta-World's (the benchmark env's default)
KINDS = {"noise_std": 0.01, "drop_fraction": 0.3}  # --env.<kind>=<value>
PHASES = {0: "latest frame", 1: "older frame"}


def planned_frames(*, n_obs_steps: int, n_action_steps: int, length: int = EPISODE_LENGTH) -> set[int]:
    """The frame indices the policy's windows hold when it plans: it plans at steps 0, a, 2a, ... (a =
    ``n_action_steps``; a bad-frame hold is not modelled) from frames t - m + 1 .. t, the first window
    filled with copies of frame 0."""
    return {max(0, t - back) for t in range(0, length, n_action_steps) for back in range(n_obs_steps)}


def sees_phase(*, n_obs_steps: int, n_action_steps: int, phase: int, every: int = PERTURB_EVERY) -> bool:
    """Whether any window the policy plans from holds a frame that ``--env.perturb_phase=phase`` perturbs."""
    frames = planned_frames(n_obs_steps=n_obs_steps, n_action_steps=n_action_steps)
    return any(f % every == phase % every for f in frames)


def evaluate_perturbed(
    *, checkpoint: Path, task: str, kind: str, phase: int, episodes: int, out: Path, threads: int | None
) -> list[bool]:
    """Per-episode successes with one frame in ``PERTURB_EVERY`` perturbed by ``kind`` (read back when done)."""
    env = {"OMP_NUM_THREADS": str(threads)} if threads else {}
    flags = (
        f"--env.{kind}={KINDS[kind]}",
        f"--env.perturb_every={PERTURB_EVERY}",
        f"--env.perturb_phase={phase}",
    )
    return evaluate(
        checkpoint=checkpoint,
        task=task,
        episodes=episodes,
        out=out,
        env=env,
        log=out.with_suffix(".log"),
        env_flags=flags,
    )[:episodes]


def _rate(successes: list[bool] | None) -> str:
    return "-" if successes is None else f"{100 * sum(successes) / len(successes):.0f}%"


def _row_rate(row: dict, column: str) -> float | None:
    """A row's success rate (%) in a column ("clean" or kind|phase; a column the policy cannot see is clean)."""
    s = (
        row["clean"]
        if column == "clean" or row["success"].get(column) == "clean"
        else row["success"].get(column)
    )
    return None if s is None else 100 * sum(s) / len(s)


def _mean(rates: list[float | None]) -> str:
    return "-" if any(v is None for v in rates) else f"{sum(rates) / len(rates):.1f}%"


def columns() -> list[str]:
    return [f"{kind}|{phase}" for kind in KINDS for phase in PHASES]


def write(table: dict, results: Path) -> None:
    results.parent.mkdir(parents=True, exist_ok=True)
    results.with_suffix(".json").write_text(json.dumps(table, indent=2) + "\n")
    names = {
        "noise_std": f"noise {KINDS['noise_std'] * 100:g} cm",
        "drop_fraction": f"{KINDS['drop_fraction']:.0%} dropped",
    }
    heads = [f"{names[c.split('|')[0]]}, {PHASES[int(c.split('|')[1])]}" for c in columns()]
    lines = [
        "# Meta-World: one point-cloud frame in every two perturbed",
        "",
        "Written by `examples/metaworld_perturbed.py` (do not edit by hand). The final checkpoint of each "
        "CurveFlow run, evaluated on the benchmark's layouts (1000..) with one frame in two perturbed: the "
        "latest frame of every window the policy plans from, or the older one (a window of one frame never "
        "holds it: =, the clean number). Clean: the benchmark's own final evaluation. Cells: success on the "
        "episodes in brackets.",
        "",
        "| task | variant | seed | step | window | clean | " + " | ".join(heads) + " |",
        "|---|---|---|---|---|---|" + "---|" * len(heads),
    ]
    groups: dict[tuple[str, str], list[dict]] = {}
    for key, row in sorted(table["rows"].items()):
        task, variant, seed = key.split("|")
        groups.setdefault((task, variant), []).append(row)
        cells = [f"{_rate(row['clean'])} ({len(row['clean'])})"]
        for c in columns():
            s = row["success"].get(c)
            cells.append("=" if s == "clean" else "-" if s is None else f"{_rate(s)} ({len(s)})")
        lines.append(
            f"| {task} | {variant} | {seed.removeprefix('seed')} | {row['step']} | {row['n_obs_steps']} | "
            + " | ".join(cells)
            + " |"
        )
    lines += ["", "Means over the seeds (each seed's rate weighted equally):", ""]
    lines += [
        "| task | variant | seeds | clean | " + " | ".join(heads) + " |",
        "|---|---|---|---|" + "---|" * len(heads),
    ]
    for (task, variant), rows in sorted(groups.items()):
        cells = [_mean([_row_rate(r, "clean") for r in rows])]
        cells += [_mean([_row_rate(r, c) for r in rows]) for c in columns()]
        lines.append(f"| {task} | {variant} | {len(rows)} | " + " | ".join(cells) + " |")
    lines += ["", f"Commit {table['commit']}, {table['date']}."]
    results.with_suffix(".md").write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", required=True)
    p.add_argument("--variants", nargs="+", default=["gripper"], help="runs' frame[+tag], e.g. gripper+obs1")
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--threads", type=int, default=None, help="OMP_NUM_THREADS of each evaluation")
    p.add_argument("--output", type=Path, default=Path("outputs/metaworld"), help="the benchmark's --output")
    p.add_argument("--results", type=Path, default=Path("results/metaworld_perturbed"))
    args = p.parse_args(argv)

    path = args.results.with_suffix(".json")
    table = json.loads(path.read_text()) if path.exists() else {"rows": {}}
    for task in args.tasks:
        for variant in args.variants:
            for seed in args.seeds:
                run_dir = args.output / task / f"curveflow_{variant}_seed{seed}"
                if not (run_dir / "train").exists():
                    raise SystemExit(f"no finished run {run_dir}: train it with metaworld_benchmark.py first")
                checkpoint, step = final_checkpoint(run_dir)
                own = run_dir / f"eval_{step}"
                if not (own / "eval_info.json").exists():
                    raise SystemExit(f"{own}: the benchmark has not evaluated the final checkpoint yet")
                config = json.loads((checkpoint / "config.json").read_text())
                m, a = int(config["n_obs_steps"]), int(config["n_action_steps"])
                row = {
                    "step": int(step),
                    "n_obs_steps": m,
                    "n_action_steps": a,
                    "clean": _successes(own)[: args.episodes],
                    "success": {},
                }
                for kind in KINDS:
                    for phase in PHASES:
                        column = f"{kind}|{phase}"
                        if not sees_phase(n_obs_steps=m, n_action_steps=a, phase=phase):
                            row["success"][column] = "clean"
                            continue
                        print(f"[{task} {variant} seed {seed}] {kind}, phase {phase}", flush=True)
                        row["success"][column] = evaluate_perturbed(
                            checkpoint=checkpoint,
                            task=task,
                            kind=kind,
                            phase=phase,
                            episodes=args.episodes,
                            out=run_dir / f"eval_perturb_{kind}_phase{phase}",
                            threads=args.threads,
                        )
                table["rows"][f"{task}|{variant}|seed{seed}"] = row
                table.update(commit=_git_commit(), date=datetime.now(UTC).date().isoformat())
                write(table, args.results)
    print(args.results.with_suffix(".md").read_text())


if __name__ == "__main__":
    main()
