"""Scripted experts for Fetch Push and PickAndPlace (and Reach) using the simulator's privileged state.

Each expert maps the underlying Fetch observation (gripper, object pose, goal) to the env's 4-D action;
they are used only to collect demonstrations and to test the env, never by the policy.
"""

from __future__ import annotations

import numpy as np

from lerobot_curveflow.envs.fetch_schema import ACTION_SCALE  # metres of mocap motion per unit action


def _move(*, grip: np.ndarray, target: np.ndarray, gripper: float, gain: float = 1.0) -> np.ndarray:
    delta = np.clip(gain * (target - grip) / ACTION_SCALE, -1.0, 1.0)
    return np.array([*delta, gripper], dtype=np.float32)


class PushExpert:
    """Lift, approach 6 cm behind the block on the block->goal line, descend, push; re-approach if off-line.

    Once the block is within ``hold`` of the goal (Fetch counts success within 5 cm) the arm holds still:
    pushing on would only chase millimetre offsets (the push direction flips with them), which the policy
    cannot see in a point cloud and which would fill most of each demonstration with unpredictable moves.
    """

    def __init__(
        self,
        *,
        behind: float = 0.06,
        lift: float = 0.06,
        off_line: float = 0.02,
        contact: float = 0.045,
        step: float = 0.025,
        hold: float = 0.03,
    ):
        self.behind, self.lift, self.off_line = behind, lift, off_line
        self.contact, self.step, self.hold = contact, step, hold
        self.pushing = False

    def reset(self) -> None:
        self.pushing = False

    def __call__(self, raw: dict[str, np.ndarray]) -> np.ndarray:
        o = raw["observation"]
        grip, obj, goal = o[0:3], o[3:6], raw["desired_goal"]
        to_goal = goal[:2] - obj[:2]
        dist = float(np.linalg.norm(to_goal))
        if dist < self.hold:
            self.pushing = False
            return _move(grip=grip, target=grip, gripper=-1.0)
        u = to_goal / dist
        rel = grip[:2] - obj[:2]
        along = float(rel @ u)
        perp = float(abs(rel[0] * u[1] - rel[1] * u[0]))
        if self.pushing and (perp > self.off_line or along > -0.01):
            self.pushing = False
        if self.pushing:
            return self._push(grip=grip, obj=obj, u=u, dist=dist)
        behind = obj[:2] - u * self.behind
        high = obj[2] + self.lift
        xy_err = float(np.linalg.norm(grip[:2] - behind))
        if xy_err > 0.012:
            if grip[2] < high - 0.01:  # lift first, straight up
                return _move(grip=grip, target=np.array([*grip[:2], high]), gripper=-1.0)
            return _move(grip=grip, target=np.array([*behind, high]), gripper=-1.0)
        if grip[2] > obj[2] + 0.008:
            return _move(grip=grip, target=np.array([*behind, obj[2]]), gripper=-1.0)
        self.pushing = True
        return self._push(grip=grip, obj=obj, u=u, dist=dist)

    def _push(self, *, grip: np.ndarray, obj: np.ndarray, u: np.ndarray, dist: float) -> np.ndarray:
        # Aim at the contact point on the block->goal line, advanced by at most `step` towards the goal.
        target_xy = obj[:2] - u * self.contact + u * min(dist, self.step)
        return _move(grip=grip, target=np.array([*target_xy, obj[2]]), gripper=-1.0)


class PickAndPlaceExpert:
    """Move above the block open, descend, close for 3 steps, carry to the goal; retry if the grasp slips."""

    def __init__(self, *, hover: float = 0.08, close_steps: int = 3):
        self.hover, self.close_steps = hover, close_steps
        self.closed_for = 0

    def reset(self) -> None:
        self.closed_for = 0

    def __call__(self, raw: dict[str, np.ndarray]) -> np.ndarray:
        o = raw["observation"]
        grip, obj, goal = o[0:3], o[3:6], raw["desired_goal"]
        if self.closed_for >= self.close_steps and np.linalg.norm(obj - grip) > 0.03:
            self.closed_for = 0  # dropped: start over
        if self.closed_for >= self.close_steps:
            return _move(grip=grip, target=goal, gripper=-1.0, gain=1.0)
        if self.closed_for > 0:
            self.closed_for += 1
            return _move(grip=grip, target=obj, gripper=-1.0)
        xy_err = float(np.linalg.norm(grip[:2] - obj[:2]))
        if xy_err > 0.01:
            high = max(obj[2] + self.hover, grip[2]) if xy_err > 0.05 else obj[2] + self.hover
            return _move(grip=grip, target=np.array([*obj[:2], high]), gripper=1.0)
        if grip[2] > obj[2] + 0.005:
            return _move(grip=grip, target=obj, gripper=1.0)
        self.closed_for = 1
        return _move(grip=grip, target=obj, gripper=-1.0)


class ReachExpert:
    """Move the gripper straight to the goal."""

    def reset(self) -> None:
        return None

    def __call__(self, raw: dict[str, np.ndarray]) -> np.ndarray:
        return _move(grip=raw["observation"][0:3], target=raw["desired_goal"], gripper=0.0)


def make_expert(task: str):
    """The scripted expert for a task name ("push" | "pick_and_place" | "reach")."""
    experts = {"push": PushExpert, "pick_and_place": PickAndPlaceExpert, "reach": ReachExpert}
    if task not in experts:
        raise ValueError(f"No scripted expert for task '{task}'; expected one of {sorted(experts)}")
    return experts[task]()
