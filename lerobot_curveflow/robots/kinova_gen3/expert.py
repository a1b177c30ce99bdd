"""Scripted expert of the twin's sorting task: grasp the part from above, carry it, drop it in the bin.

Uses privileged twin state (part pose, bin position). Each period it moves a "carrot" pose towards the
current waypoint at ``speed`` (and ``angular_speed``) and returns it as an absolute tool pose target,
so the targets stay well inside the robot's per-command step limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .safety import axis_angle_matrix, limit_position_step, limit_rotation_step, rotation_angle
from .twin_model import BIN_HEIGHT, PART_HALF

DOWN_ROTATION = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
Z_AXIS = np.array([0.0, 0.0, 1.0])


def grasp_yaw(part_rotation: np.ndarray) -> float:
    """Yaw (rad) of the part's faces about the vertical, folded into [-pi/4, pi/4) (a cube is 4-fold)."""
    yaw = math.atan2(part_rotation[1, 0], part_rotation[0, 0])
    return (yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4


@dataclass
class Waypoint:
    position: np.ndarray
    rotation: np.ndarray
    gripper: float
    hold_periods: int = 0  # periods to wait at the waypoint (gripper closing/opening)


class SortExpert:
    """State machine over waypoints: above part, grasp, close, lift, above bin, lower, open, retreat."""

    def __init__(
        self,
        *,
        speed: float = 0.15,
        angular_speed: float = math.radians(90),
        period_s: float = 0.05,
        hover_z: float = 0.15,
        grasp_z: float = 0.03,
        tolerance: float = 0.005,
    ):
        self.step = speed * period_s
        self.ang_step = angular_speed * period_s
        self.hover_z = hover_z
        self.grasp_z = grasp_z
        self.tolerance = tolerance
        self.reset()

    def reset(self) -> None:
        self.waypoints: list[Waypoint] | None = None
        self.index = 0
        self.held = 0
        self.carrot_pos: np.ndarray | None = None
        self.carrot_rot: np.ndarray | None = None

    @property
    def done(self) -> bool:
        return self.waypoints is not None and self.index >= len(self.waypoints)

    def _plan(
        self, *, part_position: np.ndarray, part_rotation: np.ndarray, bin_position: np.ndarray
    ) -> None:
        grasp_rot = axis_angle_matrix(Z_AXIS, grasp_yaw(part_rotation)) @ DOWN_ROTATION
        px, py = part_position[:2]
        bx, by = bin_position[:2]
        release_z = BIN_HEIGHT + PART_HALF + 0.04
        self.waypoints = [
            Waypoint(np.array([px, py, self.hover_z]), grasp_rot, 1.0),
            Waypoint(np.array([px, py, self.grasp_z]), grasp_rot, 1.0),
            Waypoint(np.array([px, py, self.grasp_z]), grasp_rot, 0.0, hold_periods=10),
            Waypoint(np.array([px, py, self.hover_z]), grasp_rot, 0.0),
            Waypoint(np.array([bx, by, self.hover_z]), DOWN_ROTATION, 0.0),
            Waypoint(np.array([bx, by, release_z]), DOWN_ROTATION, 0.0),
            Waypoint(np.array([bx, by, release_z]), DOWN_ROTATION, 1.0, hold_periods=8),
            Waypoint(np.array([bx, by, self.hover_z]), DOWN_ROTATION, 1.0),
        ]

    def __call__(
        self,
        *,
        ee_position: np.ndarray,
        ee_rotation: np.ndarray,
        part_position: np.ndarray,
        part_rotation: np.ndarray,
        bin_position: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """Next tool target: position (3,), rotation (3, 3), gripper opening in [0, 1]."""
        if self.waypoints is None:
            self._plan(part_position=part_position, part_rotation=part_rotation, bin_position=bin_position)
            self.carrot_pos, self.carrot_rot = np.array(ee_position, dtype=np.float64), np.array(ee_rotation)
        if self.done:
            last = self.waypoints[-1]
            return last.position.copy(), last.rotation.copy(), last.gripper
        wp = self.waypoints[self.index]
        self.carrot_pos, _ = limit_position_step(wp.position, self.carrot_pos, max_step=self.step)
        self.carrot_rot, _ = limit_rotation_step(wp.rotation, self.carrot_rot, max_angle=self.ang_step)
        reached = np.linalg.norm(np.asarray(ee_position) - wp.position) < self.tolerance and rotation_angle(
            np.asarray(ee_rotation), wp.rotation
        ) < math.radians(3)
        if reached or (wp.hold_periods and np.allclose(self.carrot_pos, wp.position)):
            if self.held >= wp.hold_periods:
                self.index += 1
                self.held = 0
            else:
                self.held += 1
        return self.carrot_pos.copy(), self.carrot_rot.copy(), wp.gripper
