"""The README's main job: collect demos in simulation, train CurveFlow, evaluate it, print the success rate.

Everything runs locally and offline through LeRobot's own tools:

1. ``lerobot_curveflow.data.collect``: scripted-expert demonstrations on the Fetch point-cloud env,
   written as a LeRobotDataset v3 (depth images + state + action; camera parameters in meta/).
2. ``lerobot-train --policy.type=curveflow`` on that dataset (no plugin flag: the distribution is found by
   LeRobot's plugin discovery).
3. ``lerobot-eval --policy.path=<checkpoint> --env.type=curveflow_fetch`` on seeds the demos never used
   (demos use seeds 0.., evaluation 1000..), next to the success rate of doing nothing on the same seeds
   (some Fetch starts are already solved), and the result is written into the checkpoint's model card.

The defaults (100 demos, 4000 steps at batch 32, 50 evaluation episodes) are sized to finish in under
20 minutes on a 2-core CPU; the frame is the state's gripper -> goal yaw (``FETCH_FRAME``); the paper-sized run is
``--episodes 100 --steps 50000 --paper-size`` (a GPU is advised for that).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

# Offline, offscreen and quiet by default; callers can override any of these.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

REDUCED_NUM_POINTS = 256
# Fetch's frame: the yaw of the gripper -> goal direction of the state (exact, no network). Against the VN
# frame network on the same demos it generalises to held-out directions (results/README.md, "Held-out sector").
FETCH_FRAME = ["--policy.canonical_network=state"]
REDUCED_POLICY = [
    "--policy.down_dims=[64,128,256]",
    "--policy.dp3_channels=[32,64,128]",
    "--policy.encoder_num_layers=1",
    f"--policy.num_points={REDUCED_NUM_POINTS}",
    "--policy.time_embed_dim=64",
    "--policy.optimizer_lr=1e-3",
    "--policy.scheduler_warmup_steps=200",
]


def _bin(name: str) -> str:
    here = Path(sys.executable).parent / name
    return str(here) if here.exists() else name


def _run(cmd: list[str], *, log: Path, env: dict[str, str] | None = None) -> float:
    """Run a CLI, teeing its output to ``log``; returns the wall time. Raises with the log's tail on failure."""
    print("$ " + "".join(f"{k}={v} " for k, v in (env or {}).items()) + " ".join(cmd), flush=True)
    start = time.perf_counter()
    with log.open("w") as fh:
        proc = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env={**os.environ, **(env or {})},
        )
        assert proc.stdout is not None
        for line in proc.stdout:
            fh.write(line)
            if any(tag in line for tag in ("step:", "Eval", "pc_success", "Error", "error")):
                print("  " + line.rstrip()[-160:], flush=True)
        code = proc.wait()
    if code != 0:
        tail = "".join(log.read_text().splitlines(keepends=True)[-30:])
        raise SystemExit(f"{cmd[0]} failed with exit code {code}; last lines of {log}:\n{tail}")
    return time.perf_counter() - start


def zero_action_success(*, task: str, seeds: list[int], num_points: int, sector: str = "all") -> float:
    """Fraction of episodes already successful when the arm does nothing (the floor to compare against)."""
    import numpy as np

    from lerobot_curveflow.envs.fetch import make_fetch_env

    env = make_fetch_env(task=task, num_points=num_points, sector=sector, render_mode=None)
    wins = 0
    try:
        for seed in seeds:
            env.reset(seed=seed)
            done, success = False, False
            while not done:
                _, _, term, trunc, info = env.step(np.zeros(4, dtype=np.float32))
                success |= bool(info.get("is_success", False))
                done = term or trunc
            wins += success
    finally:
        env.close()
    return wins / len(seeds)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="push", choices=["push", "pick_and_place", "reach"])
    p.add_argument("--episodes", type=int, default=100, help="demonstrations to collect (paper: 100)")
    p.add_argument("--steps", type=int, default=4000, help="training steps")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument(
        "--save-every", type=int, default=None, help="also keep checkpoints every N steps (learning curves)"
    )
    p.add_argument("--seed", type=int, default=1000, help="first evaluation seed (demos use 0..episodes-1)")
    p.add_argument("--output", type=Path, default=Path("outputs/main_job"))
    p.add_argument("--paper-size", action="store_true", help="the config's full-size defaults")
    p.add_argument("--keep", action="store_true", help="reuse an existing dataset in --output")
    p.add_argument(
        "--sector",
        default="all",
        choices=["all", "train", "test"],
        help="directions of block and goal in the demos (train: a held-out-sector experiment)",
    )
    p.add_argument("--eval-sector", default=None, choices=["all", "train", "test"], help="default: --sector")
    p.add_argument("extra", nargs="*", help="more lerobot-train flags, e.g. --policy.flow_schedule=linear")
    args = p.parse_args(argv)

    out: Path = args.output
    data_root = out / "data" / f"fetch_{args.task}"
    train_dir = out / "train"
    eval_dir = out / "eval"
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}

    from lerobot_curveflow.configuration_curveflow import CurveFlowConfig

    num_points = CurveFlowConfig().num_points if args.paper_size else REDUCED_NUM_POINTS

    # 1. Demonstrations.
    start = time.perf_counter()
    if not (args.keep and (data_root / "meta" / "info.json").exists()):
        from lerobot_curveflow.data.collect import collect

        print(f"[1/3] collecting {args.episodes} {args.task} demonstrations into {data_root}", flush=True)
        # Clouds of the policy's size in the dataset's step: the fast reader's cached clouds are then exactly
        # the points the policy's preprocessor would compute from the depth at every step.
        collect(
            task=args.task,
            episodes=args.episodes,
            root=data_root,
            overwrite=True,
            progress=True,
            num_points=num_points,
            sector=args.sector,
        )
    timings["collect_s"] = time.perf_counter() - start

    # 2. Training through lerobot-train.
    shutil.rmtree(train_dir, ignore_errors=True)
    policy_flags = [] if args.paper_size else list(REDUCED_POLICY)
    train_cmd = [
        _bin("lerobot-train"),
        "--policy.type=curveflow",
        f"--dataset.repo_id=local/curveflow_fetch_{args.task}",
        f"--dataset.root={data_root}",
        f"--output_dir={train_dir}",
        f"--steps={args.steps}",
        f"--batch_size={args.batch_size}",
        f"--save_freq={args.save_every or args.steps}",
        f"--log_freq={max(1, args.steps // 15)}",
        "--env_eval_freq=0",
        "--num_workers=0",
        "--seed=0",
        "--wandb.enable=false",
        "--policy.push_to_hub=false",
        "--policy.device=cpu",
        *FETCH_FRAME,
        *policy_flags,
        *args.extra,
    ]
    print(f"[2/3] training for {args.steps} steps", flush=True)
    # Dataset items from memory, each frame's cloud computed once (lerobot_curveflow/data/fast_reader.py).
    timings["train_s"] = _run(train_cmd, log=out / "train.log", env={"CURVEFLOW_FAST_READER": "1"})
    checkpoint = train_dir / "checkpoints" / "last" / "pretrained_model"

    # 3. Evaluation through lerobot-eval, and the do-nothing floor on the same seeds.
    eval_sector = args.eval_sector or args.sector
    shutil.rmtree(eval_dir, ignore_errors=True)
    eval_cmd = [
        _bin("lerobot-eval"),
        f"--policy.path={checkpoint}",
        "--env.type=curveflow_fetch",
        f"--env.task={args.task}",
        f"--env.sector={eval_sector}",
        f"--eval.n_episodes={args.eval_episodes}",
        "--eval.batch_size=1",
        f"--seed={args.seed}",
        f"--output_dir={eval_dir}",
        "--policy.device=cpu",
        # The env samples its clouds to the policy's N (the preprocessor would resample them anyway).
        f"--env.num_points={num_points}",
    ]
    print(f"[3/3] evaluating on {args.eval_episodes} episodes (seeds {args.seed}..)", flush=True)
    timings["eval_s"] = _run(eval_cmd, log=out / "eval.log")
    info = json.loads((eval_dir / "eval_info.json").read_text())
    success = float(info["overall"]["pc_success"])
    seeds = list(range(args.seed, args.seed + args.eval_episodes))
    floor = 100.0 * zero_action_success(
        task=args.task, seeds=seeds, num_points=num_points, sector=eval_sector
    )

    from lerobot_curveflow import hub

    hub.write_model_card(checkpoint, eval_results=hub.eval_results_from_file(eval_dir / "eval_info.json"))
    summary = {
        "task": args.task,
        "episodes": args.episodes,
        "steps": args.steps,
        "batch_size": args.batch_size,
        "eval_episodes": args.eval_episodes,
        "sector": args.sector,
        "eval_sector": eval_sector,
        "success_rate_pct": success,
        "zero_action_success_pct": floor,
        **{k: round(v, 1) for k, v in timings.items()},
        "checkpoint": str(checkpoint),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    print(
        f"SUCCESS RATE ({args.task}{'' if eval_sector == 'all' else f', sector {eval_sector}'}, {args.eval_episodes} episodes, seeds {seeds[0]}-{seeds[-1]}): {success:.1f}% "
        f"(doing nothing: {floor:.1f}%)"
    )


if __name__ == "__main__":
    main()
