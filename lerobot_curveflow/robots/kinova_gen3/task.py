"""The twin's sorting task (kept under its first name; the tasks live in ``tasks/``)."""

from .tasks.sort import (
    BIN_X,
    BIN_Y,
    PART_X,
    PART_Y,
    PART_YAW,
    TASK_DESCRIPTION,
    SortLayout,
    part_in_bin,
    sample_layout,
)

__all__ = [
    "BIN_X", "BIN_Y", "PART_X", "PART_Y", "PART_YAW", "TASK_DESCRIPTION", "SortLayout", "part_in_bin", "sample_layout",
]  # fmt: skip
