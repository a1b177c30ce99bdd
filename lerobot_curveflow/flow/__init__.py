"""Curvature-guided flow-matching action head (paper Sec. IV-C, eqs. 20-25).

Modules: ``schedule`` (learnable a(t), b(t), eq. 21), ``curvature`` (eqs. 22-23), ``path`` (eq. 20, the
eq. 24 target, training times), ``solver`` (Euler/midpoint/Heun/RK4 from t = 1 to 0), ``unet`` (1-D
conditional U-Net velocity network), ``head`` (``CurveFlowHead``). The 2-D demonstration of the head is
``examples/flow_2d_demo.py``.
"""

from lerobot_curveflow.flow.curvature import curvature, curvature_profile, curvature_regulariser
from lerobot_curveflow.flow.head import CurveFlowHead
from lerobot_curveflow.flow.path import interpolate, sample_time, target_velocity
from lerobot_curveflow.flow.schedule import CurvedSchedule, ScheduleValues, make_schedule
from lerobot_curveflow.flow.solver import EVALUATIONS_PER_STEP, evaluation_times, integrate
from lerobot_curveflow.flow.unet import ConditionalUnet1d

__all__ = [
    "EVALUATIONS_PER_STEP",
    "ConditionalUnet1d",
    "CurveFlowHead",
    "CurvedSchedule",
    "ScheduleValues",
    "curvature",
    "curvature_profile",
    "curvature_regulariser",
    "evaluation_times",
    "integrate",
    "interpolate",
    "make_schedule",
    "sample_time",
    "target_velocity",
]
