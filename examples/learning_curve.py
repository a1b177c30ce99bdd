"""Success rate against training wall-clock: evaluate every checkpoint of a lerobot-train run.

    uv run python examples/learning_curve.py --run outputs/main_job/train --label "CurveFlow (default)" \\
        --task push --out results/learning_curve.json
    uv run python examples/learning_curve.py --plot results/learning_curve.json --png results/learning_curve.png

For each ``checkpoints/<step>/pretrained_model`` of the run (or, with ``--at-minutes 5,10,20``, the last one
saved at or before each mark; with ``--at-steps 1000,4000``, those steps), ``lerobot-eval`` on ``--episodes`` seeds from
``--seed`` (50 held-out seeds from 1000 by default), and the training minutes at that step, read from the
run's log (``--log``, default ``<run>/../train.log``: the time from "Start offline training" to "Checkpoint
policy after step N"; whole seconds; a resumed run: its logs in order, the minutes continued from the
checkpoint it resumed from). Results are appended to ``--out`` (one JSON list for all curves), with the success of doing
nothing on the same seeds. ``--plot`` draws every curve of such a file (one panel per task) as a PNG.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
from collections import Counter
from datetime import datetime
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

# lerobot-train's log lines carry a timestamp; "Checkpoint policy after step N" carries the exact step (its
# periodic "step:4K" lines round the step).
STAMP = re.compile(
    r"INFO (\d{4}-\d\d-\d\d \d\d:\d\d:\d\d) .*?(Start offline training|Checkpoint policy after step (\d+))"
)


def minutes_at_steps(*logs: Path) -> dict[int, float]:
    """Training minutes at each saved checkpoint's step, from lerobot-train's log, or from the logs of a run
    and its resumptions (``--resume=true``) in order: a resumed run goes on from its latest checkpoint, so
    its minutes continue from that checkpoint's (the time between the stop and the resumption, and the
    steps after the latest checkpoint that the stop lost, are not training time of any saved step)."""
    out: dict[int, float] = {}
    for log in logs:
        start, offset = None, 0.0
        for line in log.read_text(errors="replace").splitlines():
            m = STAMP.search(line)
            if not m:
                continue
            t = datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S")
            if m.group(2).startswith("Start"):
                start, offset = t, (out[max(out)] if out else 0.0)
            elif start is not None:
                out[int(m.group(3))] = offset + (t - start).total_seconds() / 60.0
        if start is None:
            raise ValueError(f"{log}: no 'Start offline training' line (is it a lerobot-train log?)")
    return out


def choose_checkpoints(
    saved: list[int],
    minutes: dict[int, float],
    *,
    at_minutes: list[float] | None = None,
    at_steps: list[int] | None = None,
) -> list[int]:
    """The saved steps to evaluate: all of them, or per minute mark the last one saved at or before it, or
    exactly the steps of ``at_steps`` (an error naming those the run did not save)."""
    if at_minutes and at_steps:
        raise ValueError("give --at-minutes or --at-steps, not both")
    if at_steps:
        missing = sorted(set(at_steps) - set(saved))
        if missing:
            raise ValueError(f"the run saved no checkpoint at steps {missing} (it saved {saved})")
        return sorted(set(at_steps))
    if not at_minutes:
        return list(saved)
    chosen: list[int] = []
    for mark in at_minutes:
        before = [s for s in saved if minutes.get(s, float("inf")) <= mark + 1e-9]
        if before and before[-1] not in chosen:
            chosen.append(before[-1])
    return chosen


def evaluate(checkpoint: Path, *, task: str, episodes: int, seed: int, out: Path, extra: list[str]) -> float:
    exe = Path(sys.executable).parent / "lerobot-eval"
    config = json.loads((checkpoint / "config.json").read_text())
    # The env samples its clouds to the policy's N (as the main job does); other policies ignore the points.
    points = [f"--env.num_points={config['num_points']}"] if "num_points" in config else []
    cmd = [
        str(exe if exe.exists() else "lerobot-eval"),
        f"--policy.path={checkpoint}",
        "--env.type=curveflow_fetch",
        f"--env.task={task}",
        f"--eval.n_episodes={episodes}",
        "--eval.batch_size=1",
        f"--seed={seed}",
        f"--output_dir={out}",
        "--policy.device=cpu",
        *points,
        *extra,
    ]
    # An evaluation already made by the same command (checkpoint, seeds, flags) is read, not run again, so a
    # curve can be evaluated in parts while its run still trains.
    # The weights' size and time stamp are part of the key: a run trained again in the same folder is evaluated again.
    weights = [
        (w.name, w.stat().st_size, w.stat().st_mtime_ns) for w in sorted(checkpoint.glob("*.safetensors"))
    ]
    key = {"command": cmd[1:], "weights": [list(w) for w in weights]}
    made = out / "eval_command.json"
    if not ((out / "eval_info.json").exists() and made.exists() and json.loads(made.read_text()) == key):
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        made.write_text(json.dumps(key))
    return float(json.loads((out / "eval_info.json").read_text())["overall"]["pc_success"])


def curve(args: argparse.Namespace) -> None:
    sys.path.insert(0, str(Path(__file__).parent))
    from main_job import zero_action_success

    run = Path(args.run)
    logs = [Path(x) for x in args.log] if args.log else [run.parent / "train.log"]
    minutes = minutes_at_steps(*logs)
    saved = sorted(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit())
    steps = choose_checkpoints(saved, minutes, at_minutes=args.at_minutes, at_steps=args.at_steps)
    seeds = list(range(args.seed, args.seed + args.episodes))
    floor = 100.0 * zero_action_success(task=args.task, seeds=seeds, num_points=256)
    points = []
    for step in steps:
        ck = run / "checkpoints" / f"{step:06d}" / "pretrained_model"
        pct = evaluate(ck, task=args.task, episodes=args.episodes, seed=args.seed,
                       out=run / args.eval_dir / f"{step:06d}", extra=args.extra)  # fmt: skip
        mins = minutes.get(step, float("nan"))
        points.append({"step": step, "minutes": round(mins, 2), "success_pct": pct})
        print(
            f"{args.label}: step {step} ({mins:.1f} min) {pct:.1f}% (doing nothing {floor:.1f}%)", flush=True
        )
    record = {"label": args.label, "task": args.task, "seeds": [seeds[0], seeds[-1]], "zero_action_pct": floor,
              "points": points, "run": str(run), "eval_dir": args.eval_dir, "extra": args.extra}  # fmt: skip
    out = Path(args.out)
    data = json.loads(out.read_text()) if out.exists() else []
    data = [d for d in data if not (d["label"] == args.label and d["task"] == args.task)] + [record]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(data, indent=2))


# One colour per method, the same in every panel and file; a method's runs differ by line style. A label
# belongs to the longest key it starts with; other labels get the colours no method uses.
METHOD_COLOURS = {
    "CurveFlow, state frame": "tab:blue",
    "CurveFlow, VN frame network": "tab:green",
    "CurveFlow, equivariant transformer": "tab:purple",
    "LeRobot diffusion": "tab:red",
}
SPARE_COLOURS = ("tab:orange", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")
RUN_STYLES = (("-", "o"), ("--", "s"), (":", "^"), ("-.", "D"))
THREADS_IN_LABEL = re.compile(r",?\s*\b(\d+) (?:torch )?threads?\b")


def _method(label: str) -> str:
    keys = [k for k in METHOD_COLOURS if label.startswith(k)]
    return max(keys, key=len) if keys else label


def _threads(record: dict) -> tuple[int | None, str]:
    """A curve's torch threads (its ``threads`` field, else a "N thread(s)" in its label) and its label without them."""
    label = record["label"]
    m = THREADS_IN_LABEL.search(label)
    if m:
        label = THREADS_IN_LABEL.sub("", label).replace("()", "").replace("( ", "(").strip(" ,")
    threads = record.get("threads", int(m.group(1)) if m else None)
    return threads, label


def plot(path: Path, png: Path, title: str | None = None) -> None:
    """Draw every curve of a results file, one panel per task; needs no run, checkpoint or evaluation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = json.loads(path.read_text())
    tasks = sorted({d["task"] for d in data}, key=lambda t: (t != "push", t))  # Push first
    spare = iter(SPARE_COLOURS)
    colours = dict(METHOD_COLOURS)
    for d in data:
        if _method(d["label"]) not in colours:
            colours[_method(d["label"])] = next(spare, "black")
    # The thread count is said once, on the axis; a curve trained with another count says so in its label.
    counts = Counter(_threads(d)[0] for d in data if _threads(d)[0] is not None)
    usual = counts.most_common(1)[0][0] if counts else None
    if usual is None:
        xlabel = "training wall-clock (min)"
    else:
        xlabel = f"training wall-clock (min; {usual} torch thread{'s' if usual != 1 else ''} per run"
        xlabel += ")" if len(counts) == 1 else " unless marked)"
    fig, axes = plt.subplots(1, len(tasks), figsize=(6.5 * len(tasks), 6), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        floor, runs = None, Counter()
        for d in (d for d in data if d["task"] == task):
            threads, label = _threads(d)
            if threads is not None and threads != usual:
                label += f" [{threads} thread{'s' if threads != 1 else ''}]"
            method = _method(d["label"])
            ls, marker = RUN_STYLES[runs[method] % len(RUN_STYLES)]
            runs[method] += 1
            xs = [p["minutes"] for p in d["points"]]
            ax.plot(xs, [p["success_pct"] for p in d["points"]], color=colours[method], ls=ls, marker=marker,
                    label=label)  # fmt: skip
            floor = d["zero_action_pct"]
        if floor is not None:
            ax.axhline(floor, color="grey", ls="--", label=f"doing nothing ({floor:.0f}%)")
        ax.set(title=f"Fetch {task} (50 held-out seeds)", ylabel="success (%)", ylim=(0, 103), xlabel=xlabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.14))  # below: curves stay visible
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    print(f"wrote {png}")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", help="a lerobot-train output_dir with checkpoints/")
    p.add_argument(
        "--log",
        nargs="+",
        default=None,
        help="the run's lerobot-train log, then those of its resumptions in order (default: <run>/../train.log)",
    )
    p.add_argument("--label", default="CurveFlow")
    p.add_argument("--task", default="push")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--out", default="results/learning_curve.json")
    p.add_argument(
        "--at-minutes",
        type=lambda text: [float(x) for x in text.split(",")],
        default=None,
        help="evaluate only the last checkpoint at or before each of these training minutes, e.g. 5,10,20,40,60",
    )
    p.add_argument(
        "--at-steps",
        type=lambda text: [int(x) for x in text.split(",")],
        default=None,
        help="evaluate only these saved steps, e.g. 1000,2000,4000 (to compare runs at equal steps)",
    )
    p.add_argument(
        "--eval-dir",
        default="curve_eval",
        help="folder of the run that holds each evaluation (another name keeps the earlier evaluations, e.g. "
        "when re-evaluating with other lerobot-eval flags)",
    )
    p.add_argument(
        "--plot",
        default=None,
        help="plot only: draw the curves of this JSON file into --png (no training, no evaluation)",
    )
    p.add_argument("--png", default="results/learning_curve.png")
    p.add_argument("--title", default=None, help="figure title of --plot (e.g. the evaluation setting)")
    a, a.extra = p.parse_known_args(argv)  # anything else goes to lerobot-eval (e.g. --env.sector=test)
    if a.plot:
        plot(Path(a.plot), Path(a.png), a.title)
    elif a.run:
        curve(a)
    else:
        p.error("give --run (evaluate a run) or --plot (draw a results file)")


if __name__ == "__main__":
    main()
