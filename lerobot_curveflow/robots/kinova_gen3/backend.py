"""What the Kinova Gen3 adapter needs from an arm backend (real Kortex arm or MuJoCo twin)."""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np


class KinovaGen3Error(RuntimeError):
    """The arm stopped because of a fault or a lost connection; the message says what to do."""


class ArmFaultError(KinovaGen3Error):
    """The arm reports a fault (it stops itself); it must be cleared before moving again."""


class ArmConnectionError(KinovaGen3Error):
    """The session with the arm was lost or could not be opened."""


@dataclass
class ArmState:
    """Measured state, base frame: joints (7,) rad, tool centre point (3,) m, rotation (3, 3), opening."""

    joints: np.ndarray
    position: np.ndarray
    rotation: np.ndarray
    gripper: float  # opening fraction, 1 = fully open


class ArmBackend(abc.ABC):
    """One arm behind the adapter. Methods raise :class:`KinovaGen3Error` subclasses on faults."""

    @abc.abstractmethod
    def connect(self) -> None: ...

    @abc.abstractmethod
    def read_state(self) -> ArmState: ...

    @abc.abstractmethod
    def read_camera(self, *, rgb: bool = True) -> tuple[np.ndarray | None, np.ndarray]:
        """RGB uint8 (H, W, 3) (None when ``rgb`` is False: not read or rendered) and depth uint16 (H, W, 1)
        in ``depth_scale`` units (0 = invalid)."""

    @abc.abstractmethod
    def command_pose(
        self,
        *,
        position: np.ndarray,
        rotation: np.ndarray,
        gripper: float,
        max_speed: float,
        max_angular_speed: float,
    ) -> None:
        """Start moving the tool towards the pose (speed-limited) and the gripper to ``gripper``."""

    @abc.abstractmethod
    def move_joints(self, joints: np.ndarray) -> None:
        """Blocking move to joint angles (7,) rad (home/reset)."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop the arm where it is, best effort: never raises."""

    def halt(self) -> None:
        """Stop the arm from any thread, also while another thread is inside a call of this backend (the
        supervisor calls it, without the adapter's lock, when a deadline passed). Never raises."""
        self.stop()

    def enforce_deadline(self) -> str | None:
        """Stop the arm (``halt``) when the backend's own command deadline passed; what happened, or None.

        Called from the supervisor thread without the adapter's lock. The default has no deadline."""
        return None

    @abc.abstractmethod
    def clear_fault(self) -> None: ...

    @abc.abstractmethod
    def close(self) -> None:
        """Stop and release the session (idempotent)."""

    def tick(self) -> None:  # noqa: B027 (optional hook)
        """Called under the adapter's lock by its supervisor every period and before every observation and
        command (Kortex re-sends the servo twist here, the real-time twin advances its clock)."""


class SimulatedArmBackend(ArmBackend):
    """A simulated arm whose clock is simulation time. In synchronous mode (``twin_realtime=False``) the
    adapter makes one control period pass per command (and on ``advance_twin``) with :meth:`step_period`."""

    @property
    @abc.abstractmethod
    def sim_time(self) -> float:
        """Simulated time (s) since the simulation started."""

    @abc.abstractmethod
    def step_period(self) -> None:
        """Simulate one control period towards the current target."""
