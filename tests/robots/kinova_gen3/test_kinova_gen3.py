"""The Kinova Gen3 adapter on the MuJoCo twin: features, reaching, every safety case, faults."""

import collections
import math
import threading
import time

import numpy as np
import pytest

from lerobot_curveflow.robots.kinova_gen3 import ACTION_KEYS, STATE_KEYS
from lerobot_curveflow.robots.kinova_gen3.backend import ArmConnectionError, ArmFaultError, KinovaGen3Error
from lerobot_curveflow.robots.kinova_gen3.config_kinova_gen3 import KinovaGen3Config
from lerobot_curveflow.robots.kinova_gen3.kinova_gen3 import SUPERVISOR_THREAD_NAME
from lerobot_curveflow.robots.kinova_gen3.safety import (
    UnsafeActionError,
    axis_angle_matrix,
    rotation_angle,
    rotation_from_6d,
    tilt_angle,
)

# Stated tolerance of the twin for a reached pose target (steady state, after the motion).
POSITION_TOL_M = 0.003
ROTATION_TOL_RAD = math.radians(2.0)


def pose_action(obs: dict, **delta) -> dict:
    """The current pose as an action, with ``x``, ``y``, ``z`` offsets and optional rotation/gripper."""
    act = {k: obs[k] for k in ACTION_KEYS}
    for axis in ("x", "y", "z"):
        act[f"ee.{axis}.pos"] += delta.get(axis, 0.0)
    if "rotation" in delta:
        r = np.asarray(delta["rotation"])
        for i, v in enumerate(np.concatenate([r[:, 0], r[:, 1]])):
            act[f"ee.r6_{i}.pos"] = float(v)
    if "gripper" in delta:
        act["gripper.pos"] = delta["gripper"]
    return act


def ee_position(robot) -> np.ndarray:
    return robot.backend.measured_pose()[0]


def rot_of(obs):
    return rotation_from_6d(np.array([obs[f"ee.r6_{i}.pos"] for i in range(6)]))


def test_observation_and_action_features(robot, make_twin_robot):
    obs = robot.get_observation()
    feats = robot.observation_features
    assert list(obs) == list(feats)
    cam = robot.config.camera
    assert cam.name not in feats and not cam.use_rgb  # depth only unless RGB is asked for
    assert feats[f"{cam.name}_depth"] == (cam.height, cam.width, 1)
    scalars = [k for k, v in feats.items() if v is float]
    assert scalars == list(STATE_KEYS) and len(scalars) == 17
    assert all(k.endswith(".pos") for k in scalars)  # lerobot-rollout keeps only *.pos / *.vel scalars
    assert all(isinstance(obs[k], float) for k in scalars)
    assert (
        obs[f"{cam.name}_depth"].dtype == np.uint16
        and obs[f"{cam.name}_depth"].shape == feats[f"{cam.name}_depth"]
    )
    assert list(robot.action_features) == list(ACTION_KEYS) and len(ACTION_KEYS) == 10
    np.testing.assert_allclose(rot_of(obs).T @ rot_of(obs), np.eye(3), atol=1e-9)
    config = KinovaGen3Config(twin_realtime=False, calibration_dir=robot.config.calibration_dir)
    config.camera.use_rgb = True
    colour = make_twin_robot(camera=config.camera)
    obs = colour.get_observation()
    assert list(obs) == list(colour.observation_features)
    assert colour.observation_features[cam.name] == (cam.height, cam.width, 3)
    assert obs[cam.name].dtype == np.uint8 and obs[cam.name].shape == (cam.height, cam.width, 3)
    assert obs[cam.name].std() > 0  # a rendered image, not a blank one
    np.testing.assert_array_equal(obs[f"{cam.name}_depth"], robot.get_observation()[f"{cam.name}_depth"])


def test_pose_target_reached_within_tolerance(robot):
    obs = robot.get_observation()
    rot = axis_angle_matrix(np.array([0.0, 0.0, 1.0]), 0.5) @ axis_angle_matrix(np.array([1.0, 0, 0]), 0.25)
    target_rot = rot @ rot_of(obs)
    act = pose_action(obs, x=0.06, y=-0.08, z=-0.12, rotation=target_rot)
    for _ in range(40):  # 2 s at 20 Hz
        robot.send_action(act)
    robot.advance_twin(2)
    pos, rmat = robot.backend.measured_pose()
    target = np.array([act[k] for k in ("ee.x.pos", "ee.y.pos", "ee.z.pos")])
    assert np.linalg.norm(pos - target) < POSITION_TOL_M
    assert rotation_angle(rmat, target_rot) < ROTATION_TOL_RAD


def test_workspace_clamp_is_reported_and_respected(robot):
    obs = robot.get_observation()
    lo, hi = np.array(robot.config.workspace_min), np.array(robot.config.workspace_max)
    act = pose_action(obs, z=-1.0)  # far below the table
    sent = robot.send_action(act)
    assert "workspace" in robot.last_clamps
    for _ in range(40):
        sent = robot.send_action(act)
    assert "workspace" in robot.last_clamps
    assert sent["ee.z.pos"] == pytest.approx(lo[2])
    pos = ee_position(robot)
    assert np.all(pos >= lo - POSITION_TOL_M) and np.all(pos <= hi + POSITION_TOL_M)
    assert pos[2] == pytest.approx(lo[2], abs=POSITION_TOL_M)


def test_orientation_limit_is_reported_and_respected(robot):
    obs = robot.get_observation()
    tilted = axis_angle_matrix(np.array([1.0, 0.0, 0.0]), math.radians(85)) @ rot_of(obs)
    act = pose_action(obs, rotation=tilted)
    for _ in range(40):
        sent = robot.send_action(act)
    assert "orientation" in robot.last_clamps
    max_tilt = math.radians(robot.config.max_tilt_deg)
    assert tilt_angle(rot_of(sent)) <= max_tilt + 1e-9
    robot.advance_twin(2)
    assert tilt_angle(robot.backend.measured_pose()[1]) <= max_tilt + ROTATION_TOL_RAD
    assert tilt_angle(robot.backend.measured_pose()[1]) > max_tilt - ROTATION_TOL_RAD


def test_step_per_command_and_speed_limits(make_twin_robot):
    robot = make_twin_robot(max_ee_speed_m_s=0.1, max_position_step_m=0.03)
    obs = robot.get_observation()
    act = pose_action(obs, x=0.25, y=0.2)
    dt = robot.config.period_s
    prev = ee_position(robot)
    steps = []
    for _ in range(30):
        before = ee_position(robot)
        sent = robot.send_action(act)
        sent_pos = np.array([sent[k] for k in ("ee.x.pos", "ee.y.pos", "ee.z.pos")])
        assert np.linalg.norm(sent_pos - before) <= 0.03 + 1e-9
        assert "position_step" in robot.last_clamps
        now = ee_position(robot)
        steps.append(np.linalg.norm(now - prev))
        prev = now
    # The arm moved close to the limit on average, never faster on average, and no period more
    # than 15 % over it (joint tracking lags, then catches up).
    limit = 0.1 * dt
    assert 0.8 * limit * len(steps) < sum(steps) <= limit * len(steps)
    assert max(steps) <= 1.15 * limit


def test_gripper_range(robot):
    obs = robot.get_observation()
    sent = robot.send_action(pose_action(obs, gripper=1.7))
    assert sent["gripper.pos"] == 1.0 and "gripper" in robot.last_clamps
    for _ in range(20):
        sent = robot.send_action(pose_action(obs, gripper=-0.4))
    assert sent["gripper.pos"] == 0.0 and "gripper" in robot.last_clamps
    assert robot.get_observation()["gripper.pos"] < 0.05  # closed on nothing


def test_gripper_levels_round_the_command_to_the_nearest(make_twin_robot):
    robot = make_twin_robot(gripper_levels=[1.0, 0.0, 0.5])
    assert robot.config.gripper_levels == [0.0, 0.5, 1.0]
    obs = robot.get_observation()
    for asked, sent_value in [(0.97, 1.0), (0.74, 0.5), (0.26, 0.5), (0.24, 0.0), (0.25, 0.0), (-0.3, 0.0)]:
        sent = robot.send_action(pose_action(obs, gripper=asked))
        assert sent["gripper.pos"] == sent_value, asked
    for _ in range(10):
        robot.send_action(pose_action(obs, gripper=0.97))
    assert robot.get_observation()["gripper.pos"] == pytest.approx(1.0, abs=1e-3)  # the fingers went to 1.0


def test_gripper_levels_none_sends_the_command_as_given(robot):
    obs = robot.get_observation()
    assert robot.send_action(pose_action(obs, gripper=0.97))["gripper.pos"] == pytest.approx(0.97)


@pytest.mark.parametrize("levels", [[], [0.0, float("nan")], [0.0, 1.2]])
def test_gripper_levels_must_be_openings_in_range(tmp_path, levels):
    with pytest.raises(ValueError, match="gripper_levels"):
        KinovaGen3Config(calibration_dir=tmp_path, gripper_levels=levels)


@pytest.mark.parametrize(("key", "value"), [("ee.y.pos", float("nan")), ("gripper.pos", float("inf"))])
def test_non_finite_action_rejected_and_arm_holds(robot, key, value):
    obs = robot.get_observation()
    robot.send_action(pose_action(obs, x=0.05))  # start a motion that takes several periods
    moving_from = ee_position(robot)
    bad = pose_action(obs, x=0.05)
    bad[key] = value
    with pytest.raises(UnsafeActionError, match=key.replace(".", r"\.")):
        robot.send_action(bad)
    held = ee_position(robot)
    # It was mid-motion (the 5 cm target takes 4 periods at 0.25 m/s); 6 more periods would reach it.
    assert obs["ee.x.pos"] + 0.05 - moving_from[0] > 0.02
    robot.advance_twin(6)
    assert np.linalg.norm(ee_position(robot) - held) < 1e-3  # but it holds


def test_missing_or_degenerate_action_keys_named(robot):
    obs = robot.get_observation()
    act = pose_action(obs)
    del act["ee.r6_3.pos"]
    with pytest.raises(UnsafeActionError, match=r"ee\.r6_3\.pos"):
        robot.send_action(act)
    act = pose_action(obs)
    for i in range(6):
        act[f"ee.r6_{i}.pos"] = 0.0
    with pytest.raises(UnsafeActionError, match="rotation"):
        robot.send_action(act)
    with pytest.raises(UnsafeActionError, match="bogus"):
        robot.send_action({**pose_action(obs), "bogus.pos": 1.0})


def test_extra_observation_keys_accepted(robot):
    """lerobot-rollout's return-to-initial-position sends every observation ``*.pos`` key."""
    obs = robot.get_observation()
    sent = robot.send_action({k: v for k, v in obs.items() if k.endswith(".pos")})
    assert list(sent) == list(ACTION_KEYS)


def test_watchdog_stops_the_arm(robot):
    obs = robot.get_observation()
    robot.config.max_ee_speed_m_s = 0.05  # 2.5 mm per period: the 3 cm target takes 12 periods
    target = pose_action(obs, x=0.03)
    robot.send_action(target)
    robot.advance_twin(robot.config.watchdog_periods + 8)
    assert any("watchdog" in e for e in robot.safety_events)
    pos = ee_position(robot)
    assert pos[0] - obs["ee.x.pos"] > 0.003  # it moved before the watchdog tripped
    assert target["ee.x.pos"] - pos[0] > 0.01  # and stopped well short of the target
    before = ee_position(robot)
    robot.advance_twin(4)
    assert np.linalg.norm(ee_position(robot) - before) < 5e-4
    # A new command re-arms the watchdog and the arm moves again.
    robot.send_action(target)
    robot.send_action(target)
    assert ee_position(robot)[0] > before[0] + 1e-3


def test_watchdog_thread_in_real_time_mode(make_twin_robot):
    robot = make_twin_robot(twin_realtime=True, fps=50, watchdog_periods=2, max_ee_speed_m_s=0.02)
    try:
        obs = robot.get_observation()
        robot.send_action(pose_action(obs, x=0.04))
        deadline = time.monotonic() + 5.0
        while not robot.safety_events and time.monotonic() < deadline:
            time.sleep(0.02)
        assert any("watchdog" in e for e in robot.safety_events)
        assert robot.backend.stopped
    finally:
        robot.disconnect()


def test_fault_stops_with_clear_error_and_can_be_cleared(robot):
    obs = robot.get_observation()
    robot.send_action(pose_action(obs, x=0.05))
    robot.backend.inject_fault("actuator 4 over current")
    with pytest.raises(ArmFaultError, match="actuator 4 over current.*stopped.*clear_fault"):
        robot.send_action(pose_action(obs, x=0.05))
    with pytest.raises(ArmFaultError):
        robot.get_observation()
    assert robot.backend.stopped
    held = ee_position(robot)
    robot.backend.advance(5)
    assert np.linalg.norm(ee_position(robot) - held) < 1e-3
    robot.clear_fault()
    robot.send_action(pose_action(obs, x=0.05))
    robot.send_action(pose_action(obs, x=0.05))
    assert ee_position(robot)[0] > held[0] + 1e-3


def test_connection_loss_stops_and_disconnect_is_clean(robot):
    obs = robot.get_observation()
    robot.send_action(pose_action(obs, x=0.05))
    robot.backend.inject_connection_loss()
    with pytest.raises(ArmConnectionError, match="connection to the arm lost"):
        robot.get_observation()
    assert not robot.is_connected
    with pytest.raises(ArmConnectionError):
        robot.send_action(pose_action(obs, x=0.05))
    robot.disconnect()  # must not raise
    held = ee_position(robot)
    robot.backend.advance(5)
    assert robot.backend.stopped
    assert np.linalg.norm(ee_position(robot) - held) < 1e-3


def test_disconnect_leaves_arm_stopped(robot):
    obs = robot.get_observation()
    robot.config.max_ee_speed_m_s = 0.05
    robot.send_action(pose_action(obs, x=0.04))
    robot.disconnect()
    assert not robot.is_connected and robot.backend.stopped
    held = ee_position(robot)
    robot.backend.advance(8)
    assert np.linalg.norm(ee_position(robot) - held) < 5e-4
    with pytest.raises(KinovaGen3Error, match="not connected"):
        robot.get_observation()


def supervisor_threads(robot) -> int:
    return sum(t.name == robot.supervisor_name and t.is_alive() for t in threading.enumerate())


def test_one_supervisor_per_connection(robot):
    assert supervisor_threads(robot) == 1
    robot.disconnect()
    assert supervisor_threads(robot) == 0
    robot.connect()
    assert supervisor_threads(robot) == 1
    # A lost connection, then connect() again without disconnect(): the old supervisor is ended first.
    obs = robot.get_observation()
    robot.send_action(pose_action(obs, x=0.01))
    robot.backend.inject_connection_loss()
    with pytest.raises(ArmConnectionError):
        robot.get_observation()
    assert not robot.is_connected
    robot.backend.restore_connection()
    robot.connect()
    assert supervisor_threads(robot) == 1
    robot.get_observation()
    robot.disconnect()
    assert supervisor_threads(robot) == 0
    assert not [t for t in threading.enumerate() if t.name.startswith(SUPERVISOR_THREAD_NAME)], (
        "a supervisor thread of another robot outlived its test"
    )


def test_safety_event_log_is_bounded_and_counts_everything(make_twin_robot):
    robot = make_twin_robot(safety_event_log_size=3)
    obs = robot.get_observation()
    for i in range(5):
        bad = pose_action(obs)
        bad["ee.x.pos"] = float("nan")
        with pytest.raises(UnsafeActionError):
            robot.send_action(bad)
        robot._record_event(f"event {i}")
    assert isinstance(robot.safety_events, collections.deque)
    assert len(robot.safety_events) == 3 and robot.safety_event_count == 10
    assert list(robot.safety_events) == ["event 3", "rejected action: arm holds", "event 4"]  # the newest 3
    assert robot.safety_events[-1] == "event 4" and "event 4" in robot.safety_events
    assert any("rejected" in e for e in robot.safety_events)  # the sequence use of existing callers


def test_safety_events_can_be_iterated_while_appended(make_twin_robot):
    robot = make_twin_robot(safety_event_log_size=50)
    done = threading.Event()

    def append():
        while not done.is_set():
            robot._record_event("x")

    writer = threading.Thread(target=append)
    writer.start()
    try:
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline:
            assert all(e == "x" for e in robot.safety_events)  # a list-like read never raises
    finally:
        done.set()
        writer.join()
    assert robot.safety_event_count >= len(robot.safety_events) == 50


def wait_for(condition, timeout_s: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


@pytest.mark.parametrize("slow", ["camera_read", "policy", "send"])
def test_watchdog_covers_the_whole_control_step(robot, slow):
    """One part of a control step takes 0.3 s (watchdog 3 periods = 0.15 s) on a fake clock: the
    supervisor stops the arm while that part is still running, whichever part it is (the camera read and
    the send run inside the adapter's lock, the policy outside it)."""
    now = [0.0]
    robot._clock = lambda: now[0]
    obs = robot.get_observation()
    robot.send_action(pose_action(obs, x=0.03))
    assert not robot.backend.stopped
    seen = {}

    def stall():
        now[0] += 0.3
        seen["stopped"] = wait_for(lambda: robot.backend.stopped)

    def slowly(fn):
        def wrapped(*args, **kwargs):
            stall()
            return fn(*args, **kwargs)

        return wrapped

    if slow == "camera_read":
        robot.backend.read_camera = slowly(robot.backend.read_camera)
    if slow == "send":
        robot.backend.command_pose = slowly(robot.backend.command_pose)
    obs = robot.get_observation()
    if slow == "policy":
        stall()
    robot.send_action(pose_action(obs, x=0.03))
    assert seen["stopped"], f"the arm was not stopped while the {slow} took longer than the watchdog"
    assert [e for e in robot.safety_events if "watchdog" in e]
    assert not robot.backend.stopped  # the command that finally came moves it again
