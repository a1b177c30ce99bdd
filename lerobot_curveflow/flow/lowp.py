"""Inference copies of the U-Net for sampling on CPUs: bfloat16 (``--policy.inference_dtype=bfloat16``) and
a frozen graph (``--policy.inference_graph=frozen``).

At B = 1 the U-Net's solver step is bound by reading its weights (the full-size 256-512-1024 U-Net holds
about 70 M parameters, ~0.27 GB in float32, read once per evaluation). bfloat16 halves that, but PyTorch's
CPU bfloat16 convolution re-packs the weights on every call and measured no faster than float32; one matrix
product over the unfolded windows (oneDNN's bfloat16 GEMM, AMX where the CPU has it) is. So the copy holds
each convolution's weight once, reshaped for that product (``MatmulConv1d``, ``MatmulConvTranspose1d``),
and every other layer cast to bfloat16. Only the solver step uses it: FiLM terms are computed in float32
and rounded to bfloat16, the ODE state stays in float32 (``CurveFlowHead.sample``).

At the benchmarks' widths (U-Net 64-128-256) the solver step is bound by the interpreter instead: ~33
convolutions, GroupNorms and Mish calls of a few microseconds' work each. ``FrozenSolverStep`` traces the
matrix-product copy (in any dtype, float32 by default) once per input shape and freezes it
(``torch.jit.freeze``: weights folded in as constants, one graph call per step). TorchScript is deprecated
from torch 2.11 on; should tracing fail (a torch without it), the step logs a warning and runs the copy
unfrozen. Numbers: results/README.md, chunk latency.
"""

from __future__ import annotations

import copy
import logging
import warnings

import torch
import torch.nn.functional as F
from torch import Tensor, nn

logger = logging.getLogger(__name__)

INFERENCE_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}
# "eager": the solver step calls the modules; "frozen": a frozen graph of the matrix-product copy (CPU only)
INFERENCE_GRAPHS = ("eager", "frozen")


def _check_plain(conv: nn.Conv1d | nn.ConvTranspose1d) -> None:
    if (
        conv.groups != 1
        or conv.dilation != (1,)
        or conv.padding_mode != "zeros"
        or isinstance(conv.padding, str)
    ):
        raise ValueError(
            f"only groups=1, dilation=1, zero numeric padding convolutions are supported, got {conv}"
        )


class MatmulConv1d(nn.Module):
    """``nn.Conv1d`` as one product over unfolded windows; (B, C_in, L) -> (B, C_out, L_out), same numbers."""

    def __init__(self, conv: nn.Conv1d, *, dtype: torch.dtype):
        super().__init__()
        _check_plain(conv)
        c_out, c_in, k = conv.weight.shape
        self.kernel_size, self.stride, self.padding = k, conv.stride[0], conv.padding[0]
        # column j * C_in + c of the weight multiplies input channel c at window offset j
        weight = conv.weight.detach().permute(0, 2, 1).reshape(c_out, k * c_in)
        self.register_buffer("weight", weight.to(dtype).contiguous())
        bias = None if conv.bias is None else conv.bias.detach().to(dtype)
        self.register_buffer("bias", bias)

    def forward(self, x: Tensor) -> Tensor:
        x = F.pad(x, (self.padding, self.padding))
        cols = x.unfold(2, self.kernel_size, self.stride)  # (B, C_in, L_out, k)
        batch, length = cols.shape[0], cols.shape[2]
        cols = cols.permute(0, 2, 3, 1).reshape(batch * length, -1)  # (B L_out, k C_in), one 2-D product
        return F.linear(cols, self.weight, self.bias).reshape(batch, length, -1).transpose(1, 2)


class MatmulConvTranspose1d(nn.Module):
    """``nn.ConvTranspose1d`` as one product and an overlap-add (``F.fold``); (B, C_in, L) -> (B, C_out, L_out)."""

    def __init__(self, conv: nn.ConvTranspose1d, *, dtype: torch.dtype):
        super().__init__()
        _check_plain(conv)
        if conv.output_padding != (0,):
            raise ValueError(f"output_padding is not supported, got {conv}")
        c_in, c_out, k = conv.weight.shape
        self.out_channels, self.kernel_size = c_out, k
        self.stride, self.padding = conv.stride[0], conv.padding[0]
        # row o * k + j: input channel c's contribution to output channel o at offset j of its window
        self.register_buffer(
            "weight", conv.weight.detach().reshape(c_in, c_out * k).t().to(dtype).contiguous()
        )
        bias = None if conv.bias is None else conv.bias.detach().to(dtype)
        self.register_buffer("bias", bias)

    def forward(self, x: Tensor) -> Tensor:
        length = x.shape[-1]
        full = (length - 1) * self.stride + self.kernel_size
        batch = x.shape[0]
        # a 2-D product: a transposed 3-D input would go through bmm, which copies the weight per call
        cols = F.linear(x.transpose(1, 2).reshape(batch * length, -1), self.weight)  # (B L, C_out k)
        cols = cols.reshape(batch, length, -1).transpose(1, 2)  # (B, C_out * k, L)
        out = F.fold(cols, output_size=(1, full), kernel_size=(1, self.kernel_size), stride=(1, self.stride))
        out = out[:, :, 0, self.padding : full - self.padding]
        return out if self.bias is None else out + self.bias[:, None]


def low_precision_copy(module: nn.Module, dtype: torch.dtype) -> nn.Module:
    """A frozen copy of ``module`` in ``dtype`` with every Conv1d / ConvTranspose1d as a matrix product."""
    for sub in module.modules():
        # a deep copy keeps instance attributes: a forward replaced by a function (e.g. a torch.compile'd
        # bound method) would run the original float32 weights on bfloat16 inputs
        shadowed = [
            name for name, v in vars(sub).items() if callable(v) and callable(getattr(type(sub), name, None))
        ]
        if shadowed:
            raise ValueError(
                f"{type(sub).__name__} has methods replaced on the instance ({shadowed}); make the "
                "low-precision copy from the plain module"
            )
    out = copy.deepcopy(module).requires_grad_(False).eval()
    for parent in list(out.modules()):
        for attr, sub in list(parent.named_children()):
            if isinstance(sub, nn.ConvTranspose1d):
                setattr(parent, attr, MatmulConvTranspose1d(sub, dtype=dtype))
            elif isinstance(sub, nn.Conv1d):
                setattr(parent, attr, MatmulConv1d(sub, dtype=dtype))
    return out.to(dtype)


class _Step(nn.Module):
    def __init__(self, unet: nn.Module):
        super().__init__()
        self.unet = unet

    def forward(self, x: Tensor, film: list[Tensor]) -> Tensor:
        return self.unet.forward_with_film(x, film)


class FrozenSolverStep(nn.Module):
    """``forward_with_film`` of a U-Net copy as frozen TorchScript graphs, one traced per input shape.

    ``unet`` is the copy to trace (``low_precision_copy``: plain matrix products trace and freeze into a
    short graph); it is neither copied nor changed. A graph holds the weights as they were when it was
    traced: the owner drops this object when they change (``CurveFlowHead._solver_network``).
    x (B, H, A), film [block] (B, 2 C_i) -> (B, H, A).
    """

    def __init__(self, unet: nn.Module):
        super().__init__()
        self.unet = unet
        self._graphs: dict[tuple, torch.jit.ScriptModule] = {}

    def forward_with_film(self, x: Tensor, film: list[Tensor]) -> Tensor:
        key = (tuple(x.shape), x.dtype, x.device, tuple(tuple(f.shape) for f in film))
        graph = self._graphs.get(key)
        if graph is None:
            self.unet.check_horizon(x.shape[1])  # checked here: inside the trace it would be a constant
            try:
                with torch.no_grad(), warnings.catch_warnings():
                    # the horizon check inside forward_with_film reads a traced size (checked above);
                    # torch 2.11 marks TorchScript deprecated (see the module docstring)
                    warnings.simplefilter("ignore", torch.jit.TracerWarning)
                    warnings.simplefilter("ignore", DeprecationWarning)
                    traced = torch.jit.trace(_Step(self.unet).eval(), (x, list(film)), check_trace=False)
                    graph = torch.jit.freeze(traced)
            except Exception as err:  # e.g. a torch without TorchScript: the copy, unfrozen
                logger.warning(
                    "curveflow: could not freeze the U-Net's solver step (%s: %s); sampling with the "
                    "unfrozen copy (the same numbers, slower)",
                    type(err).__name__,
                    err,
                )
                graph = self.unet.forward_with_film
            self._graphs[key] = graph
        return graph(x, list(film))
