"""Battery into a slot (the paper's "insert the battery"): stand a battery-like block in a narrow slot.

The block (5 x 2.2 x 7 cm, upright) stands on the right of the arm (y < 0) turned by up to +-90 deg; the
slot holder (a 3 cm deep rectangular pocket, 2.5 mm larger than the block on each axis) stands on the
left, also turned at random. Only a block turned to the slot's axis enters: the expert grasps across the
block's narrow side, turns it to the slot and lowers it slowly. Success: the block stands upright with
its bottom near the table inside the pocket. Unseen: two other block sizes, each with its own slot.
"""

from __future__ import annotations

import math

import numpy as np

from .base import (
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
    open_box_geoms,
    upright,
)

CLEARANCE = 0.0025  # pocket minus block, per axis (m)
SLOT_DEPTH = 0.03
SLOT_WALL = 0.015
BLOCK_X = (0.44, 0.60)
BLOCK_Y = (-0.26, -0.08)
SLOT_X = (0.44, 0.60)
SLOT_Y = (0.12, 0.26)
YAW = (-math.pi / 2, math.pi / 2)
BLOCK_RGBA = "0.15 0.15 0.15 1"
SLOT_RGBA = "0.8 0.75 0.2 1"
# name: half sizes (3,) of the block; its slot is "slot_<name>" ("slot" in the train split).
TRAIN_BLOCKS = {"battery": (0.025, 0.011, 0.035)}
UNSEEN_BLOCKS = {"battery_short": (0.022, 0.013, 0.0325), "battery_long": (0.028, 0.009, 0.0375)}


def slot_name(block: str) -> str:
    return "slot" if block == "battery" else f"slot_{block.removeprefix('battery_')}"


def block_variant(name: str, half: tuple[float, float, float]) -> ObjectVariant:
    geoms = box_geom(half=half, rgba=BLOCK_RGBA, mass=0.08, friction="1.0 0.02 0.001")
    return ObjectVariant(name=name, geoms=geoms, half=half, symmetry=math.pi, kind="battery")


def slot_fixture(block: str, half: tuple[float, float, float]) -> Fixture:
    inner = (half[0] + CLEARANCE / 2, half[1] + CLEARANCE / 2)
    geoms = open_box_geoms(inner_half=inner, wall=SLOT_WALL, height=SLOT_DEPTH, rgba=SLOT_RGBA)
    return Fixture(name=slot_name(block), geoms=geoms, params={"inner_half": inner})


def block_in_slot(
    *, block_position: np.ndarray, block_rotation: np.ndarray, block_half: tuple[float, float, float],
    slot_position: np.ndarray, slot_yaw: float,
) -> bool:  # fmt: skip
    """Success: the block (centre (3,), rotation (3, 3)) upright, its bottom less than 1 cm above the
    table, its centre inside the slot's pocket (slot base (3,), yaw)."""
    inner = (block_half[0] + CLEARANCE / 2, block_half[1] + CLEARANCE / 2)
    bottom = float(block_position[2]) - block_half[2]
    inside = in_box(point=block_position, centre=slot_position, yaw=slot_yaw, half=inner)
    return inside and bottom < 0.01 and upright(block_rotation)


class BatterySlotTask(TwinTask):
    name = "battery_slot"
    description = "insert the black battery into the yellow slot"
    orientation_matters = True
    hover_z = 0.17
    max_steps = 400

    def _blocks(self, split: str) -> dict:
        return TRAIN_BLOCKS if split == "train" else UNSEEN_BLOCKS

    def objects(self, *, split: str) -> list[ObjectVariant]:
        return [block_variant(n, h) for n, h in self._blocks(split).items()]

    def fixtures(self, *, split: str) -> list[Fixture]:
        return [slot_fixture(n, h) for n, h in self._blocks(split).items()]

    def sample_layout(self, rng: np.random.Generator, *, split: str = "train") -> TaskLayout:
        check_split(split)
        blocks = self._blocks(split)
        names = list(blocks)
        name = names[int(rng.integers(len(names)))]
        block = np.array([rng.uniform(*BLOCK_X), rng.uniform(*BLOCK_Y), blocks[name][2]])
        slot = np.array([rng.uniform(*SLOT_X), rng.uniform(*SLOT_Y), 0.0])
        return TaskLayout(
            object=name,
            object_position=block,
            object_yaw=float(rng.uniform(*YAW)),
            target=slot_name(name),
            target_position=slot,
            target_yaw=float(rng.uniform(*YAW)),
            split=split,
        )

    def is_success(self, state: SceneState) -> bool:
        return block_in_slot(
            block_position=state.object_position,
            block_rotation=state.object_rotation,
            block_half=self._blocks(state.layout.split)[state.layout.object],
            slot_position=state.target_position,
            slot_yaw=state.target_yaw,
        )

    def _over_slot(self, ctx: PlanContext, *, bottom_z: float, **kw) -> Waypoint:
        """Tool target that holds the block over the slot, its axis on the slot's, bottom at ``bottom_z``."""
        xy, rot = self.carry_pose(ctx, xy=ctx.target_position[:2], object_yaw=ctx.target_yaw)
        return Waypoint(np.array([*xy, bottom_z + self.held_height(ctx)]), rot, 0.0, **kw)

    def carry(self, ctx: PlanContext) -> list[Waypoint]:
        """Turn and carry the block over the slot, then down to 1 cm above the slot's rim."""
        high = self._over_slot(ctx, bottom_z=ctx.hover_z - self.held_height(ctx))
        high.position[2] = ctx.hover_z
        return [high, self._over_slot(ctx, bottom_z=SLOT_DEPTH + 0.01, tolerance=0.002)]

    def align(self, ctx: PlanContext) -> list[Waypoint]:
        """Re-aim from where the block really sits in the hand; settle within 1 mm."""
        return [self._over_slot(ctx, bottom_z=SLOT_DEPTH + 0.01, tolerance=0.001, hold_periods=5)]

    def insert(self, ctx: PlanContext) -> list[Waypoint]:
        """Lower slowly into the pocket, let go, back up."""
        down = self._over_slot(ctx, bottom_z=0.004, speed=0.03, tolerance=0.004)
        up = down.position.copy()
        up[2] = ctx.hover_z
        return [
            down,
            Waypoint(down.position, down.rotation, 0.5, hold_periods=8),
            Waypoint(up, down.rotation, 0.5),
        ]

    def stages(self) -> tuple:
        return (self.pick, self.carry, self.align, self.insert)
