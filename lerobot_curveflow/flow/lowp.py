"""Inference copies of the U-Net for sampling on CPUs: bfloat16 (``--policy.inference_dtype=bfloat16``) and
a traced graph (``--policy.inference_graph=traced``).

At B = 1 the U-Net's solver step is bound by reading its weights (the full-size 256-512-1024 U-Net holds
about 70 M parameters, ~0.27 GB in float32, read once per evaluation). bfloat16 halves that, but PyTorch's
CPU bfloat16 convolution re-packs the weights on every call and measured no faster than float32; one matrix
product over the unfolded windows (oneDNN's bfloat16 GEMM, AMX where the CPU has it) is. So the copy holds
each convolution's weight once, reshaped for that product (``MatmulConv1d``, ``MatmulConvTranspose1d``),
and every other layer cast to bfloat16. Only the solver step uses it: FiLM terms are computed in float32
and rounded to bfloat16, the ODE state stays in float32 (``CurveFlowHead.sample``).

At the benchmarks' widths (U-Net 64-128-256) the solver step is bound by the interpreter instead: ~33
convolutions, GroupNorms and Mish calls of a few microseconds' work each. ``TracedSolverStep`` runs the
matrix-product copy (in any dtype, float32 by default) as a TorchScript graph traced once per input shape:
one graph call per step. The graph reads the copy's tensors, so new weights are copied into them in place
(``refresh``) and nothing is traced again (each trace keeps ~9 MB in TorchScript's process-wide registry for
good, so at most ``MAX_TRACED_SHAPES`` are traced); the copy is a second set of the U-Net's weights.
TorchScript is deprecated (torch 2.11 warns on tracing, and says it may break on Python 3.14+); should
tracing fail, the step logs a warning and runs the copy untraced (the same numbers). Numbers:
results/README.md, chunk latency.
"""

from __future__ import annotations

import copy
import logging
import warnings
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

logger = logging.getLogger(__name__)

INFERENCE_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}
# "eager": the solver step calls the modules; "traced": a traced graph of the matrix-product copy (CPU only)
INFERENCE_GRAPHS = ("eager", "traced")
MAX_TRACED_SHAPES = 8  # graphs per copy (one per batch size seen); further shapes run untraced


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
    """A copy of ``module`` in ``dtype`` (eval mode, no gradients) with every Conv1d / ConvTranspose1d as a
    matrix product."""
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


def _tensors(module: nn.Module) -> dict[str, Tensor]:
    """Every parameter and buffer by name, the non-persistent buffers (not in ``state_dict``) included."""
    return {**dict(module.named_parameters()), **dict(module.named_buffers())}


class _Step(nn.Module):
    """The module ``torch.jit.trace`` takes: ``forward`` is the U-Net's solver step."""

    def __init__(self, unet: nn.Module):
        super().__init__()
        self.unet = unet

    def forward(self, x: Tensor, film: list[Tensor]) -> Tensor:
        return self.unet.forward_with_film(x, film)


class TracedSolverStep(nn.Module):
    """``forward_with_film`` of a U-Net copy as TorchScript graphs, one traced per input shape.

    ``unet`` is the copy to trace (``low_precision_copy``: plain matrix products trace into a short graph);
    it is put in eval mode and not copied. The graphs read its tensors at every call: ``refresh`` copies new
    weights into them. x (B, H, A), film [block] (B, 2 C_i) -> (B, H, A).
    """

    def __init__(self, unet: nn.Module):
        super().__init__()
        self.unet = unet.eval()
        self._graphs: dict[tuple, Callable] = {}
        self._full = False  # MAX_TRACED_SHAPES reached (warned once)

    @property
    def traced(self) -> bool:
        """Whether every input shape seen so far (at least one) runs a traced graph."""
        return bool(self._graphs) and all(
            isinstance(g, torch.jit.ScriptModule) for g in self._graphs.values()
        )

    def can_refresh(self, source: nn.Module) -> bool:
        """Whether ``source`` has this copy's tensors (names, shapes, dtypes, devices), so ``refresh`` applies."""
        new, own = _tensors(source), _tensors(self.unet)
        return new.keys() == own.keys() and all(
            (new[k].shape, new[k].dtype, new[k].device) == (own[k].shape, own[k].dtype, own[k].device)
            for k in own
        )

    def refresh(self, source: nn.Module) -> None:
        """Copy every parameter and buffer of ``source`` (a copy of the same U-Net, dtype and device) into
        this one's, which the graphs read at each call."""
        if not self.can_refresh(source):
            raise ValueError(
                "refresh needs a copy of the same U-Net in the same dtype and on the same device"
            )
        new = _tensors(source)
        with torch.inference_mode():  # the copy's tensors may be inference tensors (made under it)
            for k, t in _tensors(self.unet).items():
                t.copy_(new[k])

    def forward_with_film(self, x: Tensor, film: list[Tensor]) -> Tensor:
        film = list(film)
        key = (tuple(x.shape), x.dtype, x.device, tuple((tuple(f.shape), f.dtype) for f in film))
        graph = self._graphs.get(key)
        if graph is None:
            self.unet.check_horizon(x.shape[1])  # checked here: inside the trace it would be a constant
            if len(self._graphs) >= MAX_TRACED_SHAPES:
                # each trace keeps ~9 MB in TorchScript's process-wide registry: beyond a few shapes, none
                if not self._full:
                    logger.warning(
                        "curveflow: %d input shapes traced; sampling shape %s with the untraced copy",
                        MAX_TRACED_SHAPES,
                        tuple(x.shape),
                    )
                    self._full = True
                return self.unet.forward_with_film(x, film)
            graph = self._trace(x, film)
            self._graphs[key] = graph
        return graph(x, film)

    def _trace(self, x: Tensor, film: list[Tensor]) -> Callable:
        try:
            with torch.no_grad(), warnings.catch_warnings():
                # the horizon check inside forward_with_film reads a traced size (checked by the caller)
                warnings.simplefilter("ignore", torch.jit.TracerWarning)
                warnings.filterwarnings("ignore", message=r"`torch\.jit\.", category=DeprecationWarning)
                return torch.jit.trace(_Step(self.unet), (x, film), check_trace=False)
        except Exception as err:  # e.g. a torch without TorchScript: the copy untraced
            self.unet.forward_with_film(x, film)  # a bad input raises its own error here, not a warning
            logger.warning(
                "curveflow: could not trace the U-Net's solver step (%s: %s); sampling with the untraced "
                "copy (the same numbers, slower)",
                type(err).__name__,
                err,
            )
            return self.unet.forward_with_film
