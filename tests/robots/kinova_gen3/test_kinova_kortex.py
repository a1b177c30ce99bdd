"""Kortex backend pieces testable without an arm: install error, frame conventions, servo law, call flow,
and that the arm stops by itself when the twists stop coming.

The call-flow test runs the backend against a stand-in for ``kortex_api`` (MagicMock RPC objects): it
checks what is sent and in which units, not that the real arm accepts it (that needs a Gen3).
:class:`FakeGen3` is a stand-in arm on a fake clock that moves with the twists it receives and stops by
the rules Kinova documents (twist duration, connection inactivity timeout); the stop tests run against
it, for an arm that honours ``TwistCommand.duration`` and for one that ignores it (Kinova's API
reference calls the field "not implemented yet").
"""

import math
import sys
import threading
import time
from types import SimpleNamespace
from unittest import mock

import numpy as np
import pytest

from lerobot_curveflow.robots.kinova_gen3 import (
    ACTION_KEYS,
    KinovaGen3,
    KinovaGen3CameraConfig,
    KinovaGen3Config,
)
from lerobot_curveflow.robots.kinova_gen3.backend import ArmConnectionError, KinovaGen3Error
from lerobot_curveflow.robots.kinova_gen3.config_kinova_gen3 import KORTEX_HOME_DEG, look_at_camera_to_base
from lerobot_curveflow.robots.kinova_gen3.kortex_backend import (
    KortexBackend,
    cartesian_servo_twist,
    euler_xyz_deg_to_matrix,
)
from lerobot_curveflow.robots.kinova_gen3.safety import axis_angle_matrix, rotation_angle


def kortex_config(**kw):
    tf = look_at_camera_to_base(position=(1.0, 0.0, 1.0), target=(0.5, 0.0, 0.0))
    cam = KinovaGen3CameraConfig(
        width=64, height=48, fx=50.0, fy=50.0, cx=31.5, cy=23.5, camera_to_base=tf.reshape(-1).tolist()
    )
    return KinovaGen3Config(backend="kortex", camera=cam, **kw)


def test_missing_kortex_api_says_how_to_install(tmp_path):
    with mock.patch.dict(sys.modules, {"kortex_api": None}):
        robot = KinovaGen3(kortex_config(calibration_dir=tmp_path))
        with pytest.raises(ImportError, match=r"not on PyPI.*--no-deps.*protobuf==3\.20\.3"):
            robot.connect()
    assert not robot.is_connected


def test_twin_home_pose_matches_kortex_home_tool_pose():
    """The twin's kinematics vs the Gen3's Home tool pose as Kortex reports it (0.576, 0.001, 0.434; 90, 0, 90)."""
    import mujoco

    from lerobot_curveflow.robots.kinova_gen3.twin_model import TCP_SITE, arm_xml

    model = mujoco.MjModel.from_xml_string(arm_xml())
    data = mujoco.MjData(model)
    data.qpos[:] = np.radians(KORTEX_HOME_DEG)
    mujoco.mj_kinematics(model, data)
    site = model.site(TCP_SITE).id
    np.testing.assert_allclose(data.site_xpos[site], [0.576, 0.0013, 0.4344], atol=2e-3)
    rot = data.site_xmat[site].reshape(3, 3)
    assert rotation_angle(rot, euler_xyz_deg_to_matrix(90.0, 0.0, 90.0)) < math.radians(0.5)


def test_servo_twist_points_at_target_and_saturates():
    rng = np.random.default_rng(0)
    for _ in range(20):
        p, t = rng.normal(size=3), rng.normal(size=3)
        r = axis_angle_matrix(rng.normal(size=3), 0.3)
        rt = axis_angle_matrix(rng.normal(size=3), 0.4) @ r
        v, w = cartesian_servo_twist(
            position=p,
            rotation=r,
            target_position=t,
            target_rotation=rt,
            gain=4.0,
            max_speed=0.1,
            max_angular_speed=0.5,
        )
        assert np.linalg.norm(v) <= 0.1 + 1e-12 and np.linalg.norm(w) <= 0.5 + 1e-12
        assert np.dot(v, t - p) > 0
        # A small step along w reduces the rotation error.
        assert rotation_angle(axis_angle_matrix(w, 0.01 * np.linalg.norm(w)) @ r, rt) < rotation_angle(r, rt)


def fake_kortex():
    base = mock.MagicMock()
    base.GetArmState.return_value = SimpleNamespace(active_state="OK")
    actuators = [SimpleNamespace(position=v % 360.0) for v in KORTEX_HOME_DEG]
    fb = SimpleNamespace(
        base=SimpleNamespace(
            fault_bank_a=0,
            fault_bank_b=0,
            tool_pose_x=0.5,
            tool_pose_y=0.0,
            tool_pose_z=0.3,
            tool_pose_theta_x=180.0,
            tool_pose_theta_y=0.0,
            tool_pose_theta_z=0.0,
        ),
        actuators=actuators,
        interconnect=SimpleNamespace(
            gripper_feedback=SimpleNamespace(motor=[SimpleNamespace(position=25.0)])
        ),
    )
    cyclic = mock.MagicMock()
    cyclic.RefreshFeedback.return_value = fb
    pb = mock.MagicMock()
    pb.ARMSTATE_IN_FAULT = "FAULT"
    return (
        {
            "BaseClient": mock.MagicMock(return_value=base),
            "BaseCyclicClient": mock.MagicMock(return_value=cyclic),
            "Base_pb2": pb,
            "Session_pb2": mock.MagicMock(),
            "RouterClient": mock.MagicMock(),
            "RouterClientSendOptions": SimpleNamespace,
            "SessionManager": mock.MagicMock(),
            "TCPTransport": mock.MagicMock(),
        },
        base,
        fb,
    )


def test_call_flow_against_stand_in(tmp_path):
    k, base, fb = fake_kortex()
    with mock.patch("lerobot_curveflow.robots.kinova_gen3.kortex_backend.import_kortex", return_value=k):
        be = KortexBackend(kortex_config(calibration_dir=tmp_path))
    with mock.patch.object(KortexBackend, "_connect_camera"):
        be.connect()
    st = be.read_state()
    np.testing.assert_allclose(st.position, [0.5, 0.0, 0.3])
    np.testing.assert_allclose(st.rotation, np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    assert st.gripper == pytest.approx(0.75)
    assert np.all(np.abs(st.joints) <= math.pi)
    be.command_pose(
        position=np.array([0.6, 0.0, 0.3]),
        rotation=np.diag([1.0, -1.0, -1.0]),
        gripper=1.0,
        max_speed=0.05,
        max_angular_speed=1.0,
    )
    assert base.SendGripperCommand.called and base.SendTwistCommand.called
    twist = base.SendTwistCommand.call_args[0][0].twist
    assert twist.linear_x == pytest.approx(0.05)  # saturated at max_speed towards +x
    fb.base.fault_bank_a = 0x4
    with pytest.raises(Exception, match="fault bank"):
        be.tick()
    be.close()
    assert base.Stop.called


def test_move_joints_waits_for_the_arm(tmp_path):
    k, base, fb = fake_kortex()
    with mock.patch("lerobot_curveflow.robots.kinova_gen3.kortex_backend.import_kortex", return_value=k):
        be = KortexBackend(kortex_config(calibration_dir=tmp_path))
    with mock.patch.object(KortexBackend, "_connect_camera"):
        be.connect()
    be.move_joints(np.radians(KORTEX_HOME_DEG))  # the stand-in already reports Home: returns at once
    assert base.ExecuteAction.called
    with pytest.raises(Exception, match="not done"):
        be.move_joints(np.zeros(7), timeout_s=0.3)  # the stand-in never moves
    assert base.Stop.called


# --- the arm stops by itself: a stand-in arm on a fake clock ---

DOWN = np.diag([1.0, -1.0, -1.0])
KEEPALIVE_S = 0.150  # kortex_api's SessionManager: a KeepAlive after 150 ms without a request


class FakeClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class FakeGen3:
    """A Gen3 behind a stand-in ``kortex_api``: the tool moves with the last twist it received, on a fake
    clock, until the next twist or ``Stop``, and also stops

    * ``duration`` ms after a twist arrived, when ``duration`` > 0 and ``honours_duration``;
    * ``connection_inactivity_timeout`` ms (from ``CreateSession``) after the last request arrived, where
      a live client (``client_alive``) also sends kortex_api's KeepAlive, so only a dead one times out.

    Clearing ``gate`` makes the servo's RPCs hang (a request that does not get through); a hung call fails
    like kortex_api's future with ``TimeoutError`` once its ``options.timeout_ms`` have passed on the clock.
    """

    def __init__(self, clock: FakeClock, *, honours_duration: bool):
        self.clock = clock
        self.honours_duration = honours_duration
        self.client_alive = True
        self.connection_timeout_s = math.inf
        self.gate = threading.Event()
        self.gate.set()
        self.blocked = threading.Event()  # set while a call waits at the gate
        self.twists: list[tuple[float, int, np.ndarray]] = []  # (arrival, duration ms, linear velocity)
        self.stops: list[float] = []
        self.servo_timeouts: set[int] = set()
        self._lock = threading.Lock()
        self._pos = np.array([0.5, 0.0, 0.3])
        self._v = np.zeros(3)
        self._t = 0.0  # the position is integrated up to here
        self._twist_end = math.inf
        self._last_request = 0.0
        self.motion_end: float | None = None  # when the last motion ended

    # the arm's clock
    def _end(self) -> float:
        end = self._twist_end
        if not self.client_alive:
            end = min(end, self._last_request + self.connection_timeout_s)
        return end

    def _advance(self) -> None:
        now = self.clock()
        moving = bool(np.any(self._v))
        end = min(now, self._end()) if moving else now
        if end > self._t:
            self._pos = self._pos + self._v * (end - self._t)
        if moving and now >= self._end():
            self._v, self._twist_end, self.motion_end = np.zeros(3), math.inf, end
        self._t = max(self._t, now)

    def _halt(self) -> None:
        if np.any(self._v):
            self.motion_end = self.clock()
        self._v, self._twist_end = np.zeros(3), math.inf

    def _request(self, options=None) -> None:
        if options is not None:
            self.servo_timeouts.add(options.timeout_ms)
            start = self.clock()
            while not self.gate.is_set():
                self.blocked.set()
                if self.clock() - start >= options.timeout_ms / 1000.0:
                    raise TimeoutError("timeout detected (stand-in)")
                time.sleep(0.002)
            self.blocked.clear()
        with self._lock:
            self._advance()
            self._last_request = self.clock()

    @property
    def position(self) -> np.ndarray:
        with self._lock:
            self._advance()
            return self._pos.copy()

    def moving(self) -> bool:
        with self._lock:
            self._advance()
            return bool(np.any(self._v))

    # Base
    def SendTwistCommand(self, cmd, *, options=None):
        self._request(options)
        with self._lock:
            t = cmd.twist
            self._v = np.array([t.linear_x, t.linear_y, t.linear_z], dtype=np.float64)
            duration = int(cmd.duration)
            honoured = self.honours_duration and duration > 0
            self._twist_end = self.clock() + duration / 1000.0 if honoured else math.inf
            self.twists.append((self.clock(), duration, self._v.copy()))

    def Stop(self, *, options=None):
        with self._lock:
            self._advance()
            self._last_request = self.clock()
            self._halt()
            self.stops.append(self.clock())

    def GetArmState(self, *, options=None):
        self._request(options)
        return SimpleNamespace(active_state="OK")

    def SendGripperCommand(self, cmd, *, options=None):
        self._request(options)

    def SetServoingMode(self, mode):
        self._request()

    # BaseCyclic
    def RefreshFeedback(self, *, options=None):
        self._request(options)
        x, y, z = self.position
        return SimpleNamespace(
            base=SimpleNamespace(
                fault_bank_a=0,
                fault_bank_b=0,
                tool_pose_x=x,
                tool_pose_y=y,
                tool_pose_z=z,
                tool_pose_theta_x=180.0,
                tool_pose_theta_y=0.0,
                tool_pose_theta_z=0.0,
            ),
            actuators=[SimpleNamespace(position=v % 360.0) for v in KORTEX_HOME_DEG],
            interconnect=SimpleNamespace(
                gripper_feedback=SimpleNamespace(motor=[SimpleNamespace(position=0.0)])
            ),
        )

    def kortex_api(self) -> dict:
        arm = self

        class SessionManager:
            def __init__(self, router):
                pass

            def CreateSession(self, info):
                arm.connection_timeout_s = info.connection_inactivity_timeout / 1000.0

            def CloseSession(self):
                pass

        pb = mock.MagicMock()
        pb.ARMSTATE_IN_FAULT = "FAULT"
        return {
            "BaseClient": lambda router: arm,
            "BaseCyclicClient": lambda router: arm,
            "Base_pb2": pb,
            "Session_pb2": mock.MagicMock(),
            "RouterClient": mock.MagicMock(),
            "RouterClientSendOptions": SimpleNamespace,
            "SessionManager": SessionManager,
            "TCPTransport": mock.MagicMock(),
        }


def servoing_backend(tmp_path, *, honours_duration: bool, **config):
    """A connected KortexBackend on a FakeGen3, servoing towards a target 20 cm away for 0.25 s at 20 Hz."""
    clock = FakeClock()
    arm = FakeGen3(clock, honours_duration=honours_duration)
    with mock.patch(
        "lerobot_curveflow.robots.kinova_gen3.kortex_backend.import_kortex", return_value=arm.kortex_api()
    ):
        be = KortexBackend(kortex_config(calibration_dir=tmp_path, **config))
    be.clock = clock
    with mock.patch.object(KortexBackend, "_connect_camera"):
        be.connect()
    be.command_pose(
        position=np.array([0.7, 0.0, 0.3]), rotation=DOWN, gripper=1.0, max_speed=0.25, max_angular_speed=1.0
    )
    for _ in range(5):
        clock.now += 0.05
        be.tick()
    assert arm.moving() and arm.twists[-1][0] == clock.now
    return be, arm, clock


def assert_stopped_within_200_ms(arm: FakeGen3, clock: FakeClock, last_twist: float) -> None:
    clock.now = last_twist + 0.2
    assert not arm.moving(), "the arm still moves 200 ms after the last twist"
    assert arm.motion_end is not None and last_twist < arm.motion_end <= last_twist + 0.2
    held = arm.position
    clock.now += 5.0
    np.testing.assert_array_equal(arm.position, held)


def test_every_twist_expires_and_servo_rpcs_time_out(tmp_path):
    be, arm, _ = servoing_backend(tmp_path, honours_duration=True)
    d = be.config.twist_duration_ms
    assert 1000.0 / be.config.fps < d <= 200
    assert {duration for _, duration, _ in arm.twists} == {d}
    assert arm.servo_timeouts == {d}
    assert arm.connection_timeout_s == be.config.connection_timeout_ms / 1000.0 <= 0.2


@pytest.mark.parametrize(
    "honours_duration", [True, False], ids=["arm_honours_duration", "arm_ignores_duration"]
)
def test_killed_sender_leaves_the_arm_stopped_within_200_ms(tmp_path, honours_duration):
    """The process dies mid-motion: no tick, no Stop, no KeepAlive. The twist's duration stops an arm
    that honours it; the connection inactivity timeout stops one that does not."""
    be, arm, clock = servoing_backend(tmp_path, honours_duration=honours_duration)
    last = arm.twists[-1][0]
    arm.client_alive = False
    clock.now = last + 0.1
    assert arm.moving()
    assert_stopped_within_200_ms(arm, clock, last)
    assert not arm.stops  # the arm stopped by itself


def test_hung_sender_arm_that_honours_duration_stops_by_itself(tmp_path):
    """The sender stops calling tick while the process (and kortex_api's KeepAlive) lives on: only the
    twist's duration stops the arm. Fails when twists are sent with duration=0."""
    be, arm, clock = servoing_backend(tmp_path, honours_duration=True)
    last = arm.twists[-1][0]
    assert_stopped_within_200_ms(arm, clock, last)
    assert not arm.stops


def test_duration_zero_keeps_the_stand_in_moving(tmp_path):
    """The stand-in models duration=0 as Kortex documents it (no limit): the test above has teeth."""
    be, arm, clock = servoing_backend(tmp_path, honours_duration=True)
    be.config.twist_duration_ms = 0  # what the backend sent before twists expired
    be.tick()
    last = arm.twists[-1][0]
    assert arm.twists[-1][1] == 0
    clock.now = last + 0.2
    assert arm.moving()
    with pytest.raises(AssertionError, match="still moves"):
        assert_stopped_within_200_ms(arm, clock, last)


def test_hung_sender_supervisor_stops_an_arm_that_ignores_duration(tmp_path):
    """The sender is stuck elsewhere (no tick) and the arm ignores the duration: the supervisor's
    ``enforce_deadline`` (another thread, no lock) sends Stop once the last twist is twist_duration_ms old."""
    be, arm, clock = servoing_backend(tmp_path, honours_duration=False)
    last = arm.twists[-1][0]
    d = be.config.twist_duration_ms / 1000.0
    done = threading.Event()
    events = []

    def supervise():
        while not done.is_set():
            if (msg := be.enforce_deadline()) is not None:
                events.append(msg)
            time.sleep(0.002)

    supervisor = threading.Thread(target=supervise, daemon=True)
    supervisor.start()
    try:
        clock.now = last + d - 0.001
        time.sleep(0.05)
        assert arm.moving() and not arm.stops  # not before the twist's lifetime
        clock.now = last + d
        deadline = time.monotonic() + 2.0
        while not arm.stops and time.monotonic() < deadline:
            time.sleep(0.002)
    finally:
        done.set()
        supervisor.join()
    assert arm.stops == [last + d] and len(events) == 1 and "no twist for" in events[0]
    assert_stopped_within_200_ms(arm, clock, last)


def test_hung_servo_rpc_times_out_and_stops_an_arm_that_ignores_duration(tmp_path):
    """tick() hangs inside an RPC (the request never gets through): the call times out after
    twist_duration_ms, fails as a lost connection, and the adapter's reaction (stop) stops the arm."""
    be, arm, clock = servoing_backend(tmp_path, honours_duration=False)
    last = arm.twists[-1][0]
    d = be.config.twist_duration_ms / 1000.0
    errors = []

    def sender():
        try:
            be.tick()
        except ArmConnectionError as e:
            errors.append(e)
            be.stop()  # what KinovaGen3._fail does with a backend error

    arm.gate.clear()
    thread = threading.Thread(target=sender, daemon=True)
    thread.start()
    try:
        assert arm.blocked.wait(2.0)
        clock.now = last + d - 0.001
        time.sleep(0.05)
        assert thread.is_alive() and arm.moving()
        clock.now = last + d
        thread.join(2.0)
    finally:
        arm.gate.set()  # never leave the call hanging
    assert not thread.is_alive() and errors and "timeout" in str(errors[0])
    assert arm.stops == [last + d]
    assert_stopped_within_200_ms(arm, clock, last)


class GatedCamera:
    """A RealSense stand-in whose reads hang while ``gate`` is clear."""

    def __init__(self):
        self.gate = threading.Event()
        self.gate.set()
        self.blocked = threading.Event()

    def _wait(self):
        if not self.gate.is_set():
            self.blocked.set()
            self.gate.wait(10.0)

    def async_read(self):
        self._wait()
        return np.zeros((48, 64, 3), dtype=np.uint8)

    def async_read_depth(self):
        self._wait()
        return np.full((48, 64), 500, dtype=np.uint16)

    def disconnect(self):
        pass


@pytest.mark.parametrize("hang", ["camera_read", "servo_rpc"])
def test_hung_sender_robot_stops_an_arm_that_ignores_duration(tmp_path, hang):
    """The whole adapter on a FakeGen3 that ignores the twist duration, with the real supervisor thread:
    a camera read that hangs inside get_observation (holding the adapter's lock), or a servo RPC that
    hangs, and the arm is stopped 150 ms (twist_duration_ms) after the last twist."""
    clock = FakeClock()
    arm = FakeGen3(clock, honours_duration=False)
    config = kortex_config(calibration_dir=tmp_path)
    with mock.patch(
        "lerobot_curveflow.robots.kinova_gen3.kortex_backend.import_kortex", return_value=arm.kortex_api()
    ):
        robot = KinovaGen3(config)
        robot.backend = KortexBackend(config)
    robot.backend.clock = robot._clock = clock
    camera = GatedCamera()
    with mock.patch.object(KortexBackend, "_connect_camera"):
        robot.connect()
    robot.backend.camera = camera
    try:
        obs = robot.get_observation()
        target = {k: obs[k] for k in ACTION_KEYS}
        target["ee.x.pos"] += 0.1
        robot.send_action(target)
        assert arm.moving()
        del arm.stops[:]  # connect() stopped the arm once
        if hang == "camera_read":
            camera.gate.clear()
            blocked = camera.blocked
        else:
            arm.gate.clear()  # the supervisor's next tick hangs in its first RPC
            blocked = arm.blocked
        caller_errors = []

        def observe():
            try:
                robot.get_observation()
            except KinovaGen3Error as e:  # the servo RPC's timeout, when this call was the one that hung
                caller_errors.append(e)

        caller = threading.Thread(target=observe, daemon=True)
        caller.start()
        assert blocked.wait(2.0)
        last = arm.twists[-1][0]
        d = config.twist_duration_ms / 1000.0
        clock.now = last + d - 0.001
        time.sleep(0.1)
        assert arm.moving() and not arm.stops  # not before the twist's lifetime
        clock.now = last + d
        assert wait_for(lambda: arm.stops), "nothing stopped the arm"
        assert arm.stops[0] == last + d
        assert_stopped_within_200_ms(arm, clock, last)
        if hang == "servo_rpc":
            # The hung RPC gives up on its next poll (the clock is past its timeout); wait for that before the
            # gate opens below, or a poll that comes late finds the gate open and the call goes through.
            assert wait_for(lambda: any("connection to the arm lost" in e for e in robot.safety_events))
    finally:
        camera.gate.set()
        arm.gate.set()
    caller.join(2.0)
    assert not caller.is_alive()
    if hang == "camera_read":
        assert any("no twist for" in e for e in robot.safety_events)
    else:  # the hung RPC timed out: a lost connection
        assert any("connection to the arm lost" in e for e in robot.safety_events)
        assert all(isinstance(e, ArmConnectionError) for e in caller_errors)
    robot.disconnect()


def wait_for(condition, timeout_s: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True
