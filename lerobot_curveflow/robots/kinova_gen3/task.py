"""The twin's sorting task (like the paper's "sorting parts" / "hammer cleanup"): put the part in the bin.

A 4 cm cube ("part") and an open bin (14 cm inside, 5 cm walls) are placed at random on the table,
part on the right (y < 0), bin on the left (y > 0) of the arm. Success: the part rests inside the bin's
inner footprint, below the rim. Pure NumPy (the twin writes the layout into MuJoCo).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .twin_model import BIN_HEIGHT, BIN_INNER_HALF, PART_HALF

TASK_DESCRIPTION = "put the red part in the blue bin"
PART_X = (0.40, 0.60)
PART_Y = (-0.28, -0.05)
PART_YAW = (-math.pi / 4, math.pi / 4)
BIN_X = (0.42, 0.60)
BIN_Y = (0.14, 0.28)


@dataclass
class SortLayout:
    """Where the episode starts: part position (3,) and yaw (rad), bin centre (3,) on the table."""

    part_position: np.ndarray
    part_yaw: float
    bin_position: np.ndarray


def sample_layout(rng: np.random.Generator) -> SortLayout:
    """A random layout of the sorting task."""
    part = np.array([rng.uniform(*PART_X), rng.uniform(*PART_Y), PART_HALF])
    bin_ = np.array([rng.uniform(*BIN_X), rng.uniform(*BIN_Y), 0.0])
    return SortLayout(part_position=part, part_yaw=float(rng.uniform(*PART_YAW)), bin_position=bin_)


def part_in_bin(*, part_position: np.ndarray, bin_position: np.ndarray, margin: float = 0.005) -> bool:
    """Success: part centre (3,) inside the bin's inner square (shrunk by the half size) and below the rim."""
    d = np.abs(np.asarray(part_position[:2]) - np.asarray(bin_position[:2]))
    inside = bool(np.all(d <= BIN_INNER_HALF - PART_HALF + margin))
    return inside and float(part_position[2]) < BIN_HEIGHT
