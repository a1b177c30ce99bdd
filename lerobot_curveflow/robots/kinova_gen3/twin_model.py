"""MJCF of the Kinova Gen3 7-DoF twin: arm, 2F-85-like parallel gripper, tabletop, camera (+ a task's bodies).

Written for this project from Kinova's published Gen3 7-DoF kinematics (the joint-to-joint offsets and
frame rotations of the user guide's kinematic description, joint axes along each frame's z, the
actuator soft limits of joints 2, 4 and 6). Link shapes are capsules, not the vendor meshes: the twin
is for plumbing and scripted tasks, not for contact-accurate simulation.

With all joints at 0 the arm stands straight up ("candle", as on the real arm); the Kortex "Home"
pose (0, 15, 180, 230, 0, 55, 90) deg points the gripper down in front of the base.
The base frame is MuJoCo's world frame; the table surface is z = 0.
"""

from __future__ import annotations

import math

import numpy as np

PI = math.pi
# (parent-to-joint translation (m), rotation about x (rad), lower, upper limit (rad), capsule radius (m)).
# Joint i rotates about the z axis of its own frame. Continuous joints get +-2 pi in the twin.
GEN3_JOINTS: tuple[tuple[tuple[float, float, float], float, float, float, float], ...] = (
    ((0.0, 0.0, 0.15643), PI, -2 * PI, 2 * PI, 0.048),
    ((0.0, 0.005375, -0.12838), PI / 2, -math.radians(128.9), math.radians(128.9), 0.046),
    ((0.0, -0.21038, -0.006375), -PI / 2, -2 * PI, 2 * PI, 0.045),
    ((0.0, 0.006375, -0.21038), PI / 2, -math.radians(147.8), math.radians(147.8), 0.044),
    ((0.0, -0.20843, -0.006375), -PI / 2, -2 * PI, 2 * PI, 0.038),
    ((0.0, 0.00017505, -0.10593), PI / 2, -math.radians(120.3), math.radians(120.3), 0.036),
    ((0.0, -0.10593, -0.00017505), -PI / 2, -2 * PI, 2 * PI, 0.036),
)
# Bracelet to tool flange, then the flange frame is flipped so that its z points out of the arm.
FLANGE_OFFSET = (0.0, 0.0, -0.061525)
JOINT_NAMES = tuple(f"joint_{i + 1}" for i in range(7))
# 2F-85-like gripper: body length to the pinch point (tool centre point) and finger travel.
TCP_OFFSET = 0.12
FINGER_TRAVEL = 0.0425  # per finger; opening = 2 * travel = 85 mm
FINGER_JOINTS = ("finger_left", "finger_right")
TCP_SITE = "pinch"

# Sorting task objects.
PART_HALF = 0.02  # 4 cm cube
BIN_INNER_HALF = 0.07  # 14 cm square inside
BIN_WALL = 0.01
BIN_HEIGHT = 0.05

_ARM_GEOM = 'contype="2" conaffinity="0"'
_WORLD_GEOM = 'contype="1" conaffinity="3"'  # as tasks.base.WORLD_GEOM


def _vec(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in v)


def _arm_bodies(*, with_fingers: bool) -> str:
    """Nested <body> chain from joint 1 to the gripper (XML string)."""
    xml_open, xml_close = [], []
    indent = "    "
    for i, (pos, rx, lo, hi, rad) in enumerate(GEN3_JOINTS):
        name = JOINT_NAMES[i]
        child = GEN3_JOINTS[i + 1][0] if i + 1 < len(GEN3_JOINTS) else FLANGE_OFFSET
        d = indent * (i + 2)
        xml_open.append(
            f'{d}<body name="link_{i + 1}" pos="{_vec(pos)}" euler="{rx:.12g} 0 0" gravcomp="1">\n'
            f'{d}  <joint name="{name}" axis="0 0 1" range="{lo:.9g} {hi:.9g}" damping="2" armature="0.1"/>\n'
            f'{d}  <geom type="capsule" fromto="0 0 0 {_vec(child)}" size="{rad}" rgba="0.25 0.27 0.3 1" '
            f"{_ARM_GEOM}/>\n"
        )
        xml_close.append(f"{d}</body>\n")
    d = indent * 9
    fingers = ""
    if with_fingers:
        for side, sign in (("left", 1.0), ("right", -1.0)):
            fingers += (
                f'{d}  <body name="finger_{side}_link">\n'
                f'{d}    <joint name="finger_{side}" type="slide" axis="0 {sign:g} 0" range="0 {FINGER_TRAVEL}" '
                f'damping="5" armature="0.01"/>\n'
                f'{d}    <geom type="box" pos="0 {sign * 0.012:.4f} 0.085" size="0.010 0.006 0.018" '
                f'rgba="0.15 0.15 0.15 1" {_ARM_GEOM}/>\n'
                f'{d}    <geom name="pad_{side}" type="box" pos="0 {sign * 0.006:.4f} {TCP_OFFSET}" '
                f'size="0.011 0.006 0.022" friction="1.5 0.02 0.001" rgba="0.1 0.1 0.1 1" mass="0.05" '
                f"{_ARM_GEOM}/>\n"
                f"{d}  </body>\n"
            )
    gripper = (
        f'{d}<body name="tool_flange" pos="{_vec(FLANGE_OFFSET)}" euler="{PI:.12g} 0 0" gravcomp="1">\n'
        f'{d}  <geom type="cylinder" pos="0 0 0.035" size="0.038 0.035" rgba="0.12 0.12 0.12 1" '
        f'mass="0.6" {_ARM_GEOM}/>\n'
        f'{d}  <geom type="box" pos="0 0 0.0725" size="0.02 0.03 0.0025" rgba="0.12 0.12 0.12 1" '
        f'mass="0.05" {_ARM_GEOM}/>\n'
        f'{d}  <site name="{TCP_SITE}" pos="0 0 {TCP_OFFSET}" size="0.004" rgba="1 0 0 0.5"/>\n'
        f"{fingers}"
        f"{d}</body>\n"
    )
    return "".join(xml_open) + gripper + "".join(reversed(xml_close))


def _actuators(*, with_fingers: bool) -> str:
    gains = (2000, 2000, 2000, 2000, 800, 800, 800)
    forces = (80, 80, 80, 80, 30, 30, 30)
    out = ["  <actuator>\n"]
    for name, kp, f in zip(JOINT_NAMES, gains, forces):
        out.append(
            f'    <position name="act_{name}" joint="{name}" kp="{kp}" dampratio="1" '
            f'forcerange="{-f} {f}" ctrlrange="-7 7"/>\n'
        )
    if with_fingers:
        for side in ("left", "right"):
            out.append(
                f'    <position name="act_finger_{side}" joint="finger_{side}" kp="600" dampratio="1" '
                f'forcerange="-25 25" ctrlrange="0 {FINGER_TRAVEL}"/>\n'
            )
    out.append("  </actuator>\n")
    return "".join(out)


def mujoco_camera_axes(camera_to_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position (3,) and MuJoCo ``xyaxes`` (6,) of an OpenCV-convention camera-to-base (4, 4).

    MuJoCo cameras look along -z with y up: R_mj = R_cv diag(1, -1, -1).
    """
    rot_mj = camera_to_base[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    return camera_to_base[:3, 3].copy(), np.concatenate([rot_mj[:, 0], rot_mj[:, 1]])


def arm_xml(*, timestep: float = 0.002) -> str:
    """MJCF of the arm alone (no fingers, no scene): the inverse-kinematics model."""
    return (
        '<mujoco model="kinova_gen3_ik">\n'
        f'  <compiler angle="radian" autolimits="true"/>\n  <option timestep="{timestep}"/>\n'
        "  <worldbody>\n"
        f"{_arm_bodies(with_fingers=False)}"
        "  </worldbody>\n"
        "</mujoco>\n"
    )


def scene_xml(
    *,
    camera_to_base: np.ndarray,
    camera_name: str = "front",
    fovy_deg: float = 58.0,
    width: int = 160,
    height: int = 120,
    timestep: float = 0.002,
    objects_xml: str | None = None,
) -> str:
    """MJCF of the whole twin: table (top at z = 0), arm + gripper, a task's bodies, the camera.

    ``objects_xml``: the task's ``<body>`` s (``TwinTask.objects_xml``); None: the sorting task's.
    """
    cam_pos, cam_xy = mujoco_camera_axes(np.asarray(camera_to_base, dtype=np.float64))
    if objects_xml is None:
        from .tasks.sort import SortTask

        objects_xml = SortTask().objects_xml(split="train")
    return (
        '<mujoco model="kinova_gen3_twin">\n'
        '  <compiler angle="radian" autolimits="true"/>\n'
        f'  <option timestep="{timestep}" integrator="implicitfast" cone="elliptic" impratio="5"/>\n'
        '  <statistic extent="2" center="0.4 0 0.2"/>\n'
        f'  <visual><global offwidth="{max(640, width)}" offheight="{max(480, height)}"/>'
        '<map znear="0.01" zfar="5"/><quality shadowsize="0"/></visual>\n'
        "  <worldbody>\n"
        '    <light pos="0.5 0 2.0" dir="0 0 -1" diffuse="0.8 0.8 0.8"/>\n'
        '    <light pos="1.5 -1 1.5" dir="-1 1 -1" diffuse="0.3 0.3 0.3"/>\n'
        f'    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.1" rgba="0.5 0.5 0.5 1" {_WORLD_GEOM}/>\n'
        f'    <geom name="table" type="box" pos="0.45 0 -0.02" size="0.65 0.75 0.02" rgba="0.76 0.66 0.5 1" '
        f"{_WORLD_GEOM}/>\n"
        '    <geom name="base" type="cylinder" pos="0 0 0.075" size="0.05 0.075" rgba="0.25 0.27 0.3 1" '
        'contype="0" conaffinity="0"/>\n'
        f"{_arm_bodies(with_fingers=True)}"
        f"{objects_xml}"
        f'    <camera name="{camera_name}" pos="{_vec(cam_pos)}" xyaxes="{_vec(cam_xy)}" fovy="{fovy_deg}"/>\n'
        "  </worldbody>\n"
        f"{_actuators(with_fingers=True)}"
        "</mujoco>\n"
    )
