"""Safety layer between a policy's end-effector targets and the Kinova Gen3 (real arm or twin).

Pure NumPy, shared by both backends. Every limit is applied to an absolute end-effector pose target
(base frame) before anything reaches the arm; what was changed is reported, never silently dropped.

Rotations travel as the continuous 6-D form of the project (first two COLUMNS of the rotation matrix,
r6 = [R[:, 0], R[:, 1]]); :func:`rotation_from_6d` turns a possibly non-orthonormal prediction back
into a rotation by Gram-Schmidt. These two are NumPy twins of ``geometry.rotations``'
``matrix_to_rotation6d`` / ``rotation6d_to_matrix`` (the policy's convention), kept here so that the command
path needs no torch and raises on a degenerate rotation where the policy's version falls back to a fixed
frame; ``tests/robots/kinova_gen3/test_kinova_safety.py`` pins them to each other in float64.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field

import numpy as np

DOWN = np.array([0.0, 0.0, -1.0])


class UnsafeActionError(ValueError):
    """An action that cannot be made safe (NaN/inf, degenerate rotation, missing key)."""


def rotation_from_6d(r6: np.ndarray, *, eps: float = 1e-6) -> np.ndarray:
    """Rotation matrix (3, 3) from the 6-D form (6,) = [R[:, 0], R[:, 1]] by Gram-Schmidt.

    Raises :class:`UnsafeActionError` when the two columns are (nearly) zero or parallel, instead of
    returning NaN.
    """
    r6 = np.asarray(r6, dtype=np.float64)
    if r6.shape != (6,):
        raise UnsafeActionError(f"rotation6d must have shape (6,), got {r6.shape}")
    a, b = r6[:3], r6[3:]
    na = np.linalg.norm(a)
    if na < eps:
        raise UnsafeActionError(f"rotation6d first column has norm {na:.2e} (degenerate rotation)")
    x = a / na
    b_perp = b - np.dot(x, b) * x
    nb = np.linalg.norm(b_perp)
    if nb < eps:
        raise UnsafeActionError("rotation6d columns are parallel (degenerate rotation)")
    y = b_perp / nb
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=1)


def rotation_to_6d(rot: np.ndarray) -> np.ndarray:
    """6-D form (6,) = [R[:, 0], R[:, 1]] of a rotation matrix (3, 3)."""
    rot = np.asarray(rot, dtype=np.float64)
    return np.concatenate([rot[:, 0], rot[:, 1]])


def axis_angle_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' formula: rotation (3, 3) by ``angle`` radians about the unit ``axis`` (3,)."""
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)


def rotation_angle(rot_a: np.ndarray, rot_b: np.ndarray) -> float:
    """Geodesic angle (radians) between two rotations (3, 3)."""
    c = (np.trace(rot_a.T @ rot_b) - 1.0) / 2.0
    return float(math.acos(min(1.0, max(-1.0, c))))


def _log_so3(rot: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) of a rotation matrix (3, 3), robust near 0 and pi."""
    angle = math.acos(min(1.0, max(-1.0, (np.trace(rot) - 1.0) / 2.0)))
    if angle < 1e-9:
        return np.zeros(3)
    if math.pi - angle < 1e-6:
        # Near pi: axis from the symmetric part (R + I) / 2 = k k^T.
        sym = (rot + np.eye(3)) / 2.0
        k = sym[:, int(np.argmax(np.diag(sym)))]
        return k / np.linalg.norm(k) * angle
    w = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    return w / (2.0 * math.sin(angle)) * angle


def cartesian_servo_twist(
    *,
    position: np.ndarray,
    rotation: np.ndarray,
    target_position: np.ndarray,
    target_rotation: np.ndarray,
    gain: float,
    max_speed: float,
    max_angular_speed: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Base-frame twist (linear m/s (3,), angular rad/s (3,)) = gain * pose error, saturated."""
    v = gain * (np.asarray(target_position) - np.asarray(position))
    w = gain * _log_so3(np.asarray(target_rotation) @ np.asarray(rotation).T)
    nv, nw = float(np.linalg.norm(v)), float(np.linalg.norm(w))
    if nv > max_speed:
        v *= max_speed / nv
    if nw > max_angular_speed:
        w *= max_angular_speed / nw
    return v, w


def tilt_angle(rot: np.ndarray) -> float:
    """Angle (radians) between the tool approach axis R[:, 2] and straight down (-z of the base)."""
    return float(math.acos(min(1.0, max(-1.0, float(np.dot(rot[:, 2], DOWN))))))


def clamp_tilt(rot: np.ndarray, *, max_tilt: float) -> tuple[np.ndarray, bool]:
    """Rotate ``rot`` (3, 3) so that its approach axis tilts at most ``max_tilt`` rad from down.

    The correction is the smallest rotation about ``z_tool x down``; yaw about the approach axis is kept.
    Returns the (possibly) corrected rotation and whether it was clamped.
    """
    tilt = tilt_angle(rot)
    if tilt <= max_tilt:
        return rot, False
    axis = np.cross(rot[:, 2], DOWN)
    if np.linalg.norm(axis) < 1e-9:  # pointing straight up: any horizontal axis works
        axis = rot[:, 0]
    return axis_angle_matrix(axis, tilt - max_tilt) @ rot, True


def limit_rotation_step(rot: np.ndarray, rot_ref: np.ndarray, *, max_angle: float) -> tuple[np.ndarray, bool]:
    """Move from ``rot_ref`` towards ``rot`` (both (3, 3)) by at most ``max_angle`` rad on the geodesic."""
    rel = rot @ rot_ref.T
    w = _log_so3(rel)
    angle = float(np.linalg.norm(w))
    if angle <= max_angle:
        return rot, False
    return axis_angle_matrix(w, max_angle) @ rot_ref, True


def limit_position_step(pos: np.ndarray, pos_ref: np.ndarray, *, max_step: float) -> tuple[np.ndarray, bool]:
    """Move from ``pos_ref`` towards ``pos`` (both (3,)) by at most ``max_step`` metres."""
    d = pos - pos_ref
    n = float(np.linalg.norm(d))
    if n <= max_step:
        return pos, False
    return pos_ref + d * (max_step / n), True


@dataclass(kw_only=True)
class SafetyLimits:
    """Limits applied to every end-effector command (base frame, metres, radians)."""

    workspace_min: np.ndarray
    workspace_max: np.ndarray
    max_tilt: float
    max_position_step: float
    max_rotation_step: float
    gripper_min: float = 0.0
    gripper_max: float = 1.0

    def __post_init__(self):
        self.workspace_min = np.asarray(self.workspace_min, dtype=np.float64)
        self.workspace_max = np.asarray(self.workspace_max, dtype=np.float64)
        if self.workspace_min.shape != (3,) or self.workspace_max.shape != (3,):
            raise ValueError("workspace_min and workspace_max must have 3 values (x, y, z)")
        if np.any(self.workspace_min >= self.workspace_max):
            raise ValueError(f"empty workspace box: min {self.workspace_min} >= max {self.workspace_max}")
        if not 0.0 < self.max_tilt <= math.pi:
            raise ValueError(f"max_tilt must be in (0, pi], got {self.max_tilt}")
        if self.max_position_step <= 0 or self.max_rotation_step <= 0:
            raise ValueError("max_position_step and max_rotation_step must be positive")
        if not self.gripper_min < self.gripper_max:
            raise ValueError(f"gripper range is empty: [{self.gripper_min}, {self.gripper_max}]")


@dataclass
class SafeCommand:
    """An end-effector command after the safety layer, with what was clamped and why."""

    position: np.ndarray  # (3,)
    rotation: np.ndarray  # (3, 3)
    gripper: float
    clamps: dict[str, str] = field(default_factory=dict)

    @property
    def clamped(self) -> bool:
        return bool(self.clamps)


def make_safe(
    *,
    position: np.ndarray,
    rotation: np.ndarray,
    gripper: float,
    current_position: np.ndarray,
    current_rotation: np.ndarray,
    limits: SafetyLimits,
) -> SafeCommand:
    """Apply workspace box, orientation (tilt) limit, per-command step limits and gripper range.

    Order: box and tilt on the raw target, then the step limits relative to the MEASURED pose (so a
    stalled arm never accumulates a distant target), then the tilt again (the geodesic step can leave
    the cone slightly). A convex step between two points of the box stays in the box. When the arm
    itself is outside the box or the cone (e.g. Kortex "Home" points the tool forward), the command
    still moves at most one step towards the allowed region instead of jumping into it.
    """
    clamps: dict[str, str] = {}
    pos = np.asarray(position, dtype=np.float64)
    box = np.clip(pos, limits.workspace_min, limits.workspace_max)
    if np.any(box != pos):
        clamps["workspace"] = (
            f"position {np.round(pos, 4).tolist()} clamped to box -> {np.round(box, 4).tolist()}"
        )
    rot, tilted = clamp_tilt(rotation, max_tilt=limits.max_tilt)
    if tilted:
        clamps["orientation"] = (
            f"tool tilt {math.degrees(tilt_angle(rotation)):.1f} deg clamped to "
            f"{math.degrees(limits.max_tilt):.1f} deg"
        )
    cur_pos = np.asarray(current_position, dtype=np.float64)
    step_pos, stepped = limit_position_step(box, cur_pos, max_step=limits.max_position_step)
    if stepped:
        clamps["position_step"] = (
            f"step {np.linalg.norm(box - cur_pos):.4f} m limited to {limits.max_position_step:.4f} m"
        )
    step_rot, rot_stepped = limit_rotation_step(rot, current_rotation, max_angle=limits.max_rotation_step)
    if rot_stepped:
        clamps["rotation_step"] = (
            f"rotation step {math.degrees(rotation_angle(rot, current_rotation)):.1f} deg limited to "
            f"{math.degrees(limits.max_rotation_step):.1f} deg"
        )
        step_rot, _ = clamp_tilt(step_rot, max_tilt=max(limits.max_tilt, tilt_angle(current_rotation)))
    g = float(np.clip(gripper, limits.gripper_min, limits.gripper_max))
    if g != gripper:
        clamps["gripper"] = f"gripper {gripper:.4f} clamped to [{limits.gripper_min}, {limits.gripper_max}]"
    return SafeCommand(position=step_pos, rotation=step_rot, gripper=g, clamps=clamps)


class Watchdog:
    """Trips when no command arrived for ``periods`` control periods of ``period_s`` seconds.

    Thread-safe: the command path arms it while the supervisor thread checks it.
    """

    def __init__(self, *, periods: int, period_s: float):
        if periods < 1:
            raise ValueError(f"watchdog periods must be >= 1, got {periods}")
        self.timeout_s = periods * period_s
        self.last_command_s: float | None = None
        self.tripped = False
        self._lock = threading.Lock()

    def arm(self, now_s: float) -> None:
        """Record a command at time ``now_s`` (re-arms a tripped watchdog)."""
        with self._lock:
            self.last_command_s = now_s
            self.tripped = False

    def check(self, now_s: float) -> bool:
        """True exactly once when the timeout is first exceeded (then ``tripped`` stays True)."""
        with self._lock:
            if self.tripped or self.last_command_s is None:
                return False
            if now_s - self.last_command_s > self.timeout_s:
                self.tripped = True
                return True
            return False
