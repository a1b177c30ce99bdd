"""Sorting by shape (the paper's "sorting parts"): put the part in the bin of its shape.

One part, a box or a cylinder, lies on the right of the arm (y < 0); two bins stand on the left: the low
blue bin takes boxes, the tall green bin takes cylinders (which bin is nearer the arm is random).
Success: the part rests inside the matching bin's inner footprint, below its rim (in the other bin it
fails). Train split: a 4 cm cube and a 4 cm cylinder; unseen split: a 5 cm cube, a 6 x 3 x 3.5 cm brick,
a thin tall and a wide flat cylinder.
"""

from __future__ import annotations

import math

import numpy as np

from ..twin_model import BIN_INNER_HALF
from .base import (
    WORLD_GEOM,
    Fixture,
    ObjectVariant,
    PlanContext,
    SceneState,
    TaskLayout,
    TwinTask,
    Waypoint,
    box_geom,
    check_split,
    in_box,
)
from .sort import bin_fixture, release_waypoints

PART_X = (0.42, 0.60)
PART_Y = (-0.28, -0.06)
PART_YAW = (-math.pi / 2, math.pi / 2)
BIN_NEAR_X = 0.38
BIN_FAR_X = 0.62
BIN_JITTER = 0.02
BIN_Y = (0.16, 0.26)
BIN_HEIGHTS = {"box": 0.05, "cylinder": 0.08}
BIN_NAMES = {"box": "bin_boxes", "cylinder": "bin_cylinders"}
BIN_RGBA = {"box": "0.2 0.4 0.8 1", "cylinder": "0.2 0.7 0.3 1"}
PART_RGBA = "0.85 0.2 0.15 1"
# name: (kind, half sizes (3,)); a cylinder's are (radius, radius, half height).
TRAIN_PARTS = {"cube": ("box", (0.02, 0.02, 0.02)), "cylinder": ("cylinder", (0.02, 0.02, 0.02))}
UNSEEN_PARTS = {
    "cube_large": ("box", (0.025, 0.025, 0.025)),
    "brick": ("box", (0.03, 0.015, 0.0175)),
    "cylinder_thin": ("cylinder", (0.015, 0.015, 0.025)),
    "cylinder_wide": ("cylinder", (0.025, 0.025, 0.015)),
}


def part_variant(name: str, kind: str, half: tuple[float, float, float]) -> ObjectVariant:
    if kind == "box":
        geoms = box_geom(half=half, rgba=PART_RGBA, mass=0.05, friction="1.0 0.02 0.001")
        symmetry = math.pi / 2 if half[0] == half[1] else math.pi
    else:
        geoms = (
            f'<geom type="cylinder" size="{half[0]:.6g} {half[2]:.6g}" rgba="{PART_RGBA}" mass="0.05" '
            f'friction="1.0 0.02 0.001" {WORLD_GEOM}/>'
        )
        symmetry = 0.0  # round: any grasp yaw
    return ObjectVariant(name=name, geoms=geoms, half=half, symmetry=symmetry, kind=kind)


class SortShapesTask(TwinTask):
    name = "sort_shapes"
    description = (
        "put the part in the bin of its shape: boxes in the low blue bin, cylinders in the tall green bin"
    )
    hover_z = 0.17

    def objects(self, *, split: str) -> list[ObjectVariant]:
        parts = TRAIN_PARTS if split == "train" else UNSEEN_PARTS
        return [part_variant(n, k, h) for n, (k, h) in parts.items()]

    def fixtures(self, *, split: str) -> list[Fixture]:
        return [bin_fixture(BIN_NAMES[k], height=BIN_HEIGHTS[k], rgba=BIN_RGBA[k]) for k in BIN_NAMES]

    def sample_layout(self, rng: np.random.Generator, *, split: str = "train") -> TaskLayout:
        check_split(split)
        parts = TRAIN_PARTS if split == "train" else UNSEEN_PARTS
        names = list(parts)
        name = names[int(rng.integers(len(names)))]
        kind, half = parts[name]
        obj = np.array([rng.uniform(*PART_X), rng.uniform(*PART_Y), half[2]])
        yaw = float(rng.uniform(*PART_YAW))
        xs = [BIN_NEAR_X, BIN_FAR_X]
        if rng.random() < 0.5:
            xs.reverse()
        bins = {}
        for k, x in zip(("box", "cylinder"), xs):
            bins[k] = np.array([x + rng.uniform(-BIN_JITTER, BIN_JITTER), rng.uniform(*BIN_Y), 0.0])
        other = "cylinder" if kind == "box" else "box"
        return TaskLayout(
            object=name,
            object_position=obj,
            object_yaw=yaw,
            target=BIN_NAMES[kind],
            target_position=bins[kind],
            fixtures={BIN_NAMES[other]: (bins[other], 0.0)},
            split=split,
        )

    def is_success(self, state: SceneState) -> bool:
        height = BIN_HEIGHTS["box" if state.layout.target == BIN_NAMES["box"] else "cylinder"]
        return part_in_matching_bin(
            part_position=state.object_position, bin_position=state.target_position, bin_height=height
        )

    def place(self, ctx: PlanContext) -> list[Waypoint]:
        """The part's centre over the bin's centre, released 3 cm above the rim."""
        height = BIN_HEIGHTS[ctx.variant.kind]
        xy, rot = self.carry_pose(ctx, xy=ctx.target_position[:2], object_yaw=None)
        release_z = height + self.held_height(ctx) + 0.03
        return release_waypoints(xy=xy, rotation=rot, release_z=release_z, hover_z=ctx.hover_z)


def part_in_matching_bin(*, part_position: np.ndarray, bin_position: np.ndarray, bin_height: float) -> bool:
    """Success: the part's centre (3,) inside the bin's (3,) inner footprint and below its rim."""
    inside = in_box(point=part_position, centre=bin_position, yaw=0.0, half=(BIN_INNER_HALF, BIN_INNER_HALF))
    return inside and float(part_position[2]) < bin_height
