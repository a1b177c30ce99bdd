"""Scripted experts succeed on Fetch Push / PickAndPlace (final-step success, privileged state, no rendering)."""

import pytest

from lerobot_curveflow.envs.experts import make_expert
from lerobot_curveflow.envs.fetch import FetchPointCloudEnv


def _privileged_env(task: str, **env_kw) -> FetchPointCloudEnv:
    env = FetchPointCloudEnv(task=task, num_points=64, **env_kw)
    env._observe = lambda: env._last_raw.update(env._env._get_obs()) or {}  # skip rendering: experts only
    return env


def success_rate(task: str, seeds: range, **env_kw) -> float:
    env = _privileged_env(task, **env_kw)
    expert = make_expert(task)
    wins = 0
    try:
        for s in seeds:
            env.reset(seed=s)
            expert.reset()
            for _ in range(50):
                info = env.step(expert(env.privileged_obs()))[4]
            wins += info["is_success"]
    finally:
        env.close()
    return wins / len(seeds)


@pytest.mark.parametrize("task", ["push", "pick_and_place", "reach"])
def test_expert_success_over_20_seeds(task):
    assert success_rate(task, range(20)) >= 0.95


@pytest.mark.parametrize("sector", ["train", "test"])
def test_push_expert_in_sectors(sector):
    assert success_rate("push", range(100, 110), sector=sector) >= 0.9


@pytest.mark.slow
@pytest.mark.parametrize("task", ["push", "pick_and_place"])
def test_expert_success_over_200_seeds(task):
    assert success_rate(task, range(200)) >= 0.98


@pytest.mark.parametrize(("hold", "fidgets"), [(0.03, False), (1e-3, True)])
def test_push_expert_holds_still_once_the_block_is_at_the_goal(hold, fidgets):
    """No fidgeting after success: demos must not chase mm offsets that a point cloud cannot show.

    Measured over seeds 0-9: the fraction of post-success frames that still move the arm (|a| > 0.05).
    ``hold=1e-3`` (the old expert) shows that the measure catches the fidgeting.
    """
    import numpy as np

    from lerobot_curveflow.envs.experts import PushExpert

    env = _privileged_env("push")
    expert = PushExpert(hold=hold)
    moving, after = 0, 0
    try:
        for s in range(10):
            env.reset(seed=s)
            expert.reset()
            solved = False
            for _ in range(50):
                action = expert(env.privileged_obs())
                if solved:
                    after += 1
                    moving += bool(np.abs(action[:3]).max() > 0.05)
                info = env.step(action)[4]
                solved |= bool(info["is_success"])
            assert info["is_success"], f"seed {s}"
    finally:
        env.close()
    assert after > 100
    assert (moving / after > 0.3) == fidgets, f"{moving} of {after} post-success frames move (hold={hold})"


def test_unknown_task_raises():
    with pytest.raises(ValueError, match="slide"):
        make_expert("slide")
