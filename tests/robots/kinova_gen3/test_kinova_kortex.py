"""Kortex backend pieces testable without an arm: install error, frame conventions, servo law, call flow.

The call-flow test runs the backend against a stand-in for ``kortex_api`` (MagicMock RPC objects): it
checks what is sent and in which units, not that the real arm accepts it (that needs a Gen3).
"""

import math
import sys
from types import SimpleNamespace
from unittest import mock

import numpy as np
import pytest

from lerobot_curveflow.robots.kinova_gen3 import KinovaGen3, KinovaGen3CameraConfig, KinovaGen3Config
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
