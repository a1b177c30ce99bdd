"""The training preset's optimiser: LeRobot's AdamW with PyTorch's fused kernel (``--policy.optimizer_fused``).

``torch.optim.AdamW`` picks its multi-tensor path only for CUDA parameters; on a CPU it loops over the
parameters in Python (~180 tensors for the main job: ~21 ms of a ~140 ms training step on 2 cores). The fused
kernel (CPU and CUDA) does the same update in one pass (~8 ms), equal up to floating-point rounding. The
state dict is the one of the plain AdamW, so checkpoints resume either way.
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.optim import AdamWConfig
from lerobot.optim.optimizers import OptimizerConfig

__all__ = ["FusedAdamWConfig"]


@OptimizerConfig.register_subclass("curveflow_adamw")
@dataclass
class FusedAdamWConfig(AdamWConfig):
    """``AdamWConfig`` plus ``fused`` (None: PyTorch's choice, the for-loop on CPU), passed to ``torch.optim.AdamW``."""

    fused: bool | None = True
