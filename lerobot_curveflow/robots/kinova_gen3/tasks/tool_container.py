"""Tool into a container (the paper's "hammer cleanup"): put an elongated tool into a long box.

A hammer-like tool (a 19 cm T: handle and head) lies flat on the right of the arm (y < 0) at any yaw; a
container (25 x 9 cm inside, 5 cm walls) stands on the left turned by up to +-90 deg. Only a tool turned
to the container's long axis fits: the expert grasps the handle, turns the tool to the container and
lowers it in. Success: the tool lies flat with both ends of its long axis inside the container's inner
footprint, below its rim (a tool that only wedges in diagonally does not count). Unseen: a mallet (wider, thicker head) and a flat 22 cm bar.
"""

from __future__ import annotations

import math

import numpy as np

from ..twin_model import FINGER_TRAVEL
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

CONTAINER_INNER_HALF = (0.125, 0.045)
CONTAINER_WALL = 0.01
CONTAINER_HEIGHT = 0.05
TOOL_X = (0.44, 0.58)
TOOL_Y = (-0.26, -0.12)
CONTAINER_X = (0.46, 0.58)
CONTAINER_Y = (0.17, 0.25)
CONTAINER_YAW = (-math.pi / 2, math.pi / 2)
TOOL_RGBA = "0.6 0.1 0.1 1"
CONTAINER_RGBA = "0.3 0.3 0.7 1"
# name: (length, handle half width, head length, head half width, half thickness) in metres;
# a head length of 0 is a plain bar.
TRAIN_TOOLS = {"hammer": (0.19, 0.0125, 0.03, 0.035, 0.0125)}
UNSEEN_TOOLS = {"mallet": (0.19, 0.015, 0.05, 0.0375, 0.015), "bar": (0.22, 0.02, 0.0, 0.0, 0.01)}


def tool_variant(name: str, length: float, handle_hw: float, head_len: float, head_hw: float, hz: float):
    """The tool lying flat along its x axis, head at +x; grasped on the handle near the head."""
    half_x = length / 2
    handle_len = length - head_len
    geoms = box_geom(
        half=(handle_len / 2, handle_hw, hz), pos=(-half_x + handle_len / 2, 0.0, 0.0), rgba=TOOL_RGBA,
        mass=0.06, friction="1.0 0.02 0.001",
    )  # fmt: skip
    if head_len > 0:
        geoms += box_geom(
            half=(head_len / 2, head_hw, hz), pos=(half_x - head_len / 2, 0.0, 0.0), rgba=TOOL_RGBA,
            mass=0.08, friction="1.0 0.02 0.001",
        )  # fmt: skip
        grasp_x = half_x - head_len - 0.025
    else:
        grasp_x = 0.0
    return ObjectVariant(
        name=name,
        geoms=geoms,
        half=(half_x, max(handle_hw, head_hw), hz),
        grasp_offset=(grasp_x, 0.0, 0.0),
        symmetry=math.pi,
        kind="tool",
        params={"grasp_half_width": handle_hw},
    )


def container_fixture() -> Fixture:
    geoms = open_box_geoms(
        inner_half=CONTAINER_INNER_HALF, wall=CONTAINER_WALL, height=CONTAINER_HEIGHT, rgba=CONTAINER_RGBA,
        floor=CONTAINER_WALL,
    )  # fmt: skip
    return Fixture(name="container", geoms=geoms)


def tool_in_container(
    *, tool_position: np.ndarray, tool_rotation: np.ndarray, tool_half_length: float,
    container_position: np.ndarray, container_yaw: float,
) -> bool:  # fmt: skip
    """Success: the tool (centre (3,), rotation (3, 3)) lies flat (within 15 deg) with both ends of its
    long axis inside the container's (base (3,), yaw) inner footprint and below its rim. A tool wedged
    across the container on its head or end is not put away."""
    if not upright(tool_rotation, max_tilt_deg=15.0):
        return False
    axis = np.asarray(tool_rotation)[:, 0] * tool_half_length
    for end in (np.asarray(tool_position) + axis, np.asarray(tool_position) - axis):
        inside = in_box(point=end, centre=container_position, yaw=container_yaw, half=CONTAINER_INNER_HALF)
        if not inside or float(end[2]) >= CONTAINER_HEIGHT:
            return False
    return True


class ToolContainerTask(TwinTask):
    name = "tool_container"
    description = "put the red hammer into the blue box"
    orientation_matters = True

    def _tools(self, split: str) -> dict:
        return TRAIN_TOOLS if split == "train" else UNSEEN_TOOLS

    def objects(self, *, split: str) -> list[ObjectVariant]:
        return [tool_variant(n, *dims) for n, dims in self._tools(split).items()]

    def fixtures(self, *, split: str) -> list[Fixture]:
        return [container_fixture()]

    def sample_layout(self, rng: np.random.Generator, *, split: str = "train") -> TaskLayout:
        check_split(split)
        tools = self._tools(split)
        names = list(tools)
        name = names[int(rng.integers(len(names)))]
        tool = np.array([rng.uniform(*TOOL_X), rng.uniform(*TOOL_Y), tools[name][4]])
        box = np.array([rng.uniform(*CONTAINER_X), rng.uniform(*CONTAINER_Y), 0.0])
        return TaskLayout(
            object=name,
            object_position=tool,
            object_yaw=float(rng.uniform(-math.pi, math.pi)),
            target="container",
            target_position=box,
            target_yaw=float(rng.uniform(*CONTAINER_YAW)),
            split=split,
        )

    def is_success(self, state: SceneState) -> bool:
        half = self.variant(state.layout.object, split=state.layout.split).half
        return tool_in_container(
            tool_position=state.object_position,
            tool_rotation=state.object_rotation,
            tool_half_length=half[0],
            container_position=state.target_position,
            container_yaw=state.target_yaw,
        )

    def _over_box(self, ctx: PlanContext, *, bottom_z: float, **kw) -> Waypoint:
        xy, rot = self.carry_pose(ctx, xy=ctx.target_position[:2], object_yaw=ctx.target_yaw)
        return Waypoint(np.array([*xy, bottom_z + self.held_height(ctx)]), rot, 0.0, **kw)

    def carry(self, ctx: PlanContext) -> list[Waypoint]:
        """Turn the tool to the container's long axis on the way over it."""
        high = self._over_box(ctx, bottom_z=0.0)
        high.position[2] = ctx.hover_z
        return [high]

    def lower(self, ctx: PlanContext) -> list[Waypoint]:
        """Re-aim from where the tool sits in the hand, lower it to 1 cm above the floor, let go (opened
        8 mm past the handle, the pads clear of the walls)."""
        opening = (ctx.variant.params["grasp_half_width"] + 0.008) / FINGER_TRAVEL
        over = self._over_box(ctx, bottom_z=CONTAINER_HEIGHT + 0.015, tolerance=0.002, hold_periods=3)
        down = self._over_box(ctx, bottom_z=CONTAINER_WALL + 0.01, speed=0.08)
        up = down.position.copy()
        up[2] = ctx.hover_z
        return [
            over,
            down,
            Waypoint(down.position, down.rotation, opening, hold_periods=8),
            Waypoint(up, down.rotation, opening),
        ]

    def stages(self) -> tuple:
        return (self.pick, self.carry, self.lower)
