"""The twin's camera agrees with the config's intrinsics/extrinsic (through the depth-to-points maths)."""

import numpy as np
import pytest
import torch

from lerobot_curveflow.pointcloud.depth import CameraSpec, backproject
from lerobot_curveflow.robots.kinova_gen3.config_kinova_gen3 import KinovaGen3Config
from lerobot_curveflow.robots.kinova_gen3.twin import KinovaTwin
from lerobot_curveflow.robots.kinova_gen3.twin_model import PART_HALF


def test_depth_backprojects_onto_table_and_part(robot):
    twin = robot.backend
    obs = robot.get_observation()
    spec = CameraSpec.from_dict(robot.depth_to_points_camera_spec())
    depth = torch.from_numpy(obs["front_depth"][..., 0].astype(np.int32))[None]
    pts, valid = backproject(depth=depth, camera=spec)
    pts, valid = pts[0].numpy(), valid[0].numpy()
    assert valid.mean() > 0.5  # the top rows see past the floor (beyond max_depth -> 0 = invalid)
    # Table pixels: points around the part (but not on it) lie on z = 0 within depth quantisation.
    part_pos, _ = twin.part_pose()
    near = valid & (np.linalg.norm(pts[:, :2] - part_pos[:2], axis=1) < 0.08)
    on_part = near & (pts[:, 2] > 0.01)
    on_table = near & (np.linalg.norm(pts[:, :2] - part_pos[:2], axis=1) > 0.045)
    assert on_table.sum() > 10 and on_part.sum() > 3
    assert np.abs(pts[on_table, 2]).max() < 0.004
    # The part's visible surface: its top face sits at 2 * PART_HALF.
    assert abs(pts[on_part, 2].max() - 2 * PART_HALF) < 0.004
    assert np.linalg.norm(pts[on_part, :2].mean(0) - part_pos[:2]) < 0.02


def test_camera_pose_in_model_matches_config(robot):
    twin = robot.backend
    cam = twin.model.camera(robot.config.camera.name)
    tf = robot.config.camera.camera_to_base_matrix()
    mj_rot = twin.data.cam_xmat[cam.id].reshape(3, 3)
    np.testing.assert_allclose(twin.data.cam_xpos[cam.id], tf[:3, 3], atol=1e-9)
    np.testing.assert_allclose(mj_rot @ np.diag([1.0, -1.0, -1.0]), tf[:3, :3], atol=1e-6)


def test_ik_reaches_and_respects_joint_limits(robot):
    twin = robot.backend
    ik = twin.ik
    rng = np.random.default_rng(0)
    lo, hi = ik.model.jnt_range[:, 0], ik.model.jnt_range[:, 1]
    for _ in range(5):
        q = twin.ready_joints + rng.uniform(-0.3, 0.3, size=7)
        ik.configuration.update(q)
        tf = ik.configuration.get_transform_frame_to_world("pinch", "site")
        sol = ik.solve(
            q_start=twin.ready_joints, position=tf.translation(), rotation=tf.rotation().as_matrix()
        )
        assert np.all(sol >= lo - 1e-6) and np.all(sol <= hi + 1e-6)
        ik.configuration.update(sol)
        got = ik.configuration.get_transform_frame_to_world("pinch", "site")
        assert np.linalg.norm(got.translation() - tf.translation()) < 1e-3


def test_stepping_is_declared_on_the_simulated_backend_interface(robot):
    """The adapter steps a synchronous twin through SimulatedArmBackend, never through the generic ArmBackend."""
    import pytest

    from lerobot_curveflow.robots.kinova_gen3.backend import ArmBackend, SimulatedArmBackend

    assert not hasattr(ArmBackend, "step_period") and not hasattr(ArmBackend, "sim_time")
    assert isinstance(robot.backend, SimulatedArmBackend)
    assert {"step_period", "sim_time"} <= SimulatedArmBackend.__abstractmethods__

    class Incomplete(SimulatedArmBackend):  # a simulated backend must say how a period passes
        connect = read_state = read_camera = command_pose = move_joints = stop = clear_fault = close = None

        @property
        def sim_time(self) -> float:
            return 0.0

    with pytest.raises(TypeError, match="step_period"):
        Incomplete()
    t0 = robot.backend.sim_time
    robot.advance_twin(3)
    assert robot.backend.sim_time == pytest.approx(t0 + 3 * robot.backend.period_s)


def _ramp_lag(
    tracking: str, *, speed: float = 0.15, periods: int = 60
) -> tuple[float, float, KinovaGen3Config]:
    """Steady distance (m) from a target moving at ``speed`` to the measured tool (after each period), and the
    distance left 40 periods after the target stops."""
    cfg = KinovaGen3Config(backend="twin", twin_realtime=False, twin_tracking=tracking)
    twin = KinovaTwin(cfg)
    twin.connect()
    p0, r0 = twin.measured_pose()
    lags = []
    for k in range(periods):
        target = p0 + np.array([0.0, speed * cfg.period_s * (k + 1), 0.0])
        twin.command_pose(position=target, rotation=r0, gripper=1.0, max_speed=0.25, max_angular_speed=1.5)
        twin.step_period()
        lags.append(np.linalg.norm(target - twin.measured_pose()[0]))
    twin.advance(40)
    left = float(np.linalg.norm(target - twin.measured_pose()[0]))
    twin.close()
    return float(np.mean(lags[periods // 2 :])), left, cfg


def test_twin_lags_like_the_kortex_twist_servo():
    """Default tracking: each period the tool moves by the Kortex backend's twist (gain * error from the
    measured pose) times the period, so behind a ramp it settles where gain * error = speed, sampled once per
    period: error (speed / gain) when the twist is computed, one period's travel less just after it."""
    speed = 0.15
    lag, left, cfg = _ramp_lag("twist", speed=speed)
    expected = speed / cfg.servo_gain - speed * cfg.period_s  # 3.75 cm - 0.75 cm at gain 4/s, 20 Hz
    assert abs(lag - expected) < 0.003, (lag, expected)
    assert left < 1e-3  # no steady offset once the target stops
    exact_lag, exact_left, _ = _ramp_lag("exact", speed=speed)
    assert exact_lag < 0.01 and exact_left < 1e-3  # the lag-free model, for comparison


def test_a_blocked_tool_does_not_wind_the_setpoint_up():
    """Pressing the closed gripper onto the part with the target at the workspace floor: the twist setpoint
    stays in the workspace box and at most MAX_SETPOINT_LEAD_M ahead of the measured tool."""
    from lerobot_curveflow.robots.kinova_gen3.twin import MAX_SETPOINT_LEAD_M

    cfg = KinovaGen3Config(backend="twin", twin_realtime=False)
    twin = KinovaTwin(cfg)
    twin.connect()
    twin.reset(seed=3)
    p0, r0 = twin.measured_pose()
    part, _ = twin.part_pose()
    floor = np.array([part[0], part[1], cfg.workspace_min[2]])
    leads = []
    for k in range(120):
        target = p0 + min(1.0, (k + 1) / 40) * (floor - p0)
        twin.command_pose(position=target, rotation=r0, gripper=0.0, max_speed=0.25, max_angular_speed=1.5)
        twin.step_period()
        measured, _ = twin.measured_pose()
        assert twin._servo_pos[2] >= cfg.workspace_min[2] - 1e-9
        leads.append(float(np.linalg.norm(twin._servo_pos - measured)))
    assert max(leads[60:]) <= MAX_SETPOINT_LEAD_M + 1e-9
    twin.close()


def test_placement_error_is_the_offset_and_the_folded_yaw(make_twin_robot):
    import mujoco

    from lerobot_curveflow.robots.kinova_gen3.tasks.base import quat_yaw

    twin = make_twin_robot(task="battery_slot").backend
    twin.reset(seed=3)
    target, target_yaw = twin.target_pose()
    q = twin._object_q[twin.layout.object]
    # the block 3 mm and 4 mm off the slot's centre, turned 180 + 10 deg: the same block seen 10 deg off
    twin.data.qpos[q : q + 3] = [target[0] + 0.003, target[1] - 0.004, 0.2]
    twin.data.qpos[q + 3 : q + 7] = quat_yaw(target_yaw + np.pi + np.radians(10.0))
    mujoco.mj_forward(twin.model, twin.data)
    err = twin.placement_error()
    assert err["offset_mm"] == pytest.approx(5.0, abs=1e-6)
    assert err["yaw_error_deg"] == pytest.approx(10.0, abs=1e-6)
    shapes = make_twin_robot(task="sort_shapes").backend
    shapes.reset(seed=3)
    assert shapes.placement_error()["yaw_error_deg"] is None  # a bin does not care how the part is turned
    ring = make_twin_robot(task="ring_peg").backend
    ring.reset(seed=3)
    assert ring.placement_error()["yaw_error_deg"] is None  # a round ring has no yaw to be off by
    assert ring.placement_error()["offset_mm"] > 10.0  # it starts away from the peg
