"""Ring on a peg (the paper's "Hanoi"): put the ring over the peg.

A flat ring (16 box segments) lies on the right of the arm (y < 0), a peg (1.2 cm radius, 9 cm high, on
a base plate) stands on the left. The expert pinches the ring's wall, carries the ring's centre over the
peg and lets it drop down the peg. Success: the ring's centre lies within the clearance of the peg's axis
and below the peg's top (the peg goes through the hole). The ring is round: its yaw does not matter.
Train: a 2.7 / 4.2 cm (inner / outer radius) ring; unseen: a thicker and a wider-holed ring.
"""

from __future__ import annotations

import math

import numpy as np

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
    tool_rotation,
)

SEGMENTS = 16
PEG_RADIUS = 0.012
PEG_HEIGHT = 0.09  # top above the table
PEG_BASE_RADIUS = 0.055
PEG_BASE_THICKNESS = 0.01
RING_X = (0.42, 0.60)
RING_Y = (-0.26, -0.08)
PEG_X = (0.42, 0.60)
PEG_Y = (0.12, 0.26)
RING_RGBA = "0.9 0.6 0.1 1"
PEG_RGBA = "0.45 0.3 0.2 1"
# name: (inner radius, outer radius, height) in metres.
TRAIN_RINGS = {"ring": (0.027, 0.042, 0.02)}
UNSEEN_RINGS = {"ring_thick": (0.024, 0.044, 0.025), "ring_wide": (0.033, 0.046, 0.018)}


def ring_variant(name: str, r_in: float, r_out: float, height: float) -> ObjectVariant:
    """A ring of ``SEGMENTS`` boxes (overlapping at the joints), origin at its centre."""
    r_mid, wall = (r_in + r_out) / 2, r_out - r_in
    seg = r_out * math.tan(math.pi / SEGMENTS) + 0.001
    mass = 0.06 / SEGMENTS
    geoms = "".join(
        box_geom(
            half=(wall / 2, seg, height / 2),
            pos=(r_mid * math.cos(a), r_mid * math.sin(a), 0.0),
            yaw=a,
            rgba=RING_RGBA,
            mass=mass,
            friction="1.0 0.02 0.001",
        )
        for a in (2 * math.pi * k / SEGMENTS for k in range(SEGMENTS))
    )
    return ObjectVariant(
        name=name,
        geoms=geoms,
        half=(r_out, r_out, height / 2),
        symmetry=0.0,
        kind="ring",
        params={"r_in": r_in, "r_out": r_out, "height": height},
    )


def peg_fixture() -> Fixture:
    t = PEG_BASE_THICKNESS
    geoms = (
        f'<geom type="cylinder" pos="0 0 {t / 2:.6g}" size="{PEG_BASE_RADIUS} {t / 2:.6g}" rgba="{PEG_RGBA}" '
        f"{WORLD_GEOM}/>"
        f'<geom type="cylinder" pos="0 0 {(t + PEG_HEIGHT) / 2:.6g}" size="{PEG_RADIUS} '
        f'{(PEG_HEIGHT - t) / 2:.6g}" rgba="{PEG_RGBA}" friction="0.3 0.02 0.001" {WORLD_GEOM}/>'
    )
    return Fixture(name="peg", geoms=geoms)


def ring_on_peg(*, ring_position: np.ndarray, peg_position: np.ndarray, r_in: float, height: float) -> bool:
    """Success: the ring's centre (3,) within the hole's clearance of the peg's axis (peg base (3,)) and
    the ring's top below the peg's top (the peg passes through the hole)."""
    d = float(np.linalg.norm(np.asarray(ring_position[:2]) - np.asarray(peg_position[:2])))
    below = float(ring_position[2]) + height / 2 < float(peg_position[2]) + PEG_HEIGHT
    return d <= r_in - PEG_RADIUS + 0.002 and below


class RingPegTask(TwinTask):
    name = "ring_peg"
    description = "put the orange ring on the peg"
    hover_z = 0.17

    def objects(self, *, split: str) -> list[ObjectVariant]:
        rings = TRAIN_RINGS if split == "train" else UNSEEN_RINGS
        return [ring_variant(n, *dims) for n, dims in rings.items()]

    def fixtures(self, *, split: str) -> list[Fixture]:
        return [peg_fixture()]

    def sample_layout(self, rng: np.random.Generator, *, split: str = "train") -> TaskLayout:
        check_split(split)
        rings = TRAIN_RINGS if split == "train" else UNSEEN_RINGS
        names = list(rings)
        name = names[int(rng.integers(len(names)))]
        height = rings[name][2]
        ring = np.array([rng.uniform(*RING_X), rng.uniform(*RING_Y), height / 2])
        peg = np.array([rng.uniform(*PEG_X), rng.uniform(*PEG_Y), 0.0])
        return TaskLayout(
            object=name,
            object_position=ring,
            object_yaw=float(rng.uniform(-math.pi, math.pi)),
            target="peg",
            target_position=peg,
            split=split,
        )

    def is_success(self, state: SceneState) -> bool:
        p = self.variant(state.layout.object, split=state.layout.split).params
        return ring_on_peg(
            ring_position=state.object_position,
            peg_position=state.target_position,
            r_in=p["r_in"],
            height=p["height"],
        )

    def pick(self, ctx: PlanContext) -> list[Waypoint]:
        """Pinch the wall on the ring's +y side (fingers close radially), opened just past the wall."""
        p = ctx.variant.params
        r_mid, wall = (p["r_in"] + p["r_out"]) / 2, p["r_out"] - p["r_in"]
        opening = min(1.0, (wall / 2 + 0.008) / 0.0425)
        x, y = ctx.object_position[0], ctx.object_position[1] + r_mid
        gz, rot = ctx.variant.grasp_z, tool_rotation(0.0)
        return [
            Waypoint(np.array([x, y, ctx.hover_z]), rot, opening),
            Waypoint(np.array([x, y, gz]), rot, opening),
            Waypoint(np.array([x, y, gz]), rot, 0.0, hold_periods=10),
            Waypoint(np.array([x, y, ctx.hover_z]), rot, 0.0),
        ]

    def place(self, ctx: PlanContext) -> list[Waypoint]:
        """The ring's centre over the peg, lowered to 1.5 cm above the peg's top."""
        xy, rot = self.carry_pose(ctx, xy=ctx.target_position[:2], object_yaw=None)
        z = PEG_HEIGHT + 0.015 + self.held_height(ctx)
        return [
            Waypoint(np.array([*xy, ctx.hover_z]), rot, 0.0),
            Waypoint(np.array([*xy, z]), rot, 0.0, tolerance=0.002),
        ]

    def release(self, ctx: PlanContext) -> list[Waypoint]:
        """Re-centre on the ring's measured offset, open, back up."""
        xy, rot = self.carry_pose(ctx, xy=ctx.target_position[:2], object_yaw=None)
        z = float(ctx.ee_position[2])
        return [
            Waypoint(np.array([*xy, z]), rot, 0.0, tolerance=0.002, hold_periods=3),
            Waypoint(np.array([*xy, z]), rot, 0.6, hold_periods=10),
            Waypoint(np.array([*xy, ctx.hover_z]), rot, 0.6),
        ]

    def stages(self) -> tuple:
        return (self.pick, self.place, self.release)
