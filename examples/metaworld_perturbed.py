"""Success with one point-cloud frame in every two perturbed, on Meta-World checkpoints the benchmark trained.

    uv run python examples/metaworld_perturbed.py --tasks lever-pull --variants gripper gripper+obs1 --seeds 1 2

The paper's Table III asks whether the observation window helps when one frame of it is bad. Each finished
CurveFlow run of ``examples/metaworld_benchmark.py`` (``--output``/<task>/curveflow_<variant>_seed<s>, the
variant being its frame and ``--tag``, e.g. ``gripper+obs1``) has its final checkpoint evaluated again on the
benchmark's layouts (1000.., ``--episodes``) with one frame in every two perturbed (``--env.perturb_every=2``):
1 cm Gaussian noise on every point (``--env.noise_std=0.01``) or 30% of its points dropped and refilled by
repeating kept ones (``--env.drop_fraction=0.3``).

Which frames the policy plans from is fixed: it replans every ``n_action_steps`` (a, even) steps, at steps
0, a, 2a, ..., from its window of the last ``n_obs_steps`` (m <= 2) frames, the first window being copies of
the reset frame (step 0). Phase 0 (``--env.perturb_phase=0``) perturbs the even steps: the latest frame of
every window (the first window's copies too). Phase 1 perturbs the odd steps: the older frame of every
window of two after the first; a window of one never holds one, so that evaluation is not run (its number
is the clean one). So a window of one plans from a perturbed frame every time at phase 0 and never at
phase 1, a window of two from one perturbed frame of two at either phase: the like-for-like comparison is
the mean over the two phases. The clean column is the benchmark's own final evaluation, read back.

Writes ``--results``.json / .md (default ``results/metaworld_perturbed``). Each evaluation is kept under its
run's folder (``eval_perturb_<kind>_phase<p>``) with ``perturbation.json`` (its flags, episodes and the commit
it started at) and read back on a rerun only when its flags and episodes match.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import shutil
import sys
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from metaworld_benchmark import _git_commit, _locked, _successes, evaluate, load_table  # noqa: E402
from metaworld_nfe import final_checkpoint  # noqa: E402

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

PERTURB_EVERY = 2
EPISODE_LENGTH = 200  # Meta-World's (the benchmark env's default)
KINDS = {"noise_std": 0.01, "drop_fraction": 0.3}  # --env.<kind>=<value>
KIND_NAMES = {"noise_std": "noise 1 cm", "drop_fraction": "30% dropped"}
PHASES = {0: "latest frame", 1: "older frame"}


def planned_frames(*, n_obs_steps: int, n_action_steps: int, length: int = EPISODE_LENGTH) -> set[int]:
    """The frame (step) indices the policy's windows hold when it plans: at steps 0, a, 2a, ... (a =
    ``n_action_steps``; the hold of an empty frame is not modelled: the Meta-World env repeats its last good
    cloud instead) from frames t - m + 1 .. t, the first window filled with copies of frame 0."""
    return {max(0, t - back) for t in range(0, length, n_action_steps) for back in range(n_obs_steps)}


def sees_phase(*, n_obs_steps: int, n_action_steps: int, phase: int, every: int = PERTURB_EVERY) -> bool:
    """Whether any window the policy plans from holds a frame that ``--env.perturb_phase=phase`` perturbs."""
    frames = planned_frames(n_obs_steps=n_obs_steps, n_action_steps=n_action_steps)
    return any(f % every == phase % every for f in frames)


def check_schedule(*, n_obs_steps: int, n_action_steps: int, run: Path) -> None:
    """The columns' names (latest / older frame) hold for windows of 1-2 frames replanned at even steps."""
    if n_action_steps % PERTURB_EVERY or not 1 <= n_obs_steps <= 2:
        raise SystemExit(
            f"{run}: n_obs_steps={n_obs_steps}, n_action_steps={n_action_steps}; this table's columns (the latest "
            f"or the older frame of each window) need n_obs_steps 1 or 2 and n_action_steps a multiple of "
            f"{PERTURB_EVERY}"
        )


def perturbation_flags(kind: str, phase: int) -> list[str]:
    return [
        f"--env.{kind}={KINDS[kind]}",
        f"--env.perturb_every={PERTURB_EVERY}",
        f"--env.perturb_phase={phase}",
    ]


def evaluate_perturbed(
    *, checkpoint: Path, task: str, kind: str, phase: int, episodes: int, out: Path, threads: int | None
) -> tuple[list[bool], str]:
    """Per-episode successes with one frame in ``PERTURB_EVERY`` perturbed by ``kind``, and the commit the
    evaluation started at; an evaluation in ``out`` is read back when its flags and episodes match."""
    wanted = {"flags": perturbation_flags(kind, phase), "episodes": episodes}
    record = out / "perturbation.json"
    stored = json.loads(record.read_text()) if record.exists() else {}
    if {k: stored.get(k) for k in wanted} == wanted and (out / "eval_info.json").exists():
        return _successes(out)[:episodes], stored["commit"]
    shutil.rmtree(out, ignore_errors=True)  # none, or other settings: evaluated again
    print(f"[{checkpoint}] {' '.join(wanted['flags'])} on {episodes} episodes", flush=True)
    commit = _git_commit()
    successes = evaluate(
        checkpoint=checkpoint,
        task=task,
        episodes=episodes,
        out=out,
        env={"OMP_NUM_THREADS": str(threads)} if threads else {},
        log=out.with_suffix(".log"),
        env_flags=tuple(wanted["flags"]),
    )
    record.write_text(json.dumps({**wanted, "commit": commit}))
    return successes[:episodes], commit


@contextmanager
def _only_one(run: Path):
    """One evaluating command per run folder (a second would delete the first's evaluation in progress)."""
    with open(run / "perturbed.lock", "w") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise SystemExit(f"{run}: another metaworld_perturbed.py is evaluating this run") from None
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def columns() -> list[str]:
    return [f"{kind}|{phase}" for kind in KINDS for phase in PHASES]


def _row_rate(row: dict, column: str) -> float | None:
    """A row's success rate (%) in a column ("clean" or kind|phase; a column its windows cannot see is clean)."""
    s = (
        row["clean"]
        if column == "clean" or row["success"].get(column) == "clean"
        else row["success"].get(column)
    )
    return None if not s else 100 * sum(s) / len(s)


def _cell(row: dict, column: str) -> str:
    if column != "clean" and row["success"].get(column) == "clean":
        return "="
    rate = _row_rate(row, column)
    s = row["clean"] if column == "clean" else row["success"].get(column)
    return "-" if rate is None else f"{rate:.0f}% ({len(s)})"


def _mean(rates: list[float | None]) -> str:
    return "-" if not rates or any(v is None for v in rates) else f"{sum(rates) / len(rates):.1f}%"


def _row_order(key: str) -> tuple:
    task, variant, seed = key.split("|")
    return task, variant, int(seed.removeprefix("seed"))


def write(table: dict, results: Path) -> None:
    results.parent.mkdir(parents=True, exist_ok=True)
    results.with_suffix(".json").write_text(json.dumps(table, indent=2) + "\n")
    heads = [f"{KIND_NAMES[c.split('|')[0]]}, {PHASES[int(c.split('|')[1])]}" for c in columns()]
    lines = [
        "# Meta-World: one point-cloud frame in every two perturbed",
        "",
        "Written by `examples/metaworld_perturbed.py` (do not edit by hand). The final checkpoint of each "
        "CurveFlow run, evaluated on the benchmark's layouts (1000..) with one frame in two perturbed: the "
        "latest frame of every window the policy plans from, or the older one (a window of one frame never "
        "holds it: =, the clean number). Clean: the benchmark's own final evaluation. Cells: success (episodes).",
        "",
        "| task | variant | seed | step | window | replans every | clean | " + " | ".join(heads) + " |",
        "|---|---|---|---|---|---|---|" + "---|" * len(heads),
    ]
    keys = sorted(table["rows"], key=_row_order)
    groups: dict[tuple[str, str], list[dict]] = {}
    for key in keys:
        row = table["rows"][key]
        task, variant, seed = key.split("|")
        groups.setdefault((task, variant), []).append(row)
        cells = [_cell(row, c) for c in ["clean", *columns()]]
        lines.append(
            f"| {task} | {variant} | {seed.removeprefix('seed')} | {row['step']} | {row['n_obs_steps']} | "
            f"{row['n_action_steps']} | " + " | ".join(cells) + " |"
        )
    lines += [
        "",
        "Means over the seeds (each seed's rate weighted equally). A window of one plans from a perturbed frame "
        "every time at the latest frame's phase and never at the other, a window of two from one perturbed "
        "frame in two at either: the like-for-like number is the mean over the two phases.",
        "",
        "| task | variant | seeds | clean | "
        + " | ".join(heads)
        + " | "
        + " | ".join(f"{KIND_NAMES[k]}, mean of the two" for k in KINDS)
        + " |",
        "|---|---|---|---|" + "---|" * (len(heads) + len(KINDS)),
    ]
    for (task, variant), rows in sorted(groups.items()):
        cells = [_mean([_row_rate(r, c) for r in rows]) for c in ["clean", *columns()]]
        for kind in KINDS:
            per_seed = [_row_rate(r, f"{kind}|{p}") for r in rows for p in PHASES]
            cells.append(_mean(per_seed))
        lines.append(f"| {task} | {variant} | {len(rows)} | " + " | ".join(cells) + " |")
    lines += ["", "Commits (the run's training; the perturbed evaluations'):", ""]
    for key in keys:
        row = table["rows"][key]
        evaluated = sorted(set(row["commits"].values()))
        lines.append(
            f"- {key.replace('|', ' ')}: trained at {row['trained_commit'] or 'not recorded'}; evaluated at "
            f"{', '.join(evaluated) or '-'}"
        )
    lines += ["", f"Table written at {table['commit']}, {table['date']}."]
    results.with_suffix(".md").write_text("\n".join(lines) + "\n")


def evaluate_run(args, *, task: str, variant: str, seed: int, trained_commit: str | None) -> dict:
    """The row of one finished run: its clean final evaluation and the perturbed ones."""
    run_dir = args.output / task / f"curveflow_{variant}_seed{seed}"
    if not (run_dir / "train_done.json").exists():
        raise SystemExit(f"no finished run {run_dir}: train it with metaworld_benchmark.py first")
    checkpoint, step = final_checkpoint(run_dir)
    own = run_dir / f"eval_{step}"
    if not (own / "eval_info.json").exists():
        raise SystemExit(f"{own}: the benchmark has not evaluated the final checkpoint yet")
    config = json.loads((checkpoint / "config.json").read_text())
    m, a = int(config["n_obs_steps"]), int(config["n_action_steps"])
    check_schedule(n_obs_steps=m, n_action_steps=a, run=run_dir)
    row = {
        "step": int(step),
        "n_obs_steps": m,
        "n_action_steps": a,
        "clean": _successes(own)[: args.episodes],
        "trained_commit": trained_commit,
        "success": {},
        "commits": {},
    }
    with _only_one(run_dir):
        for kind in KINDS:
            for phase in PHASES:
                column = f"{kind}|{phase}"
                if not sees_phase(n_obs_steps=m, n_action_steps=a, phase=phase):
                    row["success"][column] = "clean"
                    continue
                row["success"][column], row["commits"][column] = evaluate_perturbed(
                    checkpoint=checkpoint,
                    task=task,
                    kind=kind,
                    phase=phase,
                    episodes=args.episodes,
                    out=run_dir / f"eval_perturb_{kind}_phase{phase}",
                    threads=args.threads,
                )
    return row


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", required=True)
    p.add_argument("--variants", nargs="+", default=["gripper"], help="runs' frame[+tag], e.g. gripper+obs1")
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--threads", type=int, default=None, help="OMP_NUM_THREADS of each evaluation")
    p.add_argument("--output", type=Path, default=Path("outputs/metaworld"), help="the benchmark's --output")
    p.add_argument(
        "--benchmark", type=Path, default=Path("results/metaworld"), help="the benchmark's --results"
    )
    p.add_argument("--results", type=Path, default=Path("results/metaworld_perturbed"))
    args = p.parse_args(argv)

    trained = load_table(args.benchmark)["runs"]
    for task in args.tasks:
        for variant in args.variants:
            for seed in args.seeds:
                record = trained.get(f"{task}|curveflow|{variant}|seed{seed}", {})
                row = evaluate_run(
                    args, task=task, variant=variant, seed=seed, trained_commit=record.get("commit")
                )
                with _locked(args.results):  # other commands may write other rows
                    path = args.results.with_suffix(".json")
                    table = json.loads(path.read_text()) if path.exists() else {"rows": {}}
                    table["rows"][f"{task}|{variant}|seed{seed}"] = row
                    table.update(commit=_git_commit(), date=datetime.now(UTC).date().isoformat())
                    write(table, args.results)
    print(args.results.with_suffix(".md").read_text())


if __name__ == "__main__":
    main()
