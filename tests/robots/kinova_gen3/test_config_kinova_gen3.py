"""KinovaGen3Config: registration, discovery through the installed distribution, defaults, errors."""

import subprocess
import sys

import numpy as np
import pytest
from lerobot.robots.config import RobotConfig

from lerobot_curveflow.robots.kinova_gen3 import KinovaGen3CameraConfig, KinovaGen3Config
from lerobot_curveflow.robots.kinova_gen3.config_kinova_gen3 import look_at_camera_to_base


def test_registered_and_factory_builds_robot(tmp_path):
    from lerobot.robots import make_robot_from_config

    assert RobotConfig.get_choice_class("kinova_gen3") is KinovaGen3Config
    robot = make_robot_from_config(KinovaGen3Config(calibration_dir=tmp_path))
    assert type(robot).__name__ == "KinovaGen3" and robot.name == "kinova_gen3"
    assert not robot.is_connected  # building does not connect (nor import MuJoCo)


def test_lerobot_rollout_cli_accepts_robot_type():
    """The real CLI path: plugin discovery by distribution name, then draccus parsing of --robot.type."""
    code = (
        "import sys; from lerobot.utils.import_utils import register_third_party_plugins; "
        "register_third_party_plugins(); "  # what lerobot-rollout's main() does first
        "assert 'lerobot_curveflow' in sys.modules, 'plugin distribution not discovered'; "
        "assert not {'mujoco', 'mink'} & set(sys.modules), 'package import pulled MuJoCo/mink'; "
        "from lerobot.scripts.lerobot_rollout import rollout; "
        "sys.argv = ['lerobot-rollout', '--robot.type=kinova_gen3', '--robot.twin_realtime=false', "
        "'--robot.camera.width=64']; rollout()"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    text = out.stdout + out.stderr
    assert "invalid choice" not in text
    # Parsing got past the robot: what stops it is the missing policy.
    assert "--policy.path is required for rollout" in text, text[-2000:]


def test_twin_defaults_fill_camera_and_match_look_at():
    cfg = KinovaGen3Config()
    cam = cfg.camera
    assert cam.fx == cam.fy > 0 and cam.cx == (cam.width - 1) / 2 and cam.cy == (cam.height - 1) / 2
    tf = cam.camera_to_base_matrix()
    np.testing.assert_allclose(tf, look_at_camera_to_base(position=cam.twin_position, target=cam.twin_target))
    # The optical axis points at the target.
    z = tf[:3, 2]
    to_target = np.asarray(cam.twin_target) - tf[:3, 3]
    np.testing.assert_allclose(z, to_target / np.linalg.norm(to_target), atol=1e-12)
    spec = cam.depth_to_points_spec()
    assert spec["key"] == "observation.images.front_depth" and spec["depth_scale"] == 0.001


def test_kortex_backend_requires_calibration():
    with pytest.raises(ValueError, match="camera_to_base"):
        KinovaGen3Config(backend="kortex")
    tf = look_at_camera_to_base(position=(1.0, 0.0, 1.0), target=(0.5, 0.0, 0.0))
    cam = KinovaGen3CameraConfig(
        width=640, height=480, fx=600.0, fy=600.0, cx=319.5, cy=239.5, camera_to_base=tf.reshape(-1).tolist()
    )
    cfg = KinovaGen3Config(backend="kortex", camera=cam)
    assert cfg.camera.fx == 600.0  # given values are kept, not replaced by twin defaults
    np.testing.assert_allclose(cfg.camera.camera_to_base_matrix(), tf)


def test_bad_settings_raise():
    with pytest.raises(ValueError, match="backend"):
        KinovaGen3Config(backend="ros")
    with pytest.raises(ValueError, match="empty workspace"):
        KinovaGen3Config(workspace_min=[0.5, 0, 0], workspace_max=[0.4, 1, 1])
    for bad in (0, 50, 201):  # must be longer than the 50 ms period at 20 Hz and at most 200 ms
        with pytest.raises(ValueError, match="twist_duration_ms"):
            KinovaGen3Config(twist_duration_ms=bad)
    with pytest.raises(ValueError, match="twist_duration_ms.*period"):
        KinovaGen3Config(fps=5)  # a 200 ms period leaves no valid twist lifetime
    assert KinovaGen3Config(fps=50, twist_duration_ms=30).twist_duration_ms == 30
    for bad in (150, 2000):  # must outlast kortex_api's 150 ms KeepAlive and be at most 200 ms
        with pytest.raises(ValueError, match="connection_timeout_ms"):
            KinovaGen3Config(connection_timeout_ms=bad)
    with pytest.raises(ValueError, match="safety_event_log_size"):
        KinovaGen3Config(safety_event_log_size=0)
    with pytest.raises(ValueError, match="twin_tracking"):
        KinovaGen3Config(twin_tracking="ideal")
    cfg = KinovaGen3Config()
    cfg.camera.camera_to_base = [1.0] * 16
    with pytest.raises(ValueError, match="not a proper rotation"):
        cfg.camera.check_complete()


def test_real_robot_command_line_of_the_example_parses():
    """The flags of examples/kinova/README.md (kortex backend, calibration, RealSense camera) parse."""
    import draccus
    from lerobot.cameras.realsense import RealSenseCameraConfig

    from lerobot_curveflow.pointcloud.depth import CameraSpec

    args = [
        "--backend=kortex",
        "--camera.width=640",
        "--camera.height=480",
        "--camera.fx=385.2",
        "--camera.fy=385.2",
        "--camera.cx=320.1",
        "--camera.cy=239.6",
        "--camera.camera_to_base=[0,-0.5,0.8660254,0.0, -1,0,0,0.0, 0,-0.8660254,-0.5,0.8, 0,0,0,1]",
        "--camera.realsense.type=intelrealsense",
        "--camera.realsense.serial_number_or_name=123",
        "--camera.realsense.use_depth=true",
        "--camera.realsense.width=640",
        "--camera.realsense.height=480",
        "--camera.realsense.fps=30",
    ]
    cfg = draccus.parse(KinovaGen3Config, args=args)
    assert isinstance(cfg.camera.realsense, RealSenseCameraConfig) and cfg.camera.realsense.use_depth
    spec = CameraSpec.from_dict(cfg.camera.depth_to_points_spec())  # accepted by the depth step
    assert spec.fx == 385.2 and spec.extrinsic[2][3] == 0.8
