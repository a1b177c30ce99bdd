"""Scripted experts of the twin's tasks: a waypoint state machine over a task's plan stages.

Uses privileged twin state (object pose, target fixture pose). Each period it moves a "carrot" pose
towards the current waypoint at ``speed`` (and ``angular_speed``) and returns it as an absolute tool pose
target, so the targets stay well inside the robot's per-command step limits. When a stage's waypoints
are done it asks the task for the next stage with the state at that moment (``tasks/base.py``).
``force_yaw_zero`` keeps the tool at yaw 0 throughout (grasp and place): the ablation that shows which
tasks need the object turned.
"""

from __future__ import annotations

import math

import numpy as np

from .safety import limit_position_step, limit_rotation_step, rotation_angle
from .tasks import TwinTask, Waypoint, get_task
from .tasks.base import DOWN_ROTATION, Z_AXIS, ObjectVariant, PlanContext

__all__ = ["DOWN_ROTATION", "SortExpert", "TaskExpert", "Waypoint", "Z_AXIS", "grasp_yaw"]


def grasp_yaw(part_rotation: np.ndarray) -> float:
    """Yaw (rad) of the part's faces about the vertical, folded into [-pi/4, pi/4) (a cube is 4-fold)."""
    yaw = math.atan2(part_rotation[1, 0], part_rotation[0, 0])
    return (yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4


class TaskExpert:
    """Runs ``task``'s plan stages for its object ``variant`` (default: the task's first train object)."""

    def __init__(
        self,
        *,
        task: TwinTask | str = "sort",
        variant: ObjectVariant | None = None,
        speed: float = 0.15,
        angular_speed: float = math.radians(90),
        period_s: float = 0.05,
        hover_z: float | None = None,
        tolerance: float = 0.005,
        force_yaw_zero: bool = False,
    ):
        self.task = get_task(task) if isinstance(task, str) else task
        self.variant = variant if variant is not None else self.task.objects(split="train")[0]
        self.period_s = period_s
        self.step = speed * period_s
        self.ang_step = angular_speed * period_s
        self.hover_z = self.task.hover_z if hover_z is None else hover_z
        self.tolerance = tolerance
        self.force_yaw_zero = force_yaw_zero
        self.reset()

    def reset(self) -> None:
        self.waypoints: list[Waypoint] | None = None
        self.stage = 0
        self.index = 0
        self.held = 0
        self.carrot_pos: np.ndarray | None = None
        self.carrot_rot: np.ndarray | None = None

    @property
    def done(self) -> bool:
        return (
            self.waypoints is not None
            and self.index >= len(self.waypoints)
            and self.stage + 1 >= len(self.task.stages())
        )

    def _context(self, *, target_yaw: float, **poses: np.ndarray) -> PlanContext:
        arrays = {k: np.asarray(v, dtype=np.float64) for k, v in poses.items()}
        return PlanContext(
            **arrays,
            target_yaw=float(target_yaw),
            variant=self.variant,
            hover_z=self.hover_z,
            force_yaw_zero=self.force_yaw_zero,
        )

    def __call__(
        self,
        *,
        ee_position: np.ndarray,
        ee_rotation: np.ndarray,
        object_position: np.ndarray,
        object_rotation: np.ndarray,
        target_position: np.ndarray,
        target_yaw: float = 0.0,
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """Next tool target: position (3,), rotation (3, 3), gripper opening in [0, 1]."""
        stages = self.task.stages()
        state = dict(
            ee_position=ee_position,
            ee_rotation=ee_rotation,
            object_position=object_position,
            object_rotation=object_rotation,
            target_position=target_position,
            target_yaw=target_yaw,
        )
        if self.waypoints is None:
            self.waypoints = stages[0](self._context(**state))
            self.carrot_pos, self.carrot_rot = np.array(ee_position, dtype=np.float64), np.array(ee_rotation)
        while self.index >= len(self.waypoints) and self.stage + 1 < len(stages):
            self.stage += 1
            self.waypoints, self.index, self.held = stages[self.stage](self._context(**state)), 0, 0
        if self.done:
            last = self.waypoints[-1]
            return last.position.copy(), last.rotation.copy(), last.gripper
        wp = self.waypoints[self.index]
        step = self.step if wp.speed is None else wp.speed * self.period_s
        tol = self.tolerance if wp.tolerance is None else wp.tolerance
        self.carrot_pos, _ = limit_position_step(wp.position, self.carrot_pos, max_step=step)
        self.carrot_rot, _ = limit_rotation_step(wp.rotation, self.carrot_rot, max_angle=self.ang_step)
        reached = np.linalg.norm(np.asarray(ee_position) - wp.position) < tol and rotation_angle(
            np.asarray(ee_rotation), wp.rotation
        ) < math.radians(3)
        if reached or (
            wp.hold_periods and np.allclose(self.carrot_pos, wp.position) and wp.tolerance is None
        ):
            if self.held >= wp.hold_periods:
                self.index += 1
                self.held = 0
            else:
                self.held += 1
        return self.carrot_pos.copy(), self.carrot_rot.copy(), wp.gripper


class SortExpert(TaskExpert):
    """The sorting task's expert: grasp the part from above, carry it, drop it in the bin."""

    def __init__(self, **kwargs):
        kwargs.setdefault("task", "sort")
        super().__init__(**kwargs)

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
        return super().__call__(
            ee_position=ee_position,
            ee_rotation=ee_rotation,
            object_position=part_position,
            object_rotation=part_rotation,
            target_position=bin_position,
        )
