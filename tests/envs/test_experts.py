"""Scripted experts succeed on Fetch Push / PickAndPlace (final-step success, privileged state, no rendering)."""

import pytest

from lerobot_curveflow.envs.experts import make_expert
from lerobot_curveflow.envs.fetch import FetchPointCloudEnv


def success_rate(task: str, seeds: range, **env_kw) -> float:
    env = FetchPointCloudEnv(task=task, num_points=64, **env_kw)
    env._observe = lambda: env._last_raw.update(env._env._get_obs()) or {}  # skip rendering: experts only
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


def test_unknown_task_raises():
    with pytest.raises(ValueError, match="slide"):
        make_expert("slide")
