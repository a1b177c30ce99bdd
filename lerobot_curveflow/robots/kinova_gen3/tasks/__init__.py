"""The twin's tasks, after the paper's real-robot tasks; ``get_task(name)`` gives one.

- ``sort``: a cube into a bin (the twin's first task, the default);
- ``sort_shapes``: a box or a cylinder into the bin of its shape ("sorting parts");
- ``ring_peg``: a ring over a peg ("Hanoi");
- ``battery_slot``: a battery-like block into a slot with 2.5 mm clearance ("insert the battery");
- ``tool_container``: an elongated tool into a long container ("hammer cleanup").

Each has a ``train`` and an ``unseen`` split (held-out object shapes or sizes). Pure NumPy.
"""

from __future__ import annotations

from .base import SPLITS, SceneState, TaskLayout, TwinTask, Waypoint
from .battery_slot import BatterySlotTask
from .ring_peg import RingPegTask
from .sort import SortTask
from .sort_shapes import SortShapesTask
from .tool_container import ToolContainerTask

_TASKS: dict[str, type[TwinTask]] = {
    t.name: t for t in (SortTask, SortShapesTask, RingPegTask, BatterySlotTask, ToolContainerTask)
}
TASK_NAMES = tuple(_TASKS)
DEFAULT_TASK = "sort"


def get_task(name: str) -> TwinTask:
    """The task called ``name`` (one of ``TASK_NAMES``)."""
    if name not in _TASKS:
        raise ValueError(f"unknown kinova_gen3 twin task '{name}'; expected one of {list(TASK_NAMES)}")
    return _TASKS[name]()


__all__ = [
    "DEFAULT_TASK",
    "SPLITS",
    "TASK_NAMES",
    "SceneState",
    "TaskLayout",
    "TwinTask",
    "Waypoint",
    "get_task",
]
