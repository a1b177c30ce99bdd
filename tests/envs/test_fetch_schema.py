"""Fetch's one schema: the env, its EnvConfig, the collector's features and meta agree with it."""

import json

import numpy as np
import pytest

from lerobot_curveflow.data.collect import dataset_features
from lerobot_curveflow.envs import fetch_schema
from lerobot_curveflow.envs.configs import CurveFlowFetchEnvConfig
from lerobot_curveflow.envs.fetch import FetchPointCloudEnv
from lerobot_curveflow.geometry.layout import parse_layout


def test_layouts_add_up_to_the_sizes_and_name_each_value():
    state = parse_layout(fetch_schema.STATE_LAYOUT, size=fetch_schema.STATE_DIM, name="state_layout")
    action = parse_layout(fetch_schema.ACTION_LAYOUT, size=fetch_schema.ACTION_DIM, name="action_layout")
    assert [s.kind for s in state] == ["position", "position", "scalar"]  # gripper, goal, fingers
    assert [s.kind for s in action] == ["vector", "scalar"]  # world delta xyz, gripper
    assert (fetch_schema.STATE_DIM, fetch_schema.ACTION_DIM, fetch_schema.ENV_STATE_DIM) == (8, 4, 6)


@pytest.mark.parametrize("task", ["push", "reach"])
def test_env_spaces_and_observations_have_the_schemas_sizes(task):
    env = FetchPointCloudEnv(task=task, num_points=64, image_size=32, render_mode=None)
    try:
        spaces = env.observation_space
        assert spaces["agent_pos"].shape == (fetch_schema.STATE_DIM,)
        assert env.action_space.shape == (fetch_schema.ACTION_DIM,)
        obs, _ = env.reset(seed=0)
        assert obs["agent_pos"].shape == (fetch_schema.STATE_DIM,)
        # The goal is the state's second position slice: the env's goal.
        np.testing.assert_allclose(obs["agent_pos"][3:6], env._env.goal, atol=1e-9)
        if task == "push":
            assert spaces["environment_state"].shape == (fetch_schema.ENV_STATE_DIM,)
            assert obs["environment_state"].shape == (fetch_schema.ENV_STATE_DIM,)
        else:
            assert "environment_state" not in spaces.spaces
    finally:
        env.close()
    features = CurveFlowFetchEnvConfig(task=task).features
    assert features["agent_pos"].shape == (fetch_schema.STATE_DIM,)
    assert features["action"].shape == (fetch_schema.ACTION_DIM,)
    assert ("environment_state" in features) == (task == "push")


def test_collector_features_and_meta_are_the_schemas(tiny_meta):
    features = dataset_features(layout="points", camera_key="k", image_size=32, num_points=64, env_state=True)
    assert features["observation.state"]["shape"] == (fetch_schema.STATE_DIM,)
    assert features["observation.state"]["names"] == list(fetch_schema.STATE_NAMES)
    assert features["action"]["shape"] == (fetch_schema.ACTION_DIM,)
    assert features["action"]["names"] == list(fetch_schema.ACTION_NAMES)
    assert features["observation.environment_state"]["names"] == list(fetch_schema.ENV_STATE_NAMES)
    info, meta = tiny_meta
    assert info["features"]["observation.state"]["shape"] == [fetch_schema.STATE_DIM]
    assert info["features"]["action"]["names"] == list(fetch_schema.ACTION_NAMES)
    assert meta["state_layout"] == list(fetch_schema.STATE_LAYOUT)
    assert meta["action_layout"] == list(fetch_schema.ACTION_LAYOUT)


@pytest.fixture(scope="module")
def tiny_meta(tmp_path_factory, make_tiny_dataset):
    """(info.json, curveflow_pointcloud.json) of a 1-episode, 3-step points dataset."""
    root = tmp_path_factory.mktemp("schema") / "push"
    make_tiny_dataset(root, task="push", episodes=1, layout="points", max_steps=3, num_points=64)
    return tuple(
        json.loads((root / "meta" / n).read_text()) for n in ("info.json", "curveflow_pointcloud.json")
    )
