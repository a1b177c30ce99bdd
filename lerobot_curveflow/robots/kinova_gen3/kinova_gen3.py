"""Kinova Gen3 7-DoF + 2F-85 + eye-to-hand depth camera as a LeRobot ``Robot`` (real arm or MuJoCo twin).

Observation (all scalars ``*.pos`` so that ``lerobot-rollout`` keeps them, plus the camera):
``ee.x.pos, ee.y.pos, ee.z.pos`` (tool centre point, m, base frame), ``ee.r6_0.pos .. ee.r6_5.pos``
(6-D rotation = first two columns of the tool rotation matrix), ``gripper.pos`` (opening fraction, 1 =
open), ``joint_1.pos .. joint_7.pos`` (rad), ``<camera>`` RGB uint8 (H, W, 3) and ``<camera>_depth``
uint16 (H, W, 1) in ``camera.depth_scale`` units. ``observation.state`` therefore is, in this order:
[ee xyz (3), ee rotation6d (6), gripper (1), joints (7)] = 17 values.
Action: the absolute tool pose target and gripper, ``ee.x.pos .. ee.r6_5.pos, gripper.pos`` (10 values,
the policy's ``action_layout = ["position:3", "rotation6d:6", "scalar:1"]``).

Every action goes through the safety layer (safety.py); ``send_action`` returns what was actually sent.

Stopping: one supervisor thread per connection re-sends the servo command every period and checks two
deadlines every few milliseconds, without taking the adapter's lock (so a call stuck inside the adapter,
e.g. a camera read or an RPC, cannot hold them up):

* the watchdog: no ``send_action`` completed for ``watchdog_periods`` periods, measured from the end of
  the last one, so it covers the whole control step (camera read, preprocessing, policy, send);
* the backend's own deadline (Kortex: the last twist is ``twist_duration_ms`` old).

Either stops the arm (``ArmBackend.halt``) and is logged in ``safety_events``. The real arm also stops by
itself when this process dies or freezes (kortex_backend.py: twist duration, connection timeout).
"""

from __future__ import annotations

import json
import logging
import math
import os
import tempfile
import threading
import time
from collections import deque
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from lerobot.robots.robot import Robot

from .backend import ArmBackend, ArmConnectionError, ArmFaultError, KinovaGen3Error, SimulatedArmBackend
from .config_kinova_gen3 import KinovaGen3Config
from .safety import UnsafeActionError, Watchdog, make_safe, rotation_from_6d, rotation_to_6d
from .schema import (
    ACTION_KEYS,
    ACTION_LAYOUT,
    EE_POSITION_KEYS,
    EE_ROTATION_KEYS,
    GRIPPER_KEY,
    JOINT_KEYS,
    STATE_KEYS,
    STATE_LAYOUT,
)

logger = logging.getLogger(__name__)

# Name of the supervisor thread (one per connected robot, suffixed with the robot's id in hex).
SUPERVISOR_THREAD_NAME = "kinova_gen3_supervisor"
# How often the supervisor checks the deadlines (watchdog, twist lifetime), in seconds.
DEADLINE_CHECK_S = 0.01


class SafetyEventLog(deque):
    """The newest safety events: a bounded ``collections.deque`` (``maxlen``) whose ``total`` counts every
    event appended, including those pushed out. Appends, iteration and ``in`` hold a lock (iteration walks
    a copy), so a caller may read the log while the supervisor thread appends to it."""

    def __init__(self, *, maxlen: int):
        super().__init__(maxlen=maxlen)
        self.total = 0
        self._lock = threading.Lock()

    def append(self, msg: str) -> None:
        with self._lock:
            super().append(msg)
            self.total += 1

    def snapshot(self) -> list[str]:
        with self._lock:
            return list(super().__iter__())

    def __iter__(self):
        return iter(self.snapshot())

    def __contains__(self, msg: object) -> bool:
        return msg in self.snapshot()


def round_gripper(value: float, levels: list[float] | None) -> float:
    """``value`` rounded to the nearest of ``levels``; unchanged when None. A tie goes to the lower (more
    closed) level: a command half-way between two openings keeps a grasp rather than loosening it."""
    if levels is None:
        return value
    return float(min(levels, key=lambda level: (abs(level - value), level)))


def make_backend(config: KinovaGen3Config) -> ArmBackend:
    """The backend named by ``config.backend`` (imports MuJoCo or kortex_api only here)."""
    if config.backend == "twin":
        from .twin import KinovaTwin

        return KinovaTwin(config)
    from .kortex_backend import KortexBackend

    return KortexBackend(config)


class KinovaGen3(Robot):
    """LeRobot robot for the Kinova Gen3 (see module docstring for features and units)."""

    config_class = KinovaGen3Config
    name = "kinova_gen3"

    def __init__(self, config: KinovaGen3Config):
        super().__init__(config)
        self.config = config
        self.limits = config.safety_limits()
        self.backend: ArmBackend | None = None
        self._connected = False
        self._lock = threading.RLock()
        self._error: KinovaGen3Error | None = None
        self._clock = time.monotonic
        self.watchdog = Watchdog(periods=config.watchdog_periods, period_s=config.period_s)
        self.last_clamps: dict[str, str] = {}
        # The last ``config.safety_event_log_size`` events; ``safety_event_count`` counts every one.
        self.safety_events = SafetyEventLog(maxlen=config.safety_event_log_size)
        self.commands_sent = 0
        self.commands_clamped = 0
        self.camera_failures = 0
        self._camera_ok = True
        self._camera_frames = 0  # frames read since connect()
        self._supervisor: threading.Thread | None = None
        self._stop_supervisor = threading.Event()  # a new one per connection: set once, never cleared
        self.supervisor_name = f"{SUPERVISOR_THREAD_NAME}-{id(self):x}"

    # --- features ---
    @cached_property
    def observation_features(self) -> dict[str, type | tuple]:
        cam = self.config.camera
        feats: dict[str, type | tuple] = dict.fromkeys(STATE_KEYS, float)
        if cam.use_rgb:
            feats[cam.name] = (cam.height, cam.width, 3)
        feats[f"{cam.name}_depth"] = (cam.height, cam.width, 1)
        return feats

    @cached_property
    def action_features(self) -> dict[str, type]:
        return dict.fromkeys(ACTION_KEYS, float)

    @property
    def cameras(self) -> dict[str, Any]:
        return {self.config.camera.name: self.config.camera}

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        """Nothing to calibrate: Kinova actuators have absolute encoders (hand-eye calibration is config)."""

    def configure(self) -> None:
        """Backend-specific one-time setup happens in ``connect`` (servoing mode, gripper, camera)."""

    # --- connection ---
    def connect(self, calibrate: bool = True) -> None:
        """Open the session, stop the arm and start this connection's supervisor thread.

        Also the way back after a lost connection (``disconnect()`` first is optional): the supervisor of
        the previous connection is stopped and joined before the new one starts, so there is never more
        than one.
        """
        if self._connected:
            raise KinovaGen3Error(f"{self} is already connected")
        if not self._end_supervisor():
            raise KinovaGen3Error(
                f"{self}: the supervisor thread of the previous connection did not stop within 2 s (a call "
                "into the arm is blocked); not connecting a second one"
            )
        with self._lock:
            if self.backend is None:
                self.backend = make_backend(self.config)
            self.backend.connect()
            self._camera_frames = 0
            self._connected = True
            self._error = None
            if self.config.home_on_connect:
                self.backend.move_joints(np.radians(self.config.home_joints_deg))
            self.backend.stop()
            self.watchdog = Watchdog(periods=self.config.watchdog_periods, period_s=self.config.period_s)
            if (twin := self._synchronous_twin()) is not None:
                self._clock = lambda: twin.sim_time  # the synchronous twin's clock is simulated time
        if self.config.write_camera_file:
            self.write_camera_file()
        self._start_supervisor()
        logger.info("%s connected (backend=%s)", self, self.config.backend)

    def disconnect(self) -> None:
        """Stop the arm, then close the session. Safe to call after a fault or a lost connection."""
        if not self._end_supervisor():
            logger.warning("%s: the supervisor thread did not stop within 2 s", self)
        with self._lock:
            if self.backend is not None:
                self.backend.stop()
                self.backend.close()
            self._connected = False
        logger.info(
            "%s disconnected (arm stopped): %d commands sent, %d clamped, %d safety events (last %d kept in "
            "safety_events), %d failed camera reads",
            self,
            self.commands_sent,
            self.commands_clamped,
            self.safety_event_count,
            len(self.safety_events),
            self.camera_failures,
        )

    # --- supervision ---
    def _start_supervisor(self) -> None:
        stop = threading.Event()
        thread = threading.Thread(
            target=self._supervise, args=(stop,), name=self.supervisor_name, daemon=True
        )
        self._stop_supervisor, self._supervisor = stop, thread
        thread.start()

    def _end_supervisor(self, timeout_s: float = 2.0) -> bool:
        """Tell the supervisor thread to end and join it; True when none of this robot's is left running."""
        self._stop_supervisor.set()
        thread = self._supervisor
        if thread is None or thread is threading.current_thread():
            return thread is None
        thread.join(timeout=timeout_s)
        if thread.is_alive():
            return False
        self._supervisor = None
        return True

    def _supervise(self, stop: threading.Event) -> None:
        period = self.config.period_s
        next_tick = time.monotonic() + period
        while not stop.wait(min(period, DEADLINE_CHECK_S)):
            try:
                self._enforce_deadlines()
                # The servo tick needs the lock; while another call holds it, try again at the next check.
                if time.monotonic() >= next_tick and self._tick(blocking=False):
                    next_tick = max(next_tick + period, time.monotonic())
            except Exception as e:  # the next get_observation/send_action raises it
                logger.error("kinova_gen3 supervisor: %s", e)

    def poll(self) -> None:
        """Check the deadlines, then advance the real-time twin / re-send the servo command.

        The supervisor thread does this (deadlines every few ms, the tick every period);
        ``advance_twin`` calls it once per simulated period.
        """
        self._enforce_deadlines()
        self._tick(blocking=True)

    def _tick(self, *, blocking: bool) -> bool:
        """One backend tick under the lock; False when ``blocking=False`` and the lock was taken."""
        if not self._lock.acquire(blocking=blocking):
            return False
        try:
            if self._connected and self.backend is not None and self._error is None:
                try:
                    self.backend.tick()
                except KinovaGen3Error as e:
                    self._fail(e)
        finally:
            self._lock.release()
        return True

    def _enforce_deadlines(self) -> None:
        """Stop the arm when no command completed within the watchdog time or the backend's own deadline
        passed. Takes no lock: a caller stuck inside the adapter (camera, RPC) cannot hold it up."""
        backend = self.backend
        if backend is None or not self._connected:
            return
        if self.watchdog.check(self._clock()):
            backend.halt()
            msg = (
                f"watchdog: no command for {self.config.watchdog_periods} periods "
                f"({self.watchdog.timeout_s:.3f} s): arm stopped"
            )
            self._record_event(msg)
            logger.warning(msg)
        if (what := backend.enforce_deadline()) is not None:
            msg = f"kinova_gen3: {what}"
            self._record_event(msg)
            logger.warning(msg)

    @property
    def safety_event_count(self) -> int:
        """Safety events since this robot was built, also those no longer kept in ``safety_events``."""
        return self.safety_events.total

    def _record_event(self, msg: str) -> None:
        self.safety_events.append(msg)

    def _fail(self, err: KinovaGen3Error) -> KinovaGen3Error:
        """Stop the arm and keep a clear error for every later call."""
        if self.backend is not None:
            self.backend.stop()
        if isinstance(err, ArmConnectionError):
            self._connected = False
            wrapped: KinovaGen3Error = ArmConnectionError(
                f"kinova_gen3: connection to the arm lost ({err}). The arm was told to stop (a real Gen3 "
                "also stops by itself: connection_timeout_ms). Check the network/E-stop, then connect() "
                "again (disconnect() first is optional)."
            )
        else:
            wrapped = ArmFaultError(
                f"kinova_gen3: arm fault ({err}). The arm is stopped. Fix the cause, then call "
                "clear_fault() (or clear it in the Kortex web app) before sending actions again."
            )
        self._error = wrapped
        self._record_event(str(wrapped))
        logger.error(str(wrapped))
        return wrapped

    def _ensure_ok(self) -> ArmBackend:
        if self._error is not None:
            raise self._error
        if not self._connected or self.backend is None:
            raise KinovaGen3Error(f"{self} is not connected: call connect() first")
        return self.backend

    def clear_fault(self) -> None:
        """Clear an arm fault (not a lost connection: reconnect for that)."""
        with self._lock:
            if isinstance(self._error, ArmConnectionError) or self.backend is None:
                raise KinovaGen3Error("kinova_gen3: cannot clear a fault without a connection: reconnect")
            self.backend.clear_fault()
            self.backend.stop()
            self._error = None

    # --- I/O ---
    def get_observation(self) -> dict[str, Any]:
        with self._lock:
            backend = self._ensure_ok()
            try:
                self._enforce_deadlines()  # a late step must not let this tick move the arm first
                backend.tick()
                state = backend.read_state()
                rgb, depth = self._read_camera(backend)
            except KinovaGen3Error as e:
                raise self._fail(e) from e
        obs: dict[str, Any] = {}
        for k, v in zip(EE_POSITION_KEYS, state.position):
            obs[k] = float(v)
        for k, v in zip(EE_ROTATION_KEYS, rotation_to_6d(state.rotation)):
            obs[k] = float(v)
        obs[GRIPPER_KEY] = float(state.gripper)
        for k, v in zip(JOINT_KEYS, state.joints):
            obs[k] = float(v)
        cam = self.config.camera
        if cam.use_rgb:
            obs[cam.name] = rgb
        obs[f"{cam.name}_depth"] = depth
        return obs

    def _read_camera(self, backend: ArmBackend) -> tuple[np.ndarray | None, np.ndarray]:
        """RGB (None unless ``camera.use_rgb``) and depth; with ``camera_failure="blank"`` a failed read (timeout, dropped frame) after the
        camera has delivered a frame gives a blank frame instead.

        A blank frame has no valid depth, so the policy's preprocessor marks it and the policy holds (and
        stops after ``--policy.max_empty_frames`` in a row). Arm errors, a camera that never delivered a
        frame since connect() (misconfigured, no renderer) and ``camera_failure="error"`` stay fatal.
        """
        try:
            rgb, depth = backend.read_camera(rgb=self.config.camera.use_rgb)
        except KinovaGen3Error:
            raise
        except Exception as e:  # the camera, not the arm
            if self.config.camera_failure == "error" or not self._camera_frames:
                raise
            cam = self.config.camera
            self.camera_failures += 1
            if self._camera_ok:  # once per streak
                logger.warning("kinova_gen3: camera read failed (%s: %s): blank frame", type(e).__name__, e)
            self._camera_ok = False
            return (
                np.zeros((cam.height, cam.width, 3), dtype=np.uint8) if cam.use_rgb else None,
                np.zeros((cam.height, cam.width, 1), dtype=np.uint16),
            )
        if not self._camera_ok:
            logger.info("kinova_gen3: camera back after a failed read")
        self._camera_ok = True
        self._camera_frames += 1
        return rgb, depth

    def _parse_action(self, action: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, float]:
        missing = [k for k in ACTION_KEYS if k not in action]
        if missing:
            raise UnsafeActionError(
                f"kinova_gen3: action is missing key(s) {missing}; expected {list(ACTION_KEYS)}"
            )
        unknown = [k for k in action if k not in ACTION_KEYS and k not in self.observation_features]
        if unknown:
            raise UnsafeActionError(
                f"kinova_gen3: unknown action key(s) {unknown}; expected {list(ACTION_KEYS)}"
            )
        values = {}
        bad = []
        for k in ACTION_KEYS:
            try:
                v = float(np.asarray(action[k], dtype=np.float64).reshape(()))
            except (TypeError, ValueError) as e:
                raise UnsafeActionError(f"kinova_gen3: action['{k}'] is not a scalar number ({e})") from e
            if not math.isfinite(v):
                bad.append(f"{k}={v}")
            values[k] = v
        if bad:
            raise UnsafeActionError(f"kinova_gen3: non-finite action value(s) {bad}: rejected, arm holds")
        pos = np.array([values[k] for k in EE_POSITION_KEYS])
        try:
            rot = rotation_from_6d(np.array([values[k] for k in EE_ROTATION_KEYS]))
        except UnsafeActionError as e:
            raise UnsafeActionError(f"kinova_gen3: action keys {list(EE_ROTATION_KEYS)}: {e}") from e
        return pos, rot, values[GRIPPER_KEY]

    def send_action(self, action: dict[str, Any]) -> dict[str, float]:
        """Validate, make safe and send a tool pose target; returns the values actually sent (the gripper
        rounded to ``config.gripper_levels`` when set).

        A NaN/inf value, a missing key or a degenerate rotation raises :class:`UnsafeActionError`
        naming the key, after stopping the arm where it is (it holds its pose).
        """
        with self._lock:
            backend = self._ensure_ok()
            try:
                pos, rot, grip = self._parse_action(action)
            except UnsafeActionError:
                backend.stop()
                self._record_event("rejected action: arm holds")
                raise
            try:
                self._enforce_deadlines()
                backend.tick()
                state = backend.read_state()
                safe = make_safe(
                    position=pos,
                    rotation=rot,
                    gripper=grip,
                    current_position=state.position,
                    current_rotation=state.rotation,
                    limits=self.limits,
                )
                # rounded after the range clamp (which reports a command out of range); levels lie inside
                safe.gripper = round_gripper(safe.gripper, self.config.gripper_levels)
                backend.command_pose(
                    position=safe.position,
                    rotation=safe.rotation,
                    gripper=safe.gripper,
                    max_speed=self.config.max_ee_speed_m_s,
                    max_angular_speed=math.radians(self.config.max_ee_angular_speed_deg_s),
                )
            except KinovaGen3Error as e:
                raise self._fail(e) from e
            self.watchdog.arm(self._clock())  # the watchdog counts from the end of the last command
            self.commands_sent += 1
            self.commands_clamped += bool(safe.clamps)
            new_kinds = set(safe.clamps) - set(self.last_clamps)
            self.last_clamps = safe.clamps
            if new_kinds:  # log when a kind of clamp starts, not on every command of a streak
                logger.warning(
                    "kinova_gen3 safety clamp: %s", "; ".join(safe.clamps[k] for k in sorted(new_kinds))
                )
            if (twin := self._synchronous_twin()) is not None:
                twin.step_period()  # synchronous twin: one period per command
        sent = dict(zip(EE_POSITION_KEYS, map(float, safe.position)))
        sent.update(zip(EE_ROTATION_KEYS, map(float, rotation_to_6d(safe.rotation))))
        sent[GRIPPER_KEY] = float(safe.gripper)
        return sent

    # --- twin helpers (tests, collector) ---
    def _synchronous_twin(self) -> SimulatedArmBackend | None:
        """The backend when it is simulated and stepped by the adapter (``twin_realtime=False``), else None."""
        backend = self.backend
        return backend if isinstance(backend, SimulatedArmBackend) and not self.config.twin_realtime else None

    def reset_twin(self, *, seed: int | None = None):
        """Twin only: a new episode (``KinovaTwin.reset``: the arm at its ready pose, the layout of ``seed``),
        under the adapter's lock, so that the real-time twin's supervisor thread never steps it meanwhile."""
        if self.config.backend != "twin":
            raise KinovaGen3Error("reset_twin() needs backend='twin'")
        with self._lock:
            self._ensure_ok()
            return self.backend.reset(seed=seed)

    def placement_error(self) -> dict[str, float | None]:
        """Twin only: where the object is against its target (``KinovaTwin.placement_error``), read under the
        adapter's lock, as the real-time twin's supervisor thread may be stepping it."""
        if self.config.backend != "twin":
            raise KinovaGen3Error("placement_error() needs backend='twin'")
        with self._lock:
            return self.backend.placement_error()

    def advance_twin(self, periods: int) -> None:
        """Synchronous twin: let ``periods`` control periods pass without a command (watchdog included)."""
        if self.config.backend != "twin" or self.config.twin_realtime:
            raise KinovaGen3Error("advance_twin() needs backend='twin' with twin_realtime=False")
        for _ in range(periods):
            with self._lock:
                self._ensure_ok()
                if (twin := self._synchronous_twin()) is None:
                    raise KinovaGen3Error(
                        f"advance_twin(): {type(self.backend).__name__} is not a simulated arm"
                    )
                twin.step_period()
            self.poll()

    @property
    def camera_file(self) -> Path:
        """Where ``connect()`` writes this robot's camera and layouts (``dataset_calibration``): next to the
        LeRobot calibration of ``--robot.id``, ``<calibration_dir>/<id>.curveflow_camera.json``."""
        from lerobot_curveflow.pointcloud.calibration import CAMERA_FILE_SUFFIX

        return self.calibration_dir / f"{self.id or self.name}{CAMERA_FILE_SUFFIX}"

    def dataset_calibration(self) -> dict[str, Any]:
        """This robot's camera (intrinsics, camera-to-base pose, the workspace crop of its collector, the unit
        of its uint16 depth) and its state / action layouts, as a ``curveflow-camera`` robot file."""
        from lerobot_curveflow.pointcloud.calibration import normalize_calibration

        from .collect import CROP_MAX, CROP_MIN, PLANE_Z

        spec = self.config.camera.depth_to_points_spec()
        unit = {1e-3: "mm", 1.0: "m"}.get(float(spec["depth_scale"]))
        if unit is None:
            raise KinovaGen3Error(
                f"camera.depth_scale={spec['depth_scale']}: a LeRobot dataset stores uint16 depth in mm (0.001) "
                "or m (1.0)"
            )
        calib = {
            **{n: spec[n] for n in ("fx", "fy", "cx", "cy", "extrinsic", "min_depth", "max_depth")},
            "crop_min": list(CROP_MIN),
            "crop_max": list(CROP_MAX),
            "plane_z": PLANE_Z,
            "depth_unit": unit,
        }
        return {
            "cameras": {spec["key"]: normalize_calibration(calib, key=spec["key"])},
            "layouts": {"observation.state": list(STATE_LAYOUT), "action": list(ACTION_LAYOUT)},
        }

    def write_camera_file(self) -> Path | None:
        """Write ``dataset_calibration()`` to ``camera_file``, so that a ``lerobot-record`` dataset of this
        robot gets its camera and layouts with ``curveflow-camera --root <dataset> --calibration <file>``.
        A camera not fully configured yet (no intrinsics) or a file that cannot be written (a read-only folder)
        writes nothing, with a warning: never a reason for ``connect()`` to fail."""
        try:
            content = self.dataset_calibration()
        except (ValueError, KinovaGen3Error) as e:
            logger.warning("kinova_gen3: no camera file written (%s)", e)
            return None
        path = self.camera_file
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
            with os.fdopen(fd, "w") as fh:
                fh.write(json.dumps(content, indent=2) + "\n")
            os.replace(tmp, path)  # atomic: concurrent writers each replace the whole file
        except OSError as e:
            logger.warning("kinova_gen3: could not write the camera file %s (%s)", path, e)
            return None
        logger.info(
            "kinova_gen3: camera and layouts in %s; a dataset recorded with lerobot-record gets them with "
            "`curveflow-camera --root <dataset root> --calibration %s`",
            path,
            path,
        )
        return path

    def depth_to_points_camera_spec(self) -> dict[str, Any]:
        """This robot's camera as a ``curveflow_depth_to_points`` camera spec (see the config)."""
        return self.config.camera.depth_to_points_spec()
