"""The one finite-value check, run where data enters the policy (processor steps, the policy API), and a
strict int test for options.

Inside the model there are only shape contracts: every NaN scan of a GPU tensor is a device sync, so it is
done once per batch at the boundary, not per layer.
"""

from __future__ import annotations

import numpy as np
import torch


class NonFiniteError(ValueError):
    """An input holds NaN or inf values; the message names the key, the counts and the shape."""


def check_finite(x: torch.Tensor | np.ndarray, key: str, *, context: str = "") -> None:
    """Raise :class:`NonFiniteError` when ``x`` holds a NaN or inf value.

    Message: ``'<key>' contains <n> NaN and <m> inf values (shape (...))`` then ``; <context>`` if given.
    """
    x = torch.as_tensor(x)
    if not x.is_floating_point() and not x.is_complex():
        return  # integers and booleans are always finite
    if bool(torch.isfinite(x).all()):
        return
    n_nan, n_inf = int(torch.isnan(x).sum()), int(torch.isinf(x).sum())
    suffix = f"; {context}" if context else ""
    raise NonFiniteError(
        f"'{key}' contains {n_nan} NaN and {n_inf} inf values (shape {tuple(x.shape)}){suffix}"
    )


def check_all_finite(tensors: dict[str, torch.Tensor]) -> None:
    """``check_finite`` for several tensors with one host sync while all are finite (a GPU batch)."""
    floats = {k: v for k, v in tensors.items() if v.is_floating_point() or v.is_complex()}
    if not floats:
        return
    ok = torch.stack([torch.isfinite(v).all() for v in floats.values()])
    if bool(ok.all()):
        return
    for key, value in floats.items():
        check_finite(value, key)


def is_int(value) -> bool:
    """An int and not a bool (``True`` is an ``int`` to ``isinstance``)."""
    return isinstance(value, int) and not isinstance(value, bool)
