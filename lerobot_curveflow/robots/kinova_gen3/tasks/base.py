"""What every twin task is made of: objects and fixtures (MJCF), a layout, a success predicate, a plan.

A task's scene holds fixtures (static bodies: bins, pegs, holders) and objects (bodies with a free joint,
the things the arm moves). Several variants of each may be in the scene (part shapes, the unseen
split's sizes); one episode uses one object and the fixtures its layout names, the others are parked
behind the camera (out of view and reach). Pure NumPy: the twin writes layouts into MuJoCo.

Plans: a task turns privileged simulator state into stages of :class:`Waypoint` s (absolute tool pose
targets); the expert runs one stage, then asks for the next with the state at that moment (so a place
stage sees where the object really sits in the hand).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..safety import axis_angle_matrix

Z_AXIS = np.array([0.0, 0.0, 1.0])
# Tool pointing straight down, fingers closing along the base y axis (yaw 0).
DOWN_ROTATION = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
SPLITS = ("train", "unseen")
WORLD_GEOM = 'contype="1" conaffinity="3"'
# Lowest tool centre point the experts use (the safety box floor: the pads reach 2.2 cm below it).
MIN_TCP_Z = 0.03
# Parked bodies: on the floor behind the camera (x > 1.25), one every PARK_STEP along y.
PARK_X = 2.2
PARK_Z = -0.75
PARK_STEP = 0.35


def yaw_rotation(yaw: float) -> np.ndarray:
    """Rotation (3, 3) by ``yaw`` rad about the base z axis."""
    return axis_angle_matrix(Z_AXIS, yaw)


def tool_rotation(yaw: float) -> np.ndarray:
    """Tool rotation (3, 3) pointing down, turned by ``yaw`` about z (fingers close along R_z(yaw) y)."""
    return yaw_rotation(yaw) @ DOWN_ROTATION


def yaw_of(rotation: np.ndarray) -> float:
    """Yaw (rad) of a body's x axis about the vertical, from its rotation (3, 3)."""
    return math.atan2(rotation[1, 0], rotation[0, 0])


def tool_yaw(ee_rotation: np.ndarray) -> float:
    """Yaw (rad) of a tool rotation (3, 3) that points (about) down (inverse of :func:`tool_rotation`)."""
    return yaw_of(np.asarray(ee_rotation) @ DOWN_ROTATION)


def fold_yaw(yaw: float, period: float) -> float:
    """``yaw`` folded into [-period / 2, period / 2) (a shape that looks the same every ``period`` rad)."""
    return (yaw + period / 2) % period - period / 2


def wrap(angle: float) -> float:
    """Angle folded into [-pi, pi)."""
    return fold_yaw(angle, 2 * math.pi)


def quat_yaw(yaw: float) -> np.ndarray:
    """MuJoCo quaternion (w, x, y, z) (4,) of a rotation by ``yaw`` about z."""
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def vec(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def box_geom(*, half: tuple[float, float, float], pos=(0.0, 0.0, 0.0), yaw: float = 0.0, rgba: str,
             mass: float | None = None, friction: str | None = None, name: str | None = None) -> str:  # fmt: skip
    """One box ``<geom>`` (XML) with half sizes ``half`` (3,) at ``pos`` (3,) turned by ``yaw``."""
    attrs = f'type="box" pos="{vec(pos)}" size="{vec(half)}" rgba="{rgba}"'
    if yaw:
        attrs += f' euler="0 0 {yaw:.9g}"'
    if name:
        attrs = f'name="{name}" ' + attrs
    if mass is not None:
        attrs += f' mass="{mass:.6g}"'
    if friction:
        attrs += f' friction="{friction}"'
    return f"<geom {attrs} {WORLD_GEOM}/>"


def open_box_geoms(
    *, inner_half: tuple[float, float], wall: float, height: float, rgba: str, floor: float = 0.0
) -> str:
    """Geoms (XML) of an open-top box standing on z = 0: inner footprint ``inner_half`` (2,) half sizes,
    walls ``wall`` thick and ``height`` high, a floor ``floor`` thick (0: none, the table is the floor)."""
    hx, hy = inner_half
    out = []
    if floor > 0:
        out.append(box_geom(half=(hx + wall, hy + wall, floor / 2), pos=(0, 0, floor / 2), rgba=rgba))
    hz = height / 2
    for x, y, sx, sy in (
        (hx + wall / 2, 0.0, wall / 2, hy + wall),
        (-hx - wall / 2, 0.0, wall / 2, hy + wall),
        (0.0, hy + wall / 2, hx, wall / 2),
        (0.0, -hy - wall / 2, hx, wall / 2),
    ):
        out.append(box_geom(half=(sx, sy, hz), pos=(x, y, hz), rgba=rgba))
    return "".join(out)


@dataclass(frozen=True)
class ObjectVariant:
    """A movable object: its geoms (XML, in its body frame: origin at the centre of its bounding box)
    and what a plan needs: ``half`` (3,) half extents of that box, ``grasp_offset`` (3,) the grasp point
    in the body frame, ``symmetry`` the yaw period (rad) of its grasp (0: round, any yaw), ``kind`` a shape
    class (sorting: which bin)."""

    name: str
    geoms: str
    half: tuple[float, float, float]
    grasp_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    symmetry: float = math.pi
    kind: str = ""
    params: dict = field(default_factory=dict)

    @property
    def grasp_z(self) -> float:
        """Tool centre point height of the grasp when the object rests on the table."""
        return max(MIN_TCP_Z, 2 * self.half[2] - 0.015)


@dataclass(frozen=True)
class Fixture:
    """A static body (geoms XML in its frame, origin on the table) and its sizes for plans / predicates."""

    name: str
    geoms: str
    params: dict = field(default_factory=dict)


@dataclass
class TaskLayout:
    """Where an episode starts: the object (variant name, centre (3,), yaw rad) and the target fixture
    (name, position (3,) on the table, yaw rad); ``fixtures`` places other fixtures {name: (pos (3,), yaw)}."""

    object: str
    object_position: np.ndarray
    object_yaw: float
    target: str
    target_position: np.ndarray
    target_yaw: float = 0.0
    fixtures: dict[str, tuple[np.ndarray, float]] = field(default_factory=dict)
    split: str = "train"


@dataclass
class SceneState:
    """What a success predicate reads from the simulator: the object's centre (3,) and rotation (3, 3),
    the target fixture's position (3,) and yaw, and the layout (variant names)."""

    object_position: np.ndarray
    object_rotation: np.ndarray
    target_position: np.ndarray
    target_yaw: float
    layout: TaskLayout


@dataclass
class Waypoint:
    """An absolute tool target: position (3,), rotation (3, 3), gripper opening in [0, 1]; wait
    ``hold_periods`` there; ``speed`` (m/s) and ``tolerance`` (m) override the expert's."""

    position: np.ndarray
    rotation: np.ndarray
    gripper: float
    hold_periods: int = 0
    speed: float | None = None
    tolerance: float | None = None


@dataclass
class PlanContext:
    """Privileged state a plan stage reads: tool pose (3,), (3, 3); object pose (3,), (3, 3); target
    position (3,) and yaw; the object's variant; the expert's settings."""

    ee_position: np.ndarray
    ee_rotation: np.ndarray
    object_position: np.ndarray
    object_rotation: np.ndarray
    target_position: np.ndarray
    target_yaw: float
    variant: ObjectVariant
    hover_z: float = 0.15
    force_yaw_zero: bool = False


def in_box(*, point: np.ndarray, centre: np.ndarray, yaw: float, half: tuple[float, float]) -> bool:
    """Whether ``point`` (3,) lies inside the footprint of half sizes ``half`` (2,) centred at ``centre``
    (3,) turned by ``yaw`` (the z coordinates are not compared)."""
    d = np.asarray(point[:2], dtype=np.float64) - np.asarray(centre[:2], dtype=np.float64)
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
    return bool(np.all(np.abs(local) <= np.asarray(half)))


def upright(rotation: np.ndarray, *, max_tilt_deg: float = 10.0) -> bool:
    """Whether a body's z axis is within ``max_tilt_deg`` of the vertical, up or down (rotation (3, 3)): the
    objects are symmetric top to bottom, so an upside-down one fits as well."""
    return abs(float(np.asarray(rotation)[2, 2])) >= math.cos(math.radians(max_tilt_deg))


class TwinTask:
    """A task of the twin. Subclasses set the class attributes and implement the methods below."""

    name: str = ""
    description: str = ""
    max_steps: int = 300
    hover_z: float = 0.15
    # Whether the object's yaw must be matched to the target's to succeed (the yaw-0 expert fails).
    orientation_matters: bool = False

    def objects(self, *, split: str) -> list[ObjectVariant]:
        raise NotImplementedError

    def fixtures(self, *, split: str) -> list[Fixture]:
        raise NotImplementedError

    def sample_layout(self, rng: np.random.Generator, *, split: str = "train") -> TaskLayout:
        raise NotImplementedError

    def is_success(self, state: SceneState) -> bool:
        raise NotImplementedError

    def stages(self) -> tuple:
        """Plan stages: callables ``stage(ctx: PlanContext) -> list[Waypoint]``, run in order."""
        return (self.pick, self.place)

    def variant(self, name: str, *, split: str) -> ObjectVariant:
        for v in self.objects(split=split):
            if v.name == name:
                return v
        raise KeyError(f"task '{self.name}' ({split}) has no object '{name}'")

    # --- MJCF ---
    def objects_xml(self, *, split: str) -> str:
        """The ``<body>`` s (XML) of this task's fixtures and objects, all parked."""
        check_split(split)
        out, i = [], 0
        for f in self.fixtures(split=split):
            out.append(f'    <body name="{f.name}" pos="{vec(parked_position(i, 0.0))}">{f.geoms}</body>\n')
            i += 1
        for v in self.objects(split=split):
            pos = parked_position(i, v.half[2])
            out.append(
                f'    <body name="{v.name}" pos="{vec(pos)}"><freejoint name="{v.name}_free"/>{v.geoms}</body>\n'
            )
            i += 1
        return "".join(out)

    # --- plans shared by the tasks ---
    def grasp_yaw(self, ctx: PlanContext) -> float:
        """Tool yaw of the grasp: the object's yaw folded by its symmetry (0 when forced)."""
        if ctx.force_yaw_zero or ctx.variant.symmetry <= 0:
            return 0.0
        return fold_yaw(yaw_of(ctx.object_rotation), ctx.variant.symmetry)

    def pick(self, ctx: PlanContext) -> list[Waypoint]:
        """Top grasp at the variant's grasp point: above, down, close, lift."""
        rot = tool_rotation(self.grasp_yaw(ctx))
        v = ctx.variant
        g = np.asarray(ctx.object_position) + np.asarray(ctx.object_rotation) @ np.asarray(v.grasp_offset)
        gz = v.grasp_z
        return [
            Waypoint(np.array([g[0], g[1], ctx.hover_z]), rot, 1.0),
            Waypoint(np.array([g[0], g[1], gz]), rot, 1.0),
            Waypoint(np.array([g[0], g[1], gz]), rot, 0.0, hold_periods=10),
            Waypoint(np.array([g[0], g[1], ctx.hover_z]), rot, 0.0),
        ]

    def carry_pose(
        self, ctx: PlanContext, *, xy: np.ndarray, object_yaw: float | None = None, period: float = math.pi
    ) -> tuple[np.ndarray, np.ndarray]:
        """Tool xy (2,) and rotation (3, 3) that put the held object's centre at ``xy`` (2,) with its yaw at
        ``object_yaw`` (+ a multiple of ``period``, the nearest turn from now); ``None`` or a forced yaw 0
        keep the tool at yaw 0. Uses where the object sits in the hand now."""
        theta = tool_yaw(ctx.ee_rotation)
        d = np.asarray(ctx.object_position[:2]) - np.asarray(ctx.ee_position[:2])
        d_hand = yaw_rotation(-theta)[:2, :2] @ d
        if object_yaw is None or ctx.force_yaw_zero:
            new = 0.0
        else:
            rel = yaw_of(ctx.object_rotation) - theta
            new = theta + fold_yaw(object_yaw - rel - theta, period)
        ee_xy = np.asarray(xy[:2]) - yaw_rotation(new)[:2, :2] @ d_hand
        return ee_xy, tool_rotation(new)

    def held_height(self, ctx: PlanContext) -> float:
        """Height of the held object's bottom below the tool centre point (m)."""
        return float(ctx.ee_position[2] - (ctx.object_position[2] - ctx.variant.half[2]))


def check_split(split: str) -> None:
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got '{split}'")


def parked_position(index: int, half_height: float) -> np.ndarray:
    """Where body ``index`` of a scene waits when an episode does not use it (3,)."""
    return np.array([PARK_X, -1.5 + PARK_STEP * index, PARK_Z + half_height + 1e-3])
