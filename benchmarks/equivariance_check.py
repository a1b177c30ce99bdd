"""Equivariance of a trained checkpoint on real env observations, in float32 and float64.

    uv run python benchmarks/equivariance_check.py --checkpoint outputs/main_job/train/checkpoints/last/pretrained_model

Drives Fetch episodes with the scripted expert, and for every observation window runs the checkpoint's own
preprocessor, ``predict_action_chunk`` (fixed noise) and postprocessor twice: on the observation and on the
observation moved by a random rigid motion of the policy's group (a rotation about gravity for so2, any
rotation for se3, plus a translation). Reports the relative error ``|pi(T o) - T pi(o)| / |pi(o)|`` over the
chunks (median and max).
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import torch

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def windows(task: str, episodes: int, num_points: int, seed: int = 700) -> list[dict[str, torch.Tensor]]:
    """Observation windows (1, 2, ...) of expert episodes, as lerobot-eval would give them."""
    from lerobot_curveflow.envs.experts import make_expert
    from lerobot_curveflow.envs.fetch import FetchPointCloudEnv

    env = FetchPointCloudEnv(task=task, num_points=num_points, render_mode=None)
    expert = make_expert(task)
    out = []
    try:
        for ep in range(episodes):
            obs, _ = env.reset(seed=seed + ep)
            expert.reset()
            prev = obs
            for t in range(30):
                if t % 3 == 0:
                    out.append(
                        {
                            "observation.points": torch.from_numpy(np.stack([prev["points"], obs["points"]]))[
                                None
                            ],
                            "observation.state": torch.from_numpy(
                                np.stack([prev["agent_pos"], obs["agent_pos"]])
                            )[None],
                        }
                    )
                prev = obs
                obs, *_ = env.step(expert(env.privileged_obs()))
    finally:
        env.close()
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--task", default="push")
    p.add_argument("--episodes", type=int, default=3)
    a = p.parse_args(argv)

    from lerobot.policies.factory import make_pre_post_processors

    import lerobot_curveflow  # noqa: F401  (registers the policy type and steps)
    from lerobot_curveflow.geometry.rotations import random_rotation, random_yaw
    from lerobot_curveflow.modeling_curveflow import CurveFlowPolicy

    policy = CurveFlowPolicy.from_pretrained(a.checkpoint).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=a.checkpoint)
    obs = windows(a.task, a.episodes, policy.config.num_points)
    draw = random_yaw if policy.config.canonical_group == "so2" else random_rotation
    gen = torch.Generator().manual_seed(0)
    print(f"{len(obs)} windows of {a.task}, group {policy.config.canonical_group}")
    for dtype in (torch.float32, torch.float64):
        policy.to(dtype)
        errs = []
        for o in obs:
            rot = draw(1, generator=gen, dtype=torch.float64)[0]
            trans = torch.randn(3, generator=gen, dtype=torch.float64) * 0.2
            moved = {
                "observation.points": o["observation.points"].double() @ rot.T + trans,
                "observation.state": o["observation.state"].double().clone(),
            }
            for sl in (slice(0, 3), slice(3, 6)):
                moved["observation.state"][..., sl] = o["observation.state"][..., sl].double() @ rot.T + trans

            def run(x, dtype=dtype):
                x = pre({k: v.to(dtype) for k, v in x.items()})
                x = {
                    k: v.to(dtype) if torch.is_tensor(v) and v.is_floating_point() else v
                    for k, v in x.items()
                }
                noise = torch.randn(1, policy.config.horizon, 4, generator=torch.Generator().manual_seed(1))
                return post(policy.predict_action_chunk(x, noise=noise.to(dtype))).double()

            base, got = run(o), run(moved)
            want = base.clone()
            want[..., :3] = base[..., :3] @ rot.T
            errs.append(float((got - want).norm() / want.norm()))
        e = np.array(errs)
        print(f"{str(dtype):15s} relative error median {np.median(e):.2e}  max {e.max():.2e}")


if __name__ == "__main__":
    main()
