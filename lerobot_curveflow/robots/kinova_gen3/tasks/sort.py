"""Sorting (the twin's first task): put the part in the open bin.

A 4 cm cube ("part") and an open bin (14 cm inside, 5 cm walls) are placed at random on the table,
part on the right (y < 0), bin on the left (y > 0) of the arm. Success: the part rests inside the bin's
inner footprint, below the rim. Orientation does not matter (a cube, a square bin). Unseen split:
3 cm and 5 cm cubes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..twin_model import BIN_HEIGHT, BIN_INNER_HALF, BIN_WALL, PART_HALF
from .base import (
    Fixture,
    ObjectVariant,
    PlanContext,
    SceneState,
    TwinTask,
    Waypoint,
    box_geom,
    check_split,
    open_box_geoms,
    tool_rotation,
)

TASK_DESCRIPTION = "put the red part in the blue bin"
PART_X = (0.40, 0.60)
PART_Y = (-0.28, -0.05)
PART_YAW = (-math.pi / 4, math.pi / 4)
BIN_X = (0.42, 0.60)
BIN_Y = (0.14, 0.28)
PART_RGBA = "0.85 0.2 0.15 1"
BIN_RGBA = "0.2 0.4 0.8 1"
# Unseen split: the cube's half size (m) per part name.
UNSEEN_PART_HALVES = {"part_small": 0.015, "part_large": 0.025}


@dataclass
class SortLayout:
    """Where the episode starts: part position (3,) and yaw (rad), bin centre (3,) on the table."""

    part_position: np.ndarray
    part_yaw: float
    bin_position: np.ndarray
    part: str = "part"
    split: str = "train"
    fixtures: dict = field(default_factory=dict)

    # The generic layout's names (``tasks.base.TaskLayout``).
    @property
    def object(self) -> str:
        return self.part

    @property
    def object_position(self) -> np.ndarray:
        return self.part_position

    @property
    def object_yaw(self) -> float:
        return self.part_yaw

    @property
    def target(self) -> str:
        return "bin"

    @property
    def target_position(self) -> np.ndarray:
        return self.bin_position

    @property
    def target_yaw(self) -> float:
        return 0.0


def cube(name: str, half: float) -> ObjectVariant:
    geoms = box_geom(half=(half, half, half), rgba=PART_RGBA, mass=0.05, friction="1.0 0.02 0.001", name=name)
    return ObjectVariant(name=name, geoms=geoms, half=(half, half, half), symmetry=math.pi / 2, kind="cube")


def bin_fixture(name: str = "bin", *, height: float = BIN_HEIGHT, rgba: str = BIN_RGBA) -> Fixture:
    geoms = open_box_geoms(
        inner_half=(BIN_INNER_HALF, BIN_INNER_HALF), wall=BIN_WALL, height=height, rgba=rgba, floor=BIN_WALL
    )
    return Fixture(name=name, geoms=geoms, params={"height": height, "inner_half": BIN_INNER_HALF})


def sample_layout(rng: np.random.Generator, *, split: str = "train") -> SortLayout:
    """A random layout of the sorting task (unseen split: a 3 or 5 cm cube)."""
    check_split(split)
    name = "part" if split == "train" else sorted(UNSEEN_PART_HALVES)[int(rng.integers(2))]
    half = PART_HALF if split == "train" else UNSEEN_PART_HALVES[name]
    part = np.array([rng.uniform(*PART_X), rng.uniform(*PART_Y), half])
    bin_ = np.array([rng.uniform(*BIN_X), rng.uniform(*BIN_Y), 0.0])
    return SortLayout(
        part_position=part, part_yaw=float(rng.uniform(*PART_YAW)), bin_position=bin_, part=name, split=split
    )


def part_in_bin(
    *,
    part_position: np.ndarray,
    bin_position: np.ndarray,
    margin: float = 0.005,
    part_half: float = PART_HALF,
    bin_height: float = BIN_HEIGHT,
) -> bool:
    """Success: part centre (3,) inside the bin's inner square (shrunk by the half size) and below the rim."""
    d = np.abs(np.asarray(part_position[:2]) - np.asarray(bin_position[:2]))
    inside = bool(np.all(d <= BIN_INNER_HALF - part_half + margin))
    return inside and float(part_position[2]) < bin_height


def release_waypoints(*, xy: np.ndarray, rotation: np.ndarray, release_z: float, hover_z: float,
                      opening: float = 1.0) -> list[Waypoint]:  # fmt: skip
    """Above ``xy`` (2,), down to ``release_z``, open, back up."""
    x, y = xy[:2]
    return [
        Waypoint(np.array([x, y, hover_z]), rotation, 0.0),
        Waypoint(np.array([x, y, release_z]), rotation, 0.0),
        Waypoint(np.array([x, y, release_z]), rotation, opening, hold_periods=8),
        Waypoint(np.array([x, y, hover_z]), rotation, opening),
    ]


class SortTask(TwinTask):
    name = "sort"
    description = TASK_DESCRIPTION

    def objects(self, *, split: str) -> list[ObjectVariant]:
        if split == "train":
            return [cube("part", PART_HALF)]
        return [cube(n, h) for n, h in sorted(UNSEEN_PART_HALVES.items())]

    def fixtures(self, *, split: str) -> list[Fixture]:
        return [bin_fixture()]

    def sample_layout(self, rng: np.random.Generator, *, split: str = "train") -> SortLayout:
        return sample_layout(rng, split=split)

    def is_success(self, state: SceneState) -> bool:
        half = PART_HALF if state.layout.object == "part" else UNSEEN_PART_HALVES[state.layout.object]
        return part_in_bin(
            part_position=state.object_position, bin_position=state.target_position, part_half=half
        )

    def place(self, ctx: PlanContext) -> list[Waypoint]:
        """Tool straight down over the bin centre, release 4 cm above the rim."""
        release_z = BIN_HEIGHT + ctx.variant.half[2] + 0.04
        return release_waypoints(
            xy=ctx.target_position, rotation=tool_rotation(0.0), release_z=release_z, hover_z=ctx.hover_z
        )
