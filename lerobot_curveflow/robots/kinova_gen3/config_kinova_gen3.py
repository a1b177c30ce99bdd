"""Configuration of the Kinova Gen3 robot (registered with LeRobot as ``kinova_gen3``).

Cheap to import (no MuJoCo, no Kortex): the policy distribution imports it at package import so that
``lerobot-rollout --robot.type=kinova_gen3`` resolves with no extra flag.

Frames and units: positions in metres in the robot BASE frame (x forward, z up, origin at the base
mounting plate = table surface in the twin), joint angles in radians, the gripper as an opening fraction
in [0, 1] (1 = fully open, 85 mm on a 2F-85). The camera extrinsic ``camera_to_base`` is the 4x4
row-major transform of the OpenCV optical frame (x right, y down, z forward) into the base frame, and the
intrinsics are OpenCV pinhole values in pixels (pixel (0, 0) centred at (0, 0)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from lerobot.cameras import CameraConfig
from lerobot.robots.config import RobotConfig

BACKENDS = ("twin", "kortex")
TWIN_TRACKING = ("twist", "exact")
# The real arm stops by itself within this many milliseconds of the last command it received, whatever
# happens to the sending process (twist lifetime, Kortex connection inactivity timeout: see the config).
MAX_UNATTENDED_MOTION_MS = 200
# kortex_api's SessionManager thread sends a KeepAlive after 150 ms without a request (SessionManager.py,
# m_keepAliveInterval_ms): a shorter connection inactivity timeout would stop an idle session.
KORTEX_KEEPALIVE_MS = 150
# Kortex "Home" pose of the 7-DoF arm (degrees), as in Kinova's user guide.
KORTEX_HOME_DEG = (0.0, 15.0, 180.0, 230.0, 0.0, 55.0, 90.0)


def look_at_camera_to_base(
    *, position: tuple[float, float, float], target: tuple[float, float, float]
) -> np.ndarray:
    """4x4 camera-to-base transform of an OpenCV optical frame at ``position`` looking at ``target``.

    The image "up" is the base +z projected on the image plane (so the horizon is level).
    """
    p = np.asarray(position, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - p
    z /= np.linalg.norm(z)
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("camera looks straight up or down: choose a target that is not below it")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    tf = np.eye(4)
    tf[:3, :3] = np.stack([x, y, z], axis=1)
    tf[:3, 3] = p
    return tf


@dataclass(kw_only=True)
class KinovaGen3CameraConfig:
    """The eye-to-hand depth camera: stream size, pinhole intrinsics and camera-to-base extrinsic.

    ``fx, fy, cx, cy`` and ``camera_to_base`` left unset are filled for the twin from
    ``twin_fovy_deg`` / ``twin_position`` / ``twin_target`` (the twin renders exactly that camera); the
    kortex backend requires them (from the RealSense factory intrinsics and your hand-eye calibration).
    ``realsense`` configures LeRobot's ``intelrealsense`` camera for the real robot (``use_depth`` on).
    ``use_rgb``: also read (and, in the twin, render) the colour image, as the observation ``name``; off by
    default because the policy reads only depth and a twin RGB render costs about twice the depth one.
    """

    name: str = "front"
    width: int = 160
    height: int = 120
    fps: int = 30
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    # Metres per unit of the uint16 depth map (RealSense D4xx default 1 mm).
    depth_scale: float = 0.001
    # Depths beyond this (metres) are reported as 0 = invalid, as the RealSense does.
    max_depth_m: float = 3.0
    camera_to_base: list[float] | None = None
    twin_fovy_deg: float = 58.0
    twin_position: list[float] = field(default_factory=lambda: [1.25, 0.0, 0.85])
    twin_target: list[float] = field(default_factory=lambda: [0.5, 0.0, 0.0])
    realsense: CameraConfig | None = None
    use_rgb: bool = False

    def fill_twin_defaults(self) -> None:
        """Set unset intrinsics/extrinsic to the values the twin renders with."""
        f = 0.5 * self.height / math.tan(math.radians(self.twin_fovy_deg) / 2.0)
        self.fx = f if self.fx is None else self.fx
        self.fy = f if self.fy is None else self.fy
        # MuJoCo pixel centres sit at +0.5 from the image corner: OpenCV cx = W/2 - 0.5.
        self.cx = self.width / 2.0 - 0.5 if self.cx is None else self.cx
        self.cy = self.height / 2.0 - 0.5 if self.cy is None else self.cy
        if self.camera_to_base is None:
            tf = look_at_camera_to_base(position=tuple(self.twin_position), target=tuple(self.twin_target))
            self.camera_to_base = [float(v) for v in tf.reshape(-1)]

    def check_complete(self) -> None:
        """Raise if an intrinsic or the extrinsic is missing or malformed."""
        missing = [k for k in ("fx", "fy", "cx", "cy", "camera_to_base") if getattr(self, k) is None]
        if missing:
            raise ValueError(
                f"kinova_gen3 camera '{self.name}': {missing} not set. The real robot needs the camera "
                "intrinsics (RealSense factory values for the chosen stream) and the calibrated "
                "camera-to-base extrinsic (--robot.camera.camera_to_base='[16 row-major values]')."
            )
        tf = self.camera_to_base_matrix()
        rot = tf[:3, :3]
        if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-4) or np.linalg.det(rot) < 0:
            raise ValueError(f"camera_to_base rotation is not a proper rotation: {rot.tolist()}")
        if not np.allclose(tf[3], [0.0, 0.0, 0.0, 1.0]):
            raise ValueError(f"camera_to_base last row must be [0, 0, 0, 1], got {tf[3].tolist()}")

    def camera_to_base_matrix(self) -> np.ndarray:
        """The extrinsic as a (4, 4) float64 array."""
        if self.camera_to_base is None:
            raise ValueError(f"camera '{self.name}' has no camera_to_base extrinsic")
        vals = np.asarray(self.camera_to_base, dtype=np.float64)
        if vals.shape != (16,):
            raise ValueError(f"camera_to_base must hold 16 values (4x4 row-major), got {vals.shape[0]}")
        return vals.reshape(4, 4)

    def depth_to_points_spec(self, *, min_depth: float = 0.05) -> dict:
        """This camera as a camera spec of the ``curveflow_depth_to_points`` processor step.

        Keys: key (``observation.images.<name>_depth``), height, width, fx, fy, cx, cy, extrinsic (4x4
        camera-to-base, OpenCV optical frame), depth_scale, min_depth, max_depth.
        """
        self.check_complete()
        return {
            "key": f"observation.images.{self.name}_depth",
            "height": self.height,
            "width": self.width,
            "fx": float(self.fx),
            "fy": float(self.fy),
            "cx": float(self.cx),
            "cy": float(self.cy),
            "extrinsic": self.camera_to_base_matrix().tolist(),
            "depth_scale": float(self.depth_scale),
            "min_depth": float(min_depth),
            "max_depth": float(self.max_depth_m),
        }

    def intrinsics_matrix(self) -> np.ndarray:
        """OpenCV camera matrix K (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@RobotConfig.register_subclass("kinova_gen3")
@dataclass(kw_only=True)
class KinovaGen3Config(RobotConfig):
    """Kinova Gen3 7-DoF + Robotiq 2F-85 + eye-to-hand depth camera, real (Kortex) or MuJoCo twin."""

    backend: str = "twin"
    # Control rate of the arm server: one end-effector target per period (the paper's 20 Hz).
    fps: int = 20

    # --- real arm (Kortex API over TCP); factory defaults of the Gen3 ---
    ip: str = "192.168.1.10"
    port: int = 10000
    username: str = "admin"
    password: str = "admin"
    session_timeout_ms: int = 60000
    # Kortex ``connection_inactivity_timeout``: "inactivity period (ms) allowed before the robot stops any
    # movements initiated from this session". This is the arm's own stop when the process dies, freezes or
    # loses the network (kortex_api keeps a live process's session active with a KeepAlive every 150 ms).
    # In (KORTEX_KEEPALIVE_MS, MAX_UNATTENDED_MOTION_MS] = (150, 200].
    connection_timeout_ms: int = 200
    # Lifetime of every twist (Kortex ``TwistCommand.duration``, ms): the servo re-sends the twist every
    # period; once it is this old without a new one the arm must be stopped. Kinova's API reference
    # documents the field as "not implemented yet", so the supervisor thread also sends Stop when the last
    # twist is this old, and the servo's RPCs time out after this long (a servo RPC that hangs fails as a
    # lost connection, which stops the arm). In (period, MAX_UNATTENDED_MOTION_MS] = (50, 200] ms at 20 Hz.
    twist_duration_ms: int = 150
    # Proportional gain (1/s) of the Cartesian servo that turns pose targets into twist commands.
    servo_gain: float = 4.0

    # --- safety ---
    # Box for the tool centre point (between the fingertips). The 2F-85 pads reach ~2.2 cm below it,
    # hence the 3 cm floor above the table (base z = 0 at the mounting surface).
    workspace_min: list[float] = field(default_factory=lambda: [0.20, -0.45, 0.03])
    workspace_max: list[float] = field(default_factory=lambda: [0.80, 0.45, 0.55])
    # Largest angle between the tool approach axis and straight down.
    max_tilt_deg: float = 60.0
    # Per command, relative to the measured pose.
    max_position_step_m: float = 0.05
    max_rotation_step_deg: float = 20.0
    # While executing.
    max_ee_speed_m_s: float = 0.25
    max_ee_angular_speed_deg_s: float = 90.0
    gripper_min: float = 0.0
    gripper_max: float = 1.0
    # Openings the gripper command is rounded to (the nearest) before it is sent: the values the
    # demonstrations commanded, e.g. [0.0, 0.5, 1.0] for battery_slot's expert (other tasks' experts open
    # to other values); None: sent as given (after the range clamp). A policy's gripper output a little off
    # the demonstrations' values (0.98 for 1.0) comes back as a measured opening no demonstration showed,
    # and the next chunk can close further (seen in the twin on battery_slot: fingers shut before the
    # descent); rounding keeps the fingers at the openings the demonstrations showed.
    gripper_levels: list[float] | None = None
    # No command for this many periods -> the arm stops. Counted from the end of the last send_action, so
    # the whole control step counts (camera read, preprocessing, policy, send).
    watchdog_periods: int = 5
    # How many safety events the robot keeps in ``safety_events`` (the oldest go first);
    # ``safety_event_count`` counts all of them.
    safety_event_log_size: int = 1000
    home_joints_deg: list[float] = field(default_factory=lambda: list(KORTEX_HOME_DEG))
    # Move to home_joints_deg on connect (real arm: a Kortex joint-angle action, waited for; the twin
    # starts at its own ready pose and would be teleported). Kortex "Home" points the tool forward,
    # outside the default max_tilt_deg: the first commands then turn it down one rotation step at a time.
    home_on_connect: bool = False
    # Write the camera and layouts on connect() (``KinovaGen3.camera_file``), for datasets recorded with
    # lerobot-record. The twin's env, trial runner and collector turn it off.
    write_camera_file: bool = True

    # --- twin ---
    # True: the simulation follows the wall clock (lerobot-rollout); False: one period per send_action.
    twin_realtime: bool = True
    twin_seed: int = 0
    twin_timestep: float = 0.002
    # How the twin's tool follows a pose target: "twist" (each period it moves by the twist the Kortex
    # backend would send, servo_gain * the error from the measured pose, saturated at the speed limits:
    # the Kortex servo's lag, ~v / servo_gain behind a moving target) or "exact" (straight to the target at
    # the speed limits, no lag).
    twin_tracking: str = "twist"
    # The twin's scene, layouts and success test: one of ``tasks.TASK_NAMES`` (sort, sort_shapes,
    # ring_peg, battery_slot, tool_container), and its objects: "train" or "unseen" (held-out shapes/sizes).
    task: str = "sort"
    task_split: str = "train"

    camera: KinovaGen3CameraConfig = field(default_factory=KinovaGen3CameraConfig)
    # A failed camera read once the camera has delivered a frame: "blank" (rollout: a frame without a view,
    # which the policy holds on and stops after --policy.max_empty_frames) or "error" (collection).
    # A camera that never delivered a frame since connect() is always an error.
    camera_failure: str = "blank"

    def __post_init__(self):
        super().__post_init__()
        if self.twin_tracking not in TWIN_TRACKING:
            raise ValueError(f"twin_tracking={self.twin_tracking!r}: expected one of {TWIN_TRACKING}")
        if self.backend not in BACKENDS:
            raise ValueError(f"kinova_gen3 backend must be one of {BACKENDS}, got '{self.backend}'")
        if self.fps <= 0:
            raise ValueError(f"fps must be positive, got {self.fps}")
        if self.camera_failure not in ("blank", "error"):
            raise ValueError(f"camera_failure must be 'blank' or 'error', got '{self.camera_failure}'")
        period_ms = 1000.0 / self.fps
        if not period_ms < self.twist_duration_ms <= MAX_UNATTENDED_MOTION_MS:
            raise ValueError(
                f"twist_duration_ms must be longer than the servo period ({period_ms:.1f} ms at "
                f"fps={self.fps}) and at most {MAX_UNATTENDED_MOTION_MS} ms (the arm must stop within "
                f"{MAX_UNATTENDED_MOTION_MS} ms of the last twist), got {self.twist_duration_ms}"
            )
        if not KORTEX_KEEPALIVE_MS < self.connection_timeout_ms <= MAX_UNATTENDED_MOTION_MS:
            raise ValueError(
                f"connection_timeout_ms must be in ({KORTEX_KEEPALIVE_MS}, {MAX_UNATTENDED_MOTION_MS}] ms: "
                f"above kortex_api's {KORTEX_KEEPALIVE_MS} ms KeepAlive (or an idle session times out) and "
                f"at most {MAX_UNATTENDED_MOTION_MS} ms (the arm's own stop when the process dies), got "
                f"{self.connection_timeout_ms}"
            )
        from .tasks import SPLITS, TASK_NAMES

        if self.task not in TASK_NAMES:
            raise ValueError(f"kinova_gen3 task must be one of {list(TASK_NAMES)}, got '{self.task}'")
        if self.task_split not in SPLITS:
            raise ValueError(f"kinova_gen3 task_split must be one of {list(SPLITS)}, got '{self.task_split}'")
        if self.safety_event_log_size < 1:
            raise ValueError(f"safety_event_log_size must be >= 1, got {self.safety_event_log_size}")
        if len(self.home_joints_deg) != 7:
            raise ValueError(f"home_joints_deg needs 7 values, got {len(self.home_joints_deg)}")
        if self.backend == "twin":
            self.camera.fill_twin_defaults()
        self.camera.check_complete()
        self.safety_limits()  # validates the box, steps and gripper range
        if self.gripper_levels is not None:
            levels = [float(v) for v in self.gripper_levels]
            if not levels or not all(math.isfinite(v) for v in levels):
                raise ValueError(f"gripper_levels must be finite openings, got {self.gripper_levels}")
            if not all(self.gripper_min <= v <= self.gripper_max for v in levels):
                raise ValueError(
                    f"gripper_levels {levels} must lie in [gripper_min, gripper_max] = "
                    f"[{self.gripper_min}, {self.gripper_max}]"
                )
            self.gripper_levels = sorted(set(levels))

    @property
    def period_s(self) -> float:
        return 1.0 / self.fps

    def safety_limits(self):
        """The :class:`~.safety.SafetyLimits` these settings define."""
        from .safety import SafetyLimits

        return SafetyLimits(
            workspace_min=np.asarray(self.workspace_min),
            workspace_max=np.asarray(self.workspace_max),
            max_tilt=math.radians(self.max_tilt_deg),
            max_position_step=self.max_position_step_m,
            max_rotation_step=math.radians(self.max_rotation_step_deg),
            gripper_min=self.gripper_min,
            gripper_max=self.gripper_max,
        )
