"""Milliseconds per env step with point clouds (physics + depth render + back-projection/crop + FPS).

    uv run python benchmarks/bench_env_step.py [--steps 200]

Prints each stage side by side for N = 512 and 1024 at 128 px, one process, one torch thread.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import torch


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=200)
    a = p.parse_args()
    torch.set_num_threads(1)
    from lerobot_curveflow.envs.fetch import FetchPointCloudEnv

    print(f"{'N':>5s} {'full step ms':>12s} {'physics ms':>10s} {'render ms':>9s} {'to points ms':>12s}")
    for n in (512, 1024):
        env = FetchPointCloudEnv(task="push", num_points=n, render_mode=None)
        env.reset(seed=0)
        zero = np.zeros(4)
        t = time.perf_counter()
        for _ in range(a.steps):
            env.step(zero)
        full = (time.perf_counter() - t) / a.steps * 1e3
        t = time.perf_counter()
        for _ in range(a.steps):
            env._env.step(zero)
        phys = (time.perf_counter() - t) / a.steps * 1e3
        t = time.perf_counter()
        for _ in range(a.steps):
            depth = env.render_depth()
        rend = (time.perf_counter() - t) / a.steps * 1e3
        key = env._points_step.camera_keys[0]
        t = time.perf_counter()
        for _ in range(a.steps):
            env._points_step.points_from_depth({key: depth[None, None]})
        conv = (time.perf_counter() - t) / a.steps * 1e3
        print(f"{n:5d} {full:12.2f} {phys:10.2f} {rend:9.2f} {conv:12.2f}")
        env.close()


if __name__ == "__main__":
    main()
