"""Shared fixtures of the dataset tests."""

import pytest


@pytest.fixture(scope="session")
def tiny(tmp_path_factory, make_tiny_dataset):
    """A default-layout (depth video) Push dataset: 2 episodes x 10 steps, seeds 0 and 1. Read-only."""
    root = tmp_path_factory.mktemp("tiny") / "push"
    make_tiny_dataset(root, task="push", episodes=2, max_steps=10)
    return root
