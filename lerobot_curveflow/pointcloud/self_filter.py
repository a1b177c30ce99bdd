"""Removing the robot's own points from a cloud: capsules around its links, placed by its joint angles.

An eye-to-hand camera sees the arm: on the Kinova twin 180-193 of 256 sampled points were on the arm at
the start of an episode (results/README.md, section 9), while the state already says where the arm is.
The filter drops every point within ``margin`` of a link's capsule (radius + margin from its segment)
before the cloud is sampled, so that farthest point sampling spends the points on the scene.

A robot is named by its entry in ``ROBOTS``: the state key and the indices of its joint angles in that
state, and a function from joint angles (K, J) to capsules (starts (K, C, 3), ends (K, C, 3), radii (C,)).
The capsules of one cloud come from the state of its own frame, so a dataset's window and a live frame
are filtered alike (``processor.DepthToPointsStep(self_filter=...)``).
"""

from __future__ import annotations

import importlib
import numbers
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

# Margins in metres: more than this is a unit mistake (millimetres given as metres), not a margin.
MAX_MARGIN_M = 0.2


@dataclass(frozen=True)
class RobotLinks:
    """Where a robot's joint angles are in its state (their indices, and the state's feature names there),
    and its link capsules as a function of them."""

    state_key: str
    joint_indices: tuple[int, ...]
    joint_names: tuple[str, ...]
    capsules: str  # "module:function", (K, J) joint angles (rad) -> (starts, ends, radii), imported lazily

    def capsules_fn(self) -> Callable[[Tensor], tuple[Tensor, Tensor, Tensor]]:
        module, name = self.capsules.split(":")
        return getattr(importlib.import_module(module), name)


ROBOTS: dict[str, RobotLinks] = {
    # observation.state (17,) = tool position (3), rotation 6-D (6), gripper (1), joint angles (7, rad)
    "kinova_gen3": RobotLinks(
        state_key="observation.state",
        joint_indices=tuple(range(10, 17)),
        joint_names=tuple(f"joint_{i + 1}.pos" for i in range(7)),
        capsules="lerobot_curveflow.robots.kinova_gen3.link_capsules:link_capsules",
    ),
    # the same arm in joint space (--env.control=joint, rewrite_with_lerobot.py --joint-space):
    # observation.state (8,) = joint angles (7, rad), gripper (1)
    "kinova_gen3_joint_space": RobotLinks(
        state_key="observation.state",
        joint_indices=tuple(range(7)),
        joint_names=tuple(f"joint_{i + 1}.pos" for i in range(7)),
        capsules="lerobot_curveflow.robots.kinova_gen3.link_capsules:link_capsules",
    ),
}


def outside_capsules(*, points: Tensor, cloud: Tensor, starts: Tensor, ends: Tensor, radii: Tensor) -> Tensor:
    """Which points are farther than every capsule's radius from its segment: (M,) bool.

    points (M, 3) with their cloud index (M,); starts, ends (K, C, 3): each cloud's capsules; radii (C,).
    A point on a capsule's surface (distance == radius) counts as inside. One pass over (M, 3) per capsule
    (one cloud's capsule broadcast, several clouds' gathered per point).
    """
    keep = torch.ones(points.shape[0], dtype=torch.bool, device=points.device)
    single = starts.shape[0] == 1
    axes = ends - starts  # (K, C, 3)
    radii2 = (radii.double() ** 2).tolist()  # one host read, not one per capsule
    for c in range(starts.shape[-2]):
        a, axis = (starts[0, c], axes[0, c]) if single else (starts[cloud, c], axes[cloud, c])
        rel = points - a
        length2 = (axis * axis).sum(-1).clamp_min(1e-12)
        t = ((rel * axis).sum(-1) / length2).clamp(0.0, 1.0)
        gap = rel - t[..., None] * axis
        keep &= (gap * gap).sum(-1) > radii2[c]
    return keep


class SelfFilter:
    """Drops the points on the robot's links (module docstring). ``robot``: a key of ``ROBOTS``; ``margin``
    (m): added to every capsule's radius (depth noise, calibration, the real links' shapes)."""

    def __init__(self, *, robot: str, margin: float = 0.01):
        if robot not in ROBOTS:
            raise ValueError(f"self_filter: unknown robot {robot!r}; known: {sorted(ROBOTS)}")
        margin = float(margin)
        if not 0.0 <= margin <= MAX_MARGIN_M:
            raise ValueError(
                f"self_filter: margin {margin} must be in metres, between 0 and {MAX_MARGIN_M} "
                "(a margin in millimetres given as metres?)"
            )
        self.robot, self.margin = robot, margin
        self.links = ROBOTS[robot]
        self._capsules = self.links.capsules_fn()

    @classmethod
    def from_config(cls, config: dict[str, Any] | None) -> SelfFilter | None:
        """``{"robot": ..., "margin": m}`` (margin optional) -> a filter; None -> None."""
        if config is None:
            return None
        if (
            not isinstance(config, dict)
            or not isinstance(config.get("robot"), str)
            or set(config) - {"robot", "margin"}
        ):
            raise ValueError(f"self_filter must be {{'robot': <name>, 'margin': <metres>}}, got {config!r}")
        margin = config.get("margin", 0.01)
        if isinstance(margin, bool) or not isinstance(margin, numbers.Real):
            raise ValueError(f"self_filter: margin must be a number of metres, got {margin!r}")
        return cls(robot=config["robot"], margin=margin)

    def to_config(self) -> dict[str, Any]:
        return {"robot": self.robot, "margin": self.margin}

    @property
    def state_key(self) -> str:
        return self.links.state_key

    def joints(self, state: Tensor, *, lead: tuple[int, ...]) -> tuple[Tensor, Tensor]:
        """The joint angles (K, J) float64 of a state (*lead, S), K = prod(lead), and which are finite (K,).

        The state's lead dims must be the depth's (one state per cloud, in the same order). A frame whose
        joints are not finite has no capsules to place: the caller decides (a live frame holds, training
        raises).
        """
        state = torch.as_tensor(state)
        need = max(self.links.joint_indices) + 1
        if state.ndim == 0 or tuple(state.shape[:-1]) != tuple(lead) or state.shape[-1] < need:
            raise ValueError(
                f"self_filter ({self.robot}): '{self.state_key}' has shape {tuple(state.shape)}; expected "
                f"(*{tuple(lead)}, >= {need}): the depth's batch/window dims, then a state with the joint "
                f"angles at {self.links.joint_indices[0]}-{self.links.joint_indices[-1]}"
            )
        joints = state.reshape(-1, state.shape[-1])[:, list(self.links.joint_indices)].to(torch.float64)
        return joints, torch.isfinite(joints).all(-1)

    def check_state_names(self, names: list[str] | None, *, where: str) -> None:
        """A dataset's state names must have the robot's joints at their indices (ValueError naming both)."""
        idx = list(self.links.joint_indices)
        have = None if names is None or len(names) <= max(idx) else [names[i] for i in idx]
        if have != list(self.links.joint_names):
            raise ValueError(
                f"self_filter ({self.robot}): the '{self.state_key}' of {where} is named {names}, without "
                f"{list(self.links.joint_names)} at {idx[0]}-{idx[-1]}: not this robot's state"
            )

    def keep(self, *, points: Tensor, cloud: Tensor, joints: Tensor) -> Tensor:
        """points (M, 3) with their cloud index (M,) into joints (K, J) -> (M,) bool: off the robot."""
        starts, ends, radii = self._capsules(joints.to(points.device))
        starts, ends = starts.to(points.dtype), ends.to(points.dtype)
        return outside_capsules(
            points=points, cloud=cloud, starts=starts, ends=ends, radii=radii + self.margin
        )

    def keep_dense(self, *, points: Tensor, joints: Tensor) -> Tensor:
        """points (K, P, 3) -> (K, P) bool, each cloud by its own joints (K, J)."""
        k, p = points.shape[:2]
        cloud = torch.arange(k, device=points.device).repeat_interleave(p)
        return self.keep(points=points.reshape(-1, 3), cloud=cloud, joints=joints).reshape(k, p)


__all__ = ["ROBOTS", "RobotLinks", "SelfFilter", "outside_capsules"]
