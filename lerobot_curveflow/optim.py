"""The training preset's optimiser: LeRobot's AdamW with PyTorch's fused kernel (``--policy.optimizer_fused``).

``torch.optim.AdamW`` picks its multi-tensor path only for CUDA parameters; on a CPU it loops over the
parameters in Python (180 tensors for the main job: ~21 ms of a ~140 ms training step on 2 cores). The fused
kernel does the same update in one pass (~8 ms; the step: 0.142 -> 0.132 s), equal up to floating-point
rounding. The preset asks for it on CPU only; on CUDA PyTorch's multi-tensor default is kept (untested here).

``fused`` is saved with the optimiser state (LeRobot's ``train_config.json`` and torch's param groups) and is
fixed for the life of a run: ``--resume`` keeps the saved value, and loading a saved state into an optimiser
with another ``fused`` value fails in LeRobot's state loader (it checks the saved types).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from lerobot.optim import AdamWConfig
from lerobot.optim.optimizers import OptimizerConfig, OptimizerParams

__all__ = ["FusedAdamWConfig"]


@OptimizerConfig.register_subclass("curveflow_adamw")
@dataclass
class FusedAdamWConfig(AdamWConfig):
    """``AdamWConfig`` plus ``fused``: True, the fused kernel; None or False, PyTorch's default path."""

    fused: bool | None = True

    def build(self, params: OptimizerParams) -> torch.optim.Optimizer:
        # fused=False would also switch off the multi-tensor default on CUDA; None leaves PyTorch's choice.
        if self.fused is False:
            return replace(self, fused=None).build(params)
        return super().build(params)  # LeRobot's: every field but grad_clip_norm to torch.optim.AdamW
