"""Real Kinova Gen3 through Kinova's Kortex API (``kortex_api``), camera through LeRobot's RealSense.

``kortex_api`` is not on PyPI and is imported only when this backend is built. Install (Python 3.12):

    pip install kortex_api-2.6.0.post3-py3-none-any.whl --no-deps   # wheel from Kinova's GitHub releases
    pip install "protobuf==3.20.3"

(the wheel pins an old protobuf; 3.20.x works beside it when the wheel is installed with ``--no-deps``).

Control: a TCP session (port 10000), single-level servoing, and a Cartesian servo at the adapter's rate:
every command sets a pose target and each period (``tick``) a twist proportional to the pose error
(``servo_gain``), saturated at the configured linear/angular speed, is sent in the base frame. The
gripper goes through ``SendGripperCommand`` (position mode; Kortex: 0 = open, 1 = closed). Faults are
read from the arm state each period; a fault or a failed RPC stops the arm and raises.

The arm stops by itself when the twists stop coming, whatever happens to this process:

* every twist carries ``TwistCommand.duration = config.twist_duration_ms`` (ms, as Kinova's API reference
  gives the unit); the servo re-sends it every period, so an arm that honours it stops that long after
  the last twist. Kinova documents the field as "not implemented yet", hence the next two;
* the session's ``connection_inactivity_timeout`` (``config.connection_timeout_ms``, <= 200 ms) is the
  arm's own watchdog: it stops every movement of the session when nothing at all arrives from it (the
  process was killed or froze, the cable was pulled);
* while the process lives (kortex_api's KeepAlive thread then keeps the connection active) the
  adapter's supervisor thread calls :meth:`KortexBackend.enforce_deadline`, which sends ``Stop`` once
  the last twist is ``twist_duration_ms`` old, without waiting for a caller that is stuck inside the
  adapter; and every servo RPC has a ``twist_duration_ms`` timeout, so one that hangs fails as a lost
  connection (which stops the arm) instead of holding the servo for kortex_api's default 10 s.

NOT TESTED against a real arm or the real ``kortex_api`` package in this project (neither is available
here); the twin covers the adapter and safety code paths that both backends share.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from .backend import ArmBackend, ArmConnectionError, ArmFaultError, ArmState
from .config_kinova_gen3 import KinovaGen3Config
from .safety import cartesian_servo_twist

KORTEX_INSTALL_HINT = (
    "The kinova_gen3 'kortex' backend needs Kinova's kortex_api, which is not on PyPI. Download the "
    "wheel (kortex_api-2.6.0.post3-py3-none-any.whl) from https://github.com/Kinovarobotics/kortex "
    "releases, then: `pip install <wheel> --no-deps && pip install protobuf==3.20.3` "
    "(or `uv pip install ...` in this project's venv). The twin needs none of this: --robot.backend=twin."
)


def import_kortex() -> dict[str, Any]:
    """Import the kortex_api pieces this backend uses, or raise ImportError with install instructions."""
    try:
        from kortex_api.autogen.client_stubs.BaseClientRpc import BaseClient
        from kortex_api.autogen.client_stubs.BaseCyclicClientRpc import BaseCyclicClient
        from kortex_api.autogen.messages import Base_pb2, Session_pb2
        from kortex_api.RouterClient import RouterClient, RouterClientSendOptions
        from kortex_api.SessionManager import SessionManager
        from kortex_api.TCPTransport import TCPTransport
    except ImportError as e:  # includes protobuf version clashes surfacing as ImportError
        raise ImportError(f"{KORTEX_INSTALL_HINT} (import failed: {e})") from e
    return {
        "BaseClient": BaseClient,
        "BaseCyclicClient": BaseCyclicClient,
        "Base_pb2": Base_pb2,
        "Session_pb2": Session_pb2,
        "RouterClient": RouterClient,
        "RouterClientSendOptions": RouterClientSendOptions,
        "SessionManager": SessionManager,
        "TCPTransport": TCPTransport,
    }


def euler_xyz_deg_to_matrix(theta_x: float, theta_y: float, theta_z: float) -> np.ndarray:
    """Kortex tool orientation (extrinsic X-Y-Z Euler angles, degrees) -> rotation (3, 3) = Rz Ry Rx."""
    ax, ay, az = (math.radians(v) for v in (theta_x, theta_y, theta_z))
    cx, sx, cy, sy, cz, sz = (
        math.cos(ax),
        math.sin(ax),
        math.cos(ay),
        math.sin(ay),
        math.cos(az),
        math.sin(az),
    )
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


class KortexBackend(ArmBackend):
    """Kinova Gen3 over Kortex + RealSense camera (D4xx through LeRobot's ``intelrealsense`` camera)."""

    def __init__(self, config: KinovaGen3Config):
        self.config = config
        self.k = import_kortex()
        self.transport = self.router = self.session = self.base = self.cyclic = None
        self.camera = None
        self._target: tuple[np.ndarray, np.ndarray] | None = None
        self._max_speed = config.max_ee_speed_m_s
        self._max_ang = math.radians(config.max_ee_angular_speed_deg_s)
        self._rpc_error: str | None = None
        self.clock = time.monotonic  # for the twist lifetime (tests put a fake clock here)
        self._twist_sent_at: float | None = None  # when the last twist was sent; None once stopped

    # --- session ---
    def _on_router_error(self, err) -> None:
        self._rpc_error = f"router error: {err}"

    def connect(self) -> None:
        k, c = self.k, self.config
        try:
            self.transport = k["TCPTransport"]()
            self.router = k["RouterClient"](self.transport, self._on_router_error)
            self.transport.connect(c.ip, c.port)
            info = k["Session_pb2"].CreateSessionInfo()
            info.username, info.password = c.username, c.password
            info.session_inactivity_timeout = c.session_timeout_ms
            info.connection_inactivity_timeout = c.connection_timeout_ms
            self.session = k["SessionManager"](self.router)
            self.session.CreateSession(info)
            self.base = k["BaseClient"](self.router)
            self.cyclic = k["BaseCyclicClient"](self.router)
            mode = k["Base_pb2"].ServoingModeInformation()
            mode.servoing_mode = k["Base_pb2"].SINGLE_LEVEL_SERVOING
            self.base.SetServoingMode(mode)
        except Exception as e:
            self.close()
            raise ArmConnectionError(f"could not open a Kortex session with {c.ip}:{c.port}: {e}") from e
        self._check_fault()
        self._connect_camera()

    def _connect_camera(self) -> None:
        cam = self.config.camera
        if cam.realsense is None:
            raise ArmConnectionError(
                "kinova_gen3 kortex backend: set the camera, e.g. --robot.camera.realsense.type=intelrealsense "
                "--robot.camera.realsense.serial_number_or_name=<serial> --robot.camera.realsense.use_depth=true "
                f"--robot.camera.realsense.width={cam.width} --robot.camera.realsense.height={cam.height} "
                "--robot.camera.realsense.fps=30"
            )
        from lerobot.cameras.utils import make_cameras_from_configs

        rs = cam.realsense
        if not getattr(rs, "use_depth", False):
            raise ArmConnectionError("kinova_gen3: the RealSense camera needs use_depth=true")
        if cam.use_rgb and not getattr(rs, "use_rgb", True):
            raise ArmConnectionError(
                "kinova_gen3: --robot.camera.use_rgb=true needs the RealSense colour stream "
                "(--robot.camera.realsense.use_rgb=true)"
            )
        if (rs.width, rs.height) != (cam.width, cam.height):
            raise ArmConnectionError(
                f"kinova_gen3: realsense stream {rs.width}x{rs.height} != camera.width/height "
                f"{cam.width}x{cam.height} (the intrinsics belong to one stream size)"
            )
        self.camera = make_cameras_from_configs({cam.name: rs})[cam.name]
        self.camera.connect()

    def _servo_options(self):
        """RPC options of the servo's calls: a reply later than a twist's lifetime is a lost connection."""
        options = self.k["RouterClientSendOptions"]()
        options.timeout_ms = self.config.twist_duration_ms
        return options

    def _rpc(self, what: str, fn, *args, servo: bool = True):
        try:
            if servo:
                return fn(*args, options=self._servo_options())
            return fn(*args)
        except Exception as e:
            raise ArmConnectionError(f"Kortex {what} failed: {e}") from e

    def _check_fault(self) -> None:
        if self._rpc_error is not None:
            raise ArmConnectionError(self._rpc_error)
        state = self._rpc("GetArmState", self.base.GetArmState)
        if state.active_state == self.k["Base_pb2"].ARMSTATE_IN_FAULT:
            raise ArmFaultError("arm state ARMSTATE_IN_FAULT (details in the Kortex web app, Notifications)")

    # --- state and camera ---
    def read_state(self) -> ArmState:
        fb = self._rpc("RefreshFeedback", self.cyclic.RefreshFeedback)
        b = fb.base
        if b.fault_bank_a or b.fault_bank_b:
            raise ArmFaultError(f"fault bank a=0x{b.fault_bank_a:x} b=0x{b.fault_bank_b:x}")
        joints = np.radians([a.position for a in fb.actuators][:7])
        joints = (joints + math.pi) % (2 * math.pi) - math.pi  # Kortex reports [0, 360) degrees
        rot = euler_xyz_deg_to_matrix(b.tool_pose_theta_x, b.tool_pose_theta_y, b.tool_pose_theta_z)
        motors = fb.interconnect.gripper_feedback.motor
        closed = motors[0].position / 100.0 if len(motors) else 0.0
        return ArmState(
            joints=joints,
            position=np.array([b.tool_pose_x, b.tool_pose_y, b.tool_pose_z]),
            rotation=rot,
            gripper=float(1.0 - closed),
        )

    def read_camera(self, *, rgb: bool = True) -> tuple[np.ndarray | None, np.ndarray]:
        image = self.camera.async_read() if rgb else None
        depth = self.camera.async_read_depth()
        if depth.ndim == 2:
            depth = depth[..., None]
        return image, depth.astype(np.uint16)

    # --- motion ---
    def command_pose(
        self,
        *,
        position: np.ndarray,
        rotation: np.ndarray,
        gripper: float,
        max_speed: float,
        max_angular_speed: float,
    ) -> None:
        self._target = (np.asarray(position, dtype=np.float64), np.asarray(rotation, dtype=np.float64))
        self._max_speed, self._max_ang = max_speed, max_angular_speed
        bp = self.k["Base_pb2"]
        cmd = bp.GripperCommand()
        cmd.mode = bp.GRIPPER_POSITION
        finger = cmd.gripper.finger.add()
        finger.finger_identifier = 1
        finger.value = float(np.clip(1.0 - gripper, 0.0, 1.0))
        self._rpc("SendGripperCommand", self.base.SendGripperCommand, cmd)
        self.tick()

    def tick(self) -> None:
        """One servo period: a twist towards the target that expires after ``twist_duration_ms`` (or
        nothing when stopped)."""
        target = self._target  # halt() may clear it from another thread meanwhile
        if target is None or self.base is None:
            return
        self._check_fault()
        st = self.read_state()
        v, w = cartesian_servo_twist(
            position=st.position,
            rotation=st.rotation,
            target_position=target[0],
            target_rotation=target[1],
            gain=self.config.servo_gain,
            max_speed=self._max_speed,
            max_angular_speed=self._max_ang,
        )
        bp = self.k["Base_pb2"]
        cmd = bp.TwistCommand()
        cmd.reference_frame = bp.CARTESIAN_REFERENCE_FRAME_BASE
        cmd.duration = int(self.config.twist_duration_ms)  # ms; 0 would mean "until the next command"
        t = cmd.twist
        t.linear_x, t.linear_y, t.linear_z = (float(x) for x in v)
        t.angular_x, t.angular_y, t.angular_z = (float(math.degrees(x)) for x in w)  # Kortex: deg/s
        if self._target is not target:  # halted while the state was read: send nothing
            return
        sent_at = self.clock()
        try:
            self._rpc("SendTwistCommand", self.base.SendTwistCommand, cmd)
        finally:
            # Also after a halt() that ran during the call: this twist may have reached the arm after the
            # Stop, so enforce_deadline() stops it again once it is twist_duration_ms old.
            self._twist_sent_at = sent_at

    def enforce_deadline(self) -> str | None:
        """Send ``Stop`` when the last twist is ``twist_duration_ms`` old (the twist lifetime on the client
        side, for an arm that ignores ``TwistCommand.duration``). Safe from another thread."""
        sent_at = self._twist_sent_at
        if sent_at is None:
            return None
        age = self.clock() - sent_at
        if age < self.config.twist_duration_ms / 1000.0:
            return None
        self.halt()
        limit = self.config.twist_duration_ms
        return f"no twist for {age * 1000:.0f} ms (twist_duration_ms={limit}): arm stopped"

    def move_joints(self, joints: np.ndarray, *, timeout_s: float = 30.0) -> None:
        bp = self.k["Base_pb2"]
        action = bp.Action()
        action.name = "kinova_gen3_home"
        for i, q in enumerate(np.degrees(np.asarray(joints))):
            ja = action.reach_joint_angles.joint_angles.joint_angles.add()
            ja.joint_identifier = i
            ja.value = float(q % 360.0)
        self._target = None
        self._twist_sent_at = None  # the action replaces the twist
        self._rpc("ExecuteAction", self.base.ExecuteAction, action, servo=False)
        # ExecuteAction returns at once: wait until the joints are there (or fail loudly).
        goal = (np.asarray(joints) + math.pi) % (2 * math.pi) - math.pi
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            err = (self.read_state().joints - goal + math.pi) % (2 * math.pi) - math.pi
            if np.max(np.abs(err)) < math.radians(0.5):
                return
            time.sleep(0.1)
        self.stop()
        raise ArmFaultError(
            f"move to joints {np.degrees(goal).round(1).tolist()} deg not done in {timeout_s} s"
        )

    def stop(self) -> None:
        self.halt()

    def halt(self) -> None:
        """Clear the target and send ``Stop``; from any thread (kortex_api's own SessionManager thread sends
        its KeepAlive through the same router while other threads call RPCs)."""
        self._target = None
        self._twist_sent_at = None
        base = self.base
        try:
            if base is not None:
                base.Stop(options=self._servo_options())
        except Exception:  # best effort: a lost session is stopped by the arm's own timeout
            pass

    def clear_fault(self) -> None:
        self._rpc("ClearFaults", self.base.ClearFaults, servo=False)
        self._rpc_error = None

    def close(self) -> None:
        self.stop()
        for fn in (
            lambda: self.camera.disconnect() if self.camera is not None else None,
            lambda: self.session.CloseSession() if self.session is not None else None,
            lambda: self.transport.disconnect() if self.transport is not None else None,
        ):
            try:
                fn()
            except Exception:
                pass
        self.camera = self.session = self.base = self.cyclic = self.router = self.transport = None
