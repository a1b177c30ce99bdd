"""Geometric layouts of state and action vectors and their canonical-frame maps (eq. 13).

A layout is a list of strings ``"kind:size"`` that says, slice by slice, how a feature vector transforms
under a rigid motion ``T = (R, o)`` of the robot base frame:

- ``"position:3"``   a point: canonical form ``R^T (p - o)``;
- ``"vector:3"``     a free vector (delta, direction): ``R^T v``;
- ``"rotation6d:6"`` a rotation in the continuous 6-D form ``[M[:, 0], M[:, 1]]`` (first two COLUMNS of the
  rotation matrix ``M``): canonical form is the same two columns of ``R^T M``;
- ``"scalar:K"``     invariant values (gripper, joints): unchanged.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

LAYOUT_KINDS: dict[str, int | None] = {"position": 3, "vector": 3, "rotation6d": 6, "scalar": None}


@dataclass(frozen=True)
class LayoutSlice:
    """One slice ``x[..., start : start + size]`` of a feature vector and how it transforms."""

    kind: str
    start: int
    size: int

    @property
    def stop(self) -> int:
        return self.start + self.size


def parse_layout(layout: Sequence[str], *, size: int, name: str) -> tuple[LayoutSlice, ...]:
    """Parse ``["position:3", "scalar:2", ...]`` into slices that must add up to ``size``.

    Raises ``ValueError`` naming ``name`` for unknown kinds, malformed entries, wrong fixed sizes
    (position/vector 3, rotation6d 6) and a total that differs from ``size``.
    """
    if isinstance(layout, str):
        raise ValueError(f"{name} must be a list of 'kind:size' strings, got the single string {layout!r}")
    slices: list[LayoutSlice] = []
    start = 0
    for entry in layout:
        kind, sep, count = str(entry).partition(":")
        kind = kind.strip()
        if not sep or kind not in LAYOUT_KINDS:
            raise ValueError(
                f"{name}: bad entry {entry!r}; expected 'kind:size' with kind in {sorted(LAYOUT_KINDS)}"
            )
        try:
            n = int(count)
        except ValueError as err:
            raise ValueError(f"{name}: bad size in entry {entry!r}") from err
        fixed = LAYOUT_KINDS[kind]
        if n <= 0 or (fixed is not None and n != fixed):
            want = f"{fixed}" if fixed is not None else "a positive integer"
            raise ValueError(f"{name}: entry {entry!r} has size {n}, {kind} needs {want}")
        slices.append(LayoutSlice(kind=kind, start=start, size=n))
        start += n
    if start != size:
        raise ValueError(f"{name} {list(layout)} adds up to {start} != {size} (the feature's size)")
    return tuple(slices)


def _check(x: Tensor, layout: Sequence[LayoutSlice], rotation: Tensor, origin: Tensor) -> None:
    if not layout:
        raise ValueError("layout is empty; parse it with parse_layout first")
    dim = layout[-1].stop
    if x.shape[-1] != dim:
        raise ValueError(f"x has last dimension {x.shape[-1]} but the layout covers {dim}")
    if x.dim() < 2:
        raise ValueError(f"x must be (B, ..., D), got shape {tuple(x.shape)}")
    b = x.shape[0]
    if rotation.shape != (b, 3, 3):
        raise ValueError(f"rotation must be (B, 3, 3) = ({b}, 3, 3), got {tuple(rotation.shape)}")
    if origin.shape != (b, 3):
        raise ValueError(f"origin must be (B, 3) = ({b}, 3), got {tuple(origin.shape)}")


def _apply(x: Tensor, layout: Sequence[LayoutSlice], rot: Tensor, origin: Tensor, inverse: bool) -> Tensor:
    """Shared body: ``rot`` (B, 3, 3) is the matrix applied on the left (R^T forward, R inverse)."""
    lead = (x.shape[0],) + (1,) * (x.dim() - 2)
    rot_b = rot.to(x.dtype).reshape(*lead, 3, 3)
    o_b = origin.to(x.dtype).reshape(*lead, 3)
    parts: list[Tensor] = []
    for sl in layout:
        piece = x[..., sl.start : sl.stop]
        if sl.kind == "scalar":
            parts.append(piece)
        elif sl.kind == "vector":
            parts.append((rot_b @ piece.unsqueeze(-1)).squeeze(-1))
        elif sl.kind == "position":
            if inverse:
                parts.append((rot_b @ piece.unsqueeze(-1)).squeeze(-1) + o_b)
            else:
                parts.append((rot_b @ (piece - o_b).unsqueeze(-1)).squeeze(-1))
        elif sl.kind == "rotation6d":
            cols = piece.reshape(*piece.shape[:-1], 2, 3).transpose(-1, -2)  # (..., 3, 2) = [M[:,0], M[:,1]]
            cols = rot_b @ cols
            parts.append(cols.transpose(-1, -2).reshape(piece.shape))
        else:  # pragma: no cover - parse_layout rejects unknown kinds
            raise ValueError(f"unknown layout kind {sl.kind!r}")
    return torch.cat(parts, dim=-1)


def to_canonical(x: Tensor, layout: Sequence[LayoutSlice], *, rotation: Tensor, origin: Tensor) -> Tensor:
    """Map ``x`` (B, ..., D) from the base frame to the canonical frame ``T^{-1} x`` (eq. 12-13).

    ``rotation`` (B, 3, 3) and ``origin`` (B, 3) define ``T``; positions become ``R^T (p - o)``, vectors
    ``R^T v``, rotation6d columns ``R^T M``, scalars are unchanged.
    """
    _check(x, layout, rotation, origin)
    return _apply(x, layout, rotation.transpose(-1, -2), origin, inverse=False)


def from_canonical(x: Tensor, layout: Sequence[LayoutSlice], *, rotation: Tensor, origin: Tensor) -> Tensor:
    """Exact inverse of :func:`to_canonical`: positions ``R p + o``, vectors ``R v``, rotation6d ``R M``."""
    _check(x, layout, rotation, origin)
    return _apply(x, layout, rotation, origin, inverse=True)


def position_mask(layout: Sequence[LayoutSlice], *, dtype: torch.dtype = torch.bool) -> Tensor:
    """(D,) mask that is true on position slices (used to divide positions by a length scale)."""
    dim = layout[-1].stop if layout else 0
    mask = torch.zeros(dim, dtype=torch.bool)
    for sl in layout:
        if sl.kind == "position":
            mask[sl.start : sl.stop] = True
    return mask.to(dtype)


HOLD_ACTIONS = ("auto", "zero", "pose")


def state_starts_with_action(state: Sequence[LayoutSlice], action: Sequence[LayoutSlice]) -> bool:
    """Whether the state's first slices are the action's (same kinds and sizes): its first A values are
    then the quantities the action sets (Kinova: tool pose and gripper)."""
    return len(state) >= len(action) and all(
        (s.kind, s.size) == (a.kind, a.size) for s, a in zip(state, action, strict=False)
    )


def resolve_hold_action(
    hold: str, *, state_layout: Sequence[str], action_layout: Sequence[str], state_dim: int, action_dim: int
) -> str | None:
    """How the policy holds the robot on an unusable live frame (no view, or a non-finite state): "zero",
    "pose" or None (it cannot).

    "zero": every action component 0, for delta actions (Fetch: delta xyz, relative gripper command); not
    for actions with absolute (position, rotation6d) slices, where 0 is a place.
    "pose": the measured pose for the absolute slices (the state's first slices, which must be the
    action's: Kinova tool pose) and the last command for the scalar slices (the gripper keeps squeezing);
    before the first action, the state's scalars too. Not for actions with vector (delta) slices.
    "auto" picks "zero" when the action has vector slices and no absolute slice, "pose" when it has
    absolute slices and the state starts with them, and None otherwise (e.g. scalar joint targets:
    absolute or relative is not in the layout); with None an unusable frame stops the run at once and the
    error says to set ``hold_action``.
    """
    if hold not in HOLD_ACTIONS:
        raise ValueError(f"hold_action must be one of {HOLD_ACTIONS}, got {hold!r}")
    state = parse_layout(state_layout, size=state_dim, name="state_layout")
    action = parse_layout(action_layout, size=action_dim, name="action_layout")
    kinds = {a.kind for a in action}
    absolute = bool(kinds & {"position", "rotation6d"})
    prefix = state_starts_with_action(state, action)
    if hold == "zero" and absolute:
        raise ValueError(
            f"hold_action='zero' would send position 0 / a degenerate rotation: the action layout "
            f"{list(action_layout)} has absolute slices; use 'pose'"
        )
    if hold == "pose" and ("vector" in kinds or not prefix):
        raise ValueError(
            f"hold_action='pose' needs an action of absolute slices (no 'vector') that the state layout "
            f"starts with; got action {list(action_layout)}, state {list(state_layout)}"
        )
    if hold != "auto":
        return hold
    if not absolute and "vector" in kinds:
        return "zero"
    if absolute and prefix and "vector" not in kinds:
        return "pose"
    return None
