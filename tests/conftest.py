"""Test-wide settings: offline Hub, offscreen MuJoCo, one torch thread (CI has 2 cores)."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import pytest
import torch

torch.set_num_threads(1)


def _make_tiny_dataset(
    root,
    *,
    task: str = "push",
    episodes: int = 2,
    max_steps: int = 10,
    layout: str | None = None,
    num_points: int = 512,
    image_size: int = 128,
):
    """A small dataset (default 2 episodes x 10 steps, seeds 0, 1) at ``root``; returns the LeRobotDataset.

    Episodes this short end before the expert solves the task, so they are kept unsolved.
    """
    from lerobot_curveflow.data.collect import DEFAULT_LAYOUT, collect

    return collect(
        task=task,
        episodes=episodes,
        root=root,
        layout=DEFAULT_LAYOUT if layout is None else layout,
        max_steps=max_steps,
        num_points=num_points,
        image_size=image_size,
        overwrite=True,
        progress=False,
        keep_unsolved=True,
    )


@pytest.fixture(scope="session")
def make_tiny_dataset():
    """The tiny-dataset helper: ``make_tiny_dataset(root, task=..., episodes=..., max_steps=..., ...)``."""
    return _make_tiny_dataset
