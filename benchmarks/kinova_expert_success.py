"""Success rate of the Kinova twin's scripted experts, per task and split (and with the yaw forced to 0).

    OMP_NUM_THREADS=1 uv run python benchmarks/kinova_expert_success.py [--seeds 100] [--task battery_slot]
        [--split train unseen] [--yaw-zero] [--json out.json]

Seeds 0..N-1, the same episodes the collector records (``run_expert_episode``, through the robot's safety
layer) without rendering the camera. ``--yaw-zero`` also runs the expert with its tool yaw forced to 0 on
the tasks where orientation matters. ``--target-error MM DEG`` also runs the expert seeing the target
fixture off by a fixed error per episode, normal with standard deviation MM millimetres per horizontal axis
and DEG degrees in yaw (seeded by the episode): how precisely a policy must locate the target for the
expert's own motions to succeed. Prints one line per run and the failed seeds.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def target_error(seed: int, *, mm: float, deg: float) -> tuple[float, float, float]:
    """The fixed error (dx, dy in metres, dyaw in rad) of episode ``seed`` at these standard deviations."""
    rng = np.random.default_rng([seed, 20261221])
    dx, dy = rng.normal(0.0, mm / 1000.0, 2)
    return float(dx), float(dy), float(np.radians(rng.normal(0.0, deg)))


def measure(
    *, task: str, split: str, seeds: range, force_yaw_zero: bool, error: tuple[float, float] = (0.0, 0.0)
) -> dict:
    """{task, split, yaw_zero, target_error_mm_deg, successes, episodes, rate, failed_seeds, seconds}."""
    from lerobot_curveflow.robots.kinova_gen3 import KinovaGen3, KinovaGen3Config
    from lerobot_curveflow.robots.kinova_gen3.collect import run_expert_episode

    config = KinovaGen3Config(
        twin_realtime=False, calibration_dir=Path(tempfile.mkdtemp()), task=task, task_split=split
    )
    robot = KinovaGen3(config)
    robot.connect()
    t0 = time.monotonic()
    failed = []
    try:
        for s in seeds:
            off = target_error(s, mm=error[0], deg=error[1])
            if not run_expert_episode(
                robot, seed=s, observe_camera=False, force_yaw_zero=force_yaw_zero, target_error=off
            ):
                failed.append(s)
    finally:
        robot.disconnect()
    n = len(seeds)
    return {
        "task": task,
        "split": split,
        "yaw_zero": force_yaw_zero,
        "target_error_mm_deg": list(error),
        "twin_tracking": config.twin_tracking,
        "successes": n - len(failed),
        "episodes": n,
        "rate": (n - len(failed)) / n,
        "failed_seeds": failed,
        "seconds": round(time.monotonic() - t0, 1),
    }


def main() -> None:
    from lerobot_curveflow.robots.kinova_gen3.tasks import SPLITS, TASK_NAMES, get_task

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=100)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--task", nargs="*", default=list(TASK_NAMES), choices=TASK_NAMES)
    p.add_argument("--split", nargs="*", default=["train"], choices=SPLITS)
    p.add_argument(
        "--yaw-zero", action="store_true", help="also with the yaw forced to 0 (orientation tasks)"
    )
    p.add_argument(
        "--target-error",
        nargs=2,
        type=float,
        action="append",
        default=[],
        metavar=("MM", "DEG"),
        help="also with the target seen off by N(0, MM mm) per axis and N(0, DEG deg) in yaw (repeatable)",
    )
    p.add_argument("--json", default=None, help="append the results (one JSON object per line)")
    a = p.parse_args()
    logging.disable(logging.WARNING)  # the watchdog's stop after each episode
    seeds = range(a.first_seed, a.first_seed + a.seeds)
    for task in a.task:
        runs = [(False, (0.0, 0.0))]
        runs += [(True, (0.0, 0.0))] if a.yaw_zero and get_task(task).orientation_matters else []
        runs += [(False, tuple(e)) for e in a.target_error if any(e)]
        for split in a.split:
            for yaw_zero, error in runs:
                r = measure(task=task, split=split, seeds=seeds, force_yaw_zero=yaw_zero, error=error)
                kind = (
                    "yaw 0"
                    if yaw_zero
                    else f"off {error[0]:g} mm {error[1]:g} deg"
                    if any(error)
                    else "expert"
                )
                print(
                    f"{task:15s} {split:7s} {kind:18s} "
                    f"{r['successes']:4d}/{r['episodes']} = {100 * r['rate']:5.1f}%  ({r['seconds']} s)  "
                    f"failed: {r['failed_seeds'][:20]}",
                    flush=True,
                )
                if a.json:
                    with open(a.json, "a") as f:
                        f.write(json.dumps(r) + "\n")


if __name__ == "__main__":
    main()
