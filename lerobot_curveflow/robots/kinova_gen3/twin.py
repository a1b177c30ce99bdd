"""MuJoCo twin of the Kinova Gen3 behind the same backend interface as the real arm.

Motion model: every control period the servo setpoint moves by the twist the Kortex backend sends for
the latest safe target (``servo_gain`` times the pose error from the measured pose, saturated at the speed
limits; ``twin_tracking="twist"``, the default, so that twin demonstrations have the real arm's lag) or
straight towards the target by at most ``max_speed * dt`` (and the angular limit; ``"exact"``); inverse
kinematics (mink, differential IK with joint limits) turns that setpoint into joint
targets, and joint position actuators track them over the physics substeps (bodies gravity-compensated).
``stop()`` freezes the setpoint at the measured pose; ``halt()`` (the supervisor's stop, from its own
thread) holds the setpoint at once and freezes it at the measured pose at the start of the next period.
Faults and connection loss can be injected.
"""

from __future__ import annotations

import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mink
import mujoco
import numpy as np

from .backend import ArmConnectionError, ArmFaultError, ArmState, SimulatedArmBackend
from .config_kinova_gen3 import KinovaGen3Config
from .safety import axis_angle_matrix, cartesian_servo_twist, limit_position_step, limit_rotation_step
from .tasks import SceneState, TaskLayout, get_task
from .tasks.base import fold_yaw, quat_yaw
from .twin_model import (
    FINGER_JOINTS,
    FINGER_TRAVEL,
    JOINT_NAMES,
    TCP_SITE,
    arm_xml,
    scene_xml,
)

# Tool pointing straight down, fingers closing along the base y axis.
DOWN_ROTATION = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
# Joint angles (deg) of the twin's start pose: TCP at (0.45, 0, 0.30) pointing down with DOWN_ROTATION
# (a coarse FK grid search over joints 2, 4, 6, refined with the IK below).
READY_JOINTS_DEG = (0.149, 20.745, 180.032, -86.049, -0.012, -73.205, 0.183)
MAX_CATCH_UP_PERIODS = 5
# How far the "twist" setpoint may lead the measured tool (m): about twice the actuators' own lag at the
# 0.25 m/s speed limit (9 mm measured at 0.15 m/s).
MAX_SETPOINT_LEAD_M = 0.03


class InverseKinematics:
    """Differential IK (mink 1.3) of the TCP site on the arm-only model, joint limits enforced."""

    def __init__(self, *, posture: np.ndarray, iterations: int = 15):
        self.model = mujoco.MjModel.from_xml_string(arm_xml())
        self.configuration = mink.Configuration(self.model)
        self.frame = mink.FrameTask(
            TCP_SITE, "site", position_cost=1.0, orientation_cost=0.3, lm_damping=1e-4
        )
        self.posture = mink.PostureTask(self.model, cost=1e-3)
        self.posture.set_target(np.asarray(posture, dtype=np.float64))
        self.limits = [mink.ConfigurationLimit(self.model)]
        self.iterations = iterations
        self._fk_data: mujoco.MjData | None = None
        self._site = self.model.site(TCP_SITE).id

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The TCP's position (3,) and rotation (3, 3) in the base frame at joint angles ``q`` (7,) (rad)."""
        if self._fk_data is None:
            self._fk_data = mujoco.MjData(self.model)
        self._fk_data.qpos[:] = np.asarray(q, dtype=np.float64)
        mujoco.mj_kinematics(self.model, self._fk_data)
        site = self._site
        return self._fk_data.site_xpos[site].copy(), self._fk_data.site_xmat[site].reshape(3, 3).copy()

    def solve(self, *, q_start: np.ndarray, position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
        """Joint angles (7,) that put the TCP at ``position`` (3,) with ``rotation`` (3, 3)."""
        self.configuration.update(np.asarray(q_start, dtype=np.float64))
        target = mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(rotation), position)
        self.frame.set_target(target)
        dt = 0.1
        for _ in range(self.iterations):
            err = self.frame.compute_error(self.configuration)
            if np.linalg.norm(err[:3]) < 2e-5 and np.linalg.norm(err[3:]) < 2e-4:
                break
            vel = mink.solve_ik(
                self.configuration, [self.frame, self.posture], dt, "daqp", damping=1e-4, limits=self.limits
            )
            self.configuration.integrate_inplace(vel, dt)
        return self.configuration.q.copy()


class KinovaTwin(SimulatedArmBackend):
    """The simulated Gen3 with its depth camera and one task (``config.task``, ``config.task_split``)."""

    def __init__(self, config: KinovaGen3Config):
        self.config = config
        self.task = get_task(config.task)
        self.split = config.task_split
        cam = config.camera
        self.model = mujoco.MjModel.from_xml_string(
            scene_xml(
                camera_to_base=cam.camera_to_base_matrix(),
                camera_name=cam.name,
                fovy_deg=cam.twin_fovy_deg,
                width=cam.width,
                height=cam.height,
                timestep=config.twin_timestep,
                objects_xml=self.task.objects_xml(split=self.split),
            )
        )
        self.data = mujoco.MjData(self.model)
        self.substeps = max(1, round(config.period_s / self.model.opt.timestep))
        self.period_s = self.substeps * self.model.opt.timestep
        self._qadr = np.array([self.model.joint(n).qposadr[0] for n in JOINT_NAMES])
        self._dadr = np.array([self.model.joint(n).dofadr[0] for n in JOINT_NAMES])
        self._fadr = np.array([self.model.joint(n).qposadr[0] for n in FINGER_JOINTS])
        self._act = np.array([self.model.actuator(f"act_{n}").id for n in JOINT_NAMES])
        self._fact = np.array([self.model.actuator(f"act_{n}").id for n in FINGER_JOINTS])
        self._site = self.model.site(TCP_SITE).id
        self._object_q = {
            v.name: self.model.joint(f"{v.name}_free").qposadr[0] for v in self.task.objects(split=self.split)
        }
        self._object_body = {
            v.name: int(self.model.jnt_bodyid[self.model.joint(f"{v.name}_free").id])
            for v in self.task.objects(split=self.split)
        }
        self._finger_bodies = frozenset(self.model.body(f"finger_{s}_link").id for s in ("left", "right"))
        self._fixture_ids = {f.name: self.model.body(f.name).id for f in self.task.fixtures(split=self.split)}
        self._fixture_parked = {n: self.model.body_pos[i].copy() for n, i in self._fixture_ids.items()}
        self.ready_joints = np.radians(READY_JOINTS_DEG)
        self.ik = InverseKinematics(posture=self.ready_joints)
        self.rng = np.random.default_rng(config.twin_seed)
        self.renderer: mujoco.Renderer | None = None
        self.connected = False
        self.fault: str | None = None
        self.connection_lost = False
        self.camera_blind = False
        self.stopped = True
        self._halt_pending = False
        self.layout: TaskLayout | None = None
        self._target_pos = np.zeros(3)
        self._target_rot = np.eye(3)
        self._servo_pos = np.zeros(3)
        self._servo_rot = np.eye(3)
        self._max_speed = config.max_ee_speed_m_s
        self._max_ang = np.radians(config.max_ee_angular_speed_deg_s)
        self._q_set = self.ready_joints.copy()
        self._wall0 = 0.0
        self._periods_done = 0
        self.reset()

    # --- task / episode ---
    def reset(self, *, seed: int | None = None, layout: TaskLayout | None = None) -> TaskLayout:
        """Arm at the ready pose, gripper open, a new random (or given) layout of the task; clock restarted.

        ``layout``: a ``TaskLayout`` (the sorting task: its ``SortLayout``) naming objects of this scene.
        """
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        mujoco.mj_resetData(self.model, self.data)  # every object back to its parked pose
        self.layout = layout if layout is not None else self.task.sample_layout(self.rng, split=self.split)
        placed = {self.layout.target: (self.layout.target_position, self.layout.target_yaw)}
        placed.update(self.layout.fixtures)
        for name, body in self._fixture_ids.items():
            pos, yaw = placed.get(name, (self._fixture_parked[name], 0.0))
            self.model.body_pos[body] = pos
            self.model.body_quat[body] = quat_yaw(yaw)
        q = self._object_q[self.layout.object]
        self.data.qpos[q : q + 3] = self.layout.object_position
        self.data.qpos[q + 3 : q + 7] = quat_yaw(self.layout.object_yaw)
        self._set_joints(self.ready_joints)
        self.data.qpos[self._fadr] = FINGER_TRAVEL
        self.data.ctrl[self._fact] = FINGER_TRAVEL
        mujoco.mj_forward(self.model, self.data)
        self.stop()
        self._wall0 = time.monotonic()
        self._periods_done = 0
        return self.layout

    def _set_joints(self, q: np.ndarray) -> None:
        self.data.qpos[self._qadr] = q
        self.data.qvel[self._dadr] = 0.0
        self.data.ctrl[self._act] = q
        self._q_set = np.array(q, dtype=np.float64)

    def part_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The episode's object (the part): centre (3,) and rotation (3, 3) in the base frame."""
        q = self._object_q[self.layout.object]
        pos = self.data.qpos[q : q + 3].copy()
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, self.data.qpos[q + 3 : q + 7])
        return pos, rot.reshape(3, 3)

    object_pose = part_pose

    def target_pose(self) -> tuple[np.ndarray, float]:
        """The episode's target fixture (the bin, peg, slot, container): position (3,) and yaw (rad)."""
        body = self._fixture_ids[self.layout.target]
        w, _, _, z = self.model.body_quat[body]
        return self.model.body_pos[body].copy(), float(2 * np.arctan2(z, w))

    def privileged_state(self) -> np.ndarray:
        """(8,) float32 (``schema.ENV_STATE_KEYS``): the object's position (3,) and yaw (rad), the target
        fixture's position (3,) and yaw; the simulator's, not the camera's."""
        pos, rot = self.part_pose()
        target, target_yaw = self.target_pose()
        yaw = float(np.arctan2(rot[1, 0], rot[0, 0]))
        return np.array([*pos, yaw, *target, target_yaw], dtype=np.float32)

    def placement_error(self) -> dict[str, float | None]:
        """How far the object is from its target fixture now: ``offset_mm``, the horizontal distance between
        their centres, and ``yaw_error_deg``, the object's yaw against the fixture's folded by the object's
        symmetry, only on the tasks whose success tests the yaw (``orientation_matters``; None on the others
        and for a round object). What a failed trial's end says about why it failed."""
        pos, rot = self.part_pose()
        target, target_yaw = self.target_pose()
        period = self.task.variant(self.layout.object, split=self.split).symmetry
        yaw = float(np.arctan2(rot[1, 0], rot[0, 0]))
        yaw_error = None
        if self.task.orientation_matters and period > 0:
            yaw_error = abs(float(np.degrees(fold_yaw(yaw - target_yaw, period))))
        return {"offset_mm": float(1000.0 * np.linalg.norm(pos[:2] - target[:2])), "yaw_error_deg": yaw_error}

    def bin_position(self) -> np.ndarray:
        """The target fixture's position (3,)."""
        return self.target_pose()[0]

    def scene_state(self) -> SceneState:
        """What the task's success predicate reads."""
        pos, rot = self.part_pose()
        target, yaw = self.target_pose()
        return SceneState(
            object_position=pos,
            object_rotation=rot,
            target_position=target,
            target_yaw=yaw,
            layout=self.layout,
        )

    def object_held(self) -> bool:
        """Whether a finger of the gripper touches the episode's object (a MuJoCo contact)."""
        obj = self._object_body[self.layout.object]
        body = self.model.geom_bodyid
        for c in self.data.contact[: self.data.ncon]:
            pair = {int(body[c.geom1]), int(body[c.geom2])}
            if obj in pair and pair & self._finger_bodies:
                return True
        return False

    def is_success(self) -> bool:
        """The task's test on the scene, once the gripper has let the object go (an object pushed into its
        target and still held does not count)."""
        return self.task.is_success(self.scene_state()) and not self.object_held()

    @property
    def sim_time(self) -> float:
        return float(self.data.time)

    # --- backend interface ---
    def connect(self) -> None:
        if self.connection_lost:
            raise ArmConnectionError("twin: connection is marked lost (call restore_connection())")
        self.connected = True

    def _check(self) -> None:
        if self.connection_lost:
            raise ArmConnectionError("twin: connection to the arm lost (injected)")
        if not self.connected:
            raise ArmConnectionError("twin: not connected")
        if self.fault is not None:
            raise ArmFaultError(f"twin: arm in fault: {self.fault}")

    def measured_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.data.site_xpos[self._site].copy(), self.data.site_xmat[self._site].reshape(3, 3).copy()

    def read_state(self) -> ArmState:
        self._check()
        pos, rot = self.measured_pose()
        opening = float(np.sum(self.data.qpos[self._fadr]) / (2 * FINGER_TRAVEL))
        return ArmState(joints=self.data.qpos[self._qadr].copy(), position=pos, rotation=rot, gripper=opening)

    def read_camera(self, *, rgb: bool = True) -> tuple[np.ndarray | None, np.ndarray]:
        self._check()
        cam = self.config.camera
        if self.renderer is None:
            self.renderer = mujoco.Renderer(self.model, cam.height, cam.width)
        r = self.renderer
        image = None
        if rgb:
            r.update_scene(self.data, camera=cam.name)
            image = r.render().copy()
        r.enable_depth_rendering()
        r.update_scene(self.data, camera=cam.name)
        depth_m = r.render().copy()
        r.disable_depth_rendering()
        depth_m[(depth_m >= cam.max_depth_m) | ~np.isfinite(depth_m)] = 0.0
        depth = np.round(depth_m / cam.depth_scale)
        depth = np.clip(depth, 0, np.iinfo(np.uint16).max).astype(np.uint16)[..., None]
        if self.camera_blind:  # covered lens: black image, no valid depth pixel
            image = None if image is None else np.zeros_like(image)
            depth = np.zeros_like(depth)
        return image, depth

    def command_pose(
        self,
        *,
        position: np.ndarray,
        rotation: np.ndarray,
        gripper: float,
        max_speed: float,
        max_angular_speed: float,
    ) -> None:
        self._check()
        self._target_pos = np.array(position, dtype=np.float64)
        self._target_rot = np.array(rotation, dtype=np.float64)
        self._max_speed = max_speed
        self._max_ang = max_angular_speed
        self.data.ctrl[self._fact] = float(np.clip(gripper, 0.0, 1.0)) * FINGER_TRAVEL
        self._halt_pending = False  # a command after a halt replaces it
        self.stopped = False

    def move_joints(self, joints: np.ndarray) -> None:
        self._check()
        self._set_joints(np.asarray(joints, dtype=np.float64))
        mujoco.mj_forward(self.model, self.data)
        self.stop()

    def stop(self) -> None:
        """Freeze the servo at the measured pose and the joint targets at the measured joints."""
        pos, rot = self.measured_pose()
        self._target_pos, self._target_rot = pos, rot
        self._servo_pos, self._servo_rot = pos.copy(), rot.copy()
        self._q_set = self.data.qpos[self._qadr].copy()
        self.data.ctrl[self._act] = self._q_set
        self.stopped = True
        self._halt_pending = False

    def halt(self) -> None:
        """Stop from another thread without touching the simulation: the servo setpoint holds now and the
        next period (in the thread that steps the simulation) freezes it at the measured pose."""
        self.stopped = True
        self._halt_pending = True

    def clear_fault(self) -> None:
        if self.connection_lost:
            raise ArmConnectionError("twin: cannot clear a fault without a connection")
        self.fault = None

    def close(self) -> None:
        self.stop()
        self.connected = False
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None

    def tick(self) -> None:
        """Real-time mode: advance the simulation to the wall clock (at most a few periods at once)."""
        if not self.config.twin_realtime or not self.connected or self.connection_lost:
            return
        due = int((time.monotonic() - self._wall0) / self.period_s) - self._periods_done
        if due > MAX_CATCH_UP_PERIODS:  # the process stalled: do not replay the backlog
            self._periods_done += due - MAX_CATCH_UP_PERIODS
            due = MAX_CATCH_UP_PERIODS
        for _ in range(max(0, due)):
            self.step_period()

    # --- simulation ---
    def step_period(self) -> None:
        """One control period: move the servo setpoint, solve IK, track it over the substeps."""
        self._periods_done += 1
        if self._halt_pending:
            self.stop()
        q_prev = self._q_set.copy()
        if not self.stopped:
            if self.config.twin_tracking == "twist":
                # The Kortex backend's twist (from the measured pose), integrated over one period into the
                # setpoint, as the arm's own controller integrates a twist command.
                pos, rot = self.measured_pose()
                v, w = cartesian_servo_twist(
                    position=pos,
                    rotation=rot,
                    target_position=self._target_pos,
                    target_rotation=self._target_rot,
                    gain=self.config.servo_gain,
                    max_speed=self._max_speed,
                    max_angular_speed=self._max_ang,
                )
                servo = self._servo_pos + v * self.period_s
                # A blocked tool (contact) must not wind the setpoint up past the target or out of the box:
                # it leads the measured tool by at most MAX_SETPOINT_LEAD_M and stays in the workspace.
                lead = servo - pos
                n = float(np.linalg.norm(lead))
                if n > MAX_SETPOINT_LEAD_M:
                    servo = pos + lead * (MAX_SETPOINT_LEAD_M / n)
                self._servo_pos = np.clip(servo, self.config.workspace_min, self.config.workspace_max)
                angle = float(np.linalg.norm(w)) * self.period_s
                if angle > 0.0:
                    self._servo_rot = axis_angle_matrix(w, angle) @ self._servo_rot
            else:
                self._servo_pos, _ = limit_position_step(
                    self._target_pos, self._servo_pos, max_step=self._max_speed * self.period_s
                )
                self._servo_rot, _ = limit_rotation_step(
                    self._target_rot, self._servo_rot, max_angle=self._max_ang * self.period_s
                )
            # Re-orthonormalise against drift of repeated products.
            u, _, vt = np.linalg.svd(self._servo_rot)
            self._servo_rot = u @ vt
            self._q_set = self.ik.solve(q_start=q_prev, position=self._servo_pos, rotation=self._servo_rot)
        if self.fault is not None or self.connection_lost:
            # A faulted arm (or one whose session dropped) brakes where it is.
            self.stop()
            q_prev = self._q_set.copy()
        for k in range(1, self.substeps + 1):
            self.data.ctrl[self._act] = q_prev + (self._q_set - q_prev) * (k / self.substeps)
            mujoco.mj_step(self.model, self.data)

    def advance(self, periods: int) -> None:
        """Simulate ``periods`` control periods with the current target (tests, collector)."""
        for _ in range(periods):
            self.step_period()

    def ee_speed(self) -> float:
        """Linear speed (m/s) of the TCP."""
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_SITE, self._site, vel, 0)
        return float(np.linalg.norm(vel[3:]))

    # --- failure injection (tests) ---
    def inject_fault(self, message: str) -> None:
        self.fault = message

    def inject_connection_loss(self) -> None:
        self.connection_lost = True

    def restore_connection(self) -> None:
        self.connection_lost = False

    def blind_camera(self, blind: bool = True) -> None:
        """Cover the camera (True) or uncover it: every frame meanwhile has no valid depth."""
        self.camera_blind = bool(blind)


__all__ = ["DOWN_ROTATION", "InverseKinematics", "KinovaTwin", "axis_angle_matrix"]
