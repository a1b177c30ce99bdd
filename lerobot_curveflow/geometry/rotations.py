"""Rotation helpers: robust Gram-Schmidt (eq. 11), the continuous 6-D form, the yaw-only (SO(2)) frame.

All functions work batched on ``(..., 3)`` vectors / ``(..., 3, 3)`` matrices, in float32 and float64, and
never return NaN: degenerate inputs (a zero vector, two parallel vectors) fall back to a fixed, documented
choice that is still a proper rotation (det +1). The fallback is the only place where equivariance is lost,
and it only triggers on inputs whose symmetry makes the frame undefined anyway.
"""

from __future__ import annotations

import torch
from torch import Tensor


def _tol(dtype: torch.dtype) -> tuple[float, float]:
    """(relative tolerance for "parallel" / "zero", absolute floor for norms) for ``dtype``."""
    finfo = torch.finfo(dtype)
    return finfo.eps**0.5, finfo.tiny**0.25


def safe_norm(x: Tensor, *, dim: int = -1, keepdim: bool = False, floor: float | None = None) -> Tensor:
    """Euclidean norm whose gradient stays finite at zero (``sqrt(max(|x|^2, floor^2))``)."""
    floor = _tol(x.dtype)[1] if floor is None else floor
    return torch.sqrt(torch.clamp((x * x).sum(dim=dim, keepdim=keepdim), min=floor * floor))


def _least_aligned_axis(e: Tensor) -> Tensor:
    """Unit coordinate axis least aligned with ``e`` (..., 3): a well-conditioned helper direction."""
    idx = e.detach().abs().argmin(dim=-1)
    return torch.nn.functional.one_hot(idx, 3).to(e.dtype)


def gram_schmidt(a: Tensor, b: Tensor) -> Tensor:
    """Rotation matrix ``[e1, e2, e1 x e2]`` from two vectors (eq. 11), columns as in the paper.

    a, b: (..., 3) -> (..., 3, 3) with ``e1 = a/|a|``, ``e2`` the normalised part of ``b`` orthogonal to
    ``e1`` and ``e3 = e1 x e2`` (right-handed, det +1). Equivariant: ``G(Qa, Qb) = Q G(a, b)`` for Q in SO(3).

    Degenerate cases (no NaN, finite gradients): if ``|a|`` is below ``sqrt(eps)`` of ``|a| + |b|`` then
    ``e1`` falls back to ``b/|b|`` and, if that is zero too, to the x axis; if ``b`` is parallel to ``e1``
    (orthogonal part below ``sqrt(eps) |b|``) then ``e2`` is built from the coordinate axis least aligned
    with ``e1``. Near-parallel inputs keep the exact formula with gradients bounded by ``1/(sqrt(eps)|b|)``.
    """
    if a.shape[-1] != 3 or b.shape[-1] != 3 or a.shape != b.shape:
        raise ValueError(f"gram_schmidt needs two (..., 3) vectors of equal shape, got {a.shape}, {b.shape}")
    rel, floor = _tol(a.dtype)
    na = safe_norm(a, keepdim=True)
    nb = safe_norm(b, keepdim=True)
    x_axis = torch.zeros_like(a)
    x_axis[..., 0] = 1.0
    a_zero = na <= rel * (na + nb) + floor
    b_zero = nb <= 2 * floor
    first = torch.where(a_zero, torch.where(b_zero, x_axis, b), a)
    e1 = first / safe_norm(first, keepdim=True)
    u = b - (e1 * b).sum(-1, keepdim=True) * e1
    nu = safe_norm(u, keepdim=True)
    parallel = nu <= rel * nb + floor
    helper = _least_aligned_axis(e1)
    w = helper - (e1 * helper).sum(-1, keepdim=True) * e1
    u = torch.where(parallel, w, u)
    e2 = u / safe_norm(u, keepdim=True)
    e3 = torch.linalg.cross(e1, e2, dim=-1)
    return torch.stack([e1, e2, e3], dim=-1)


def yaw_frame(a: Tensor, b: Tensor | None = None, *, up: Tensor | None = None) -> Tensor:
    """Rotation about the gravity axis only (the SO(2) option): ``[e1, up x e1, up]``, det +1.

    a, b: (..., 3); ``e1`` is the horizontal part of ``a`` normalised (of ``b`` when ``a`` is vertical or
    zero; the horizontal x axis when both are). ``up`` (3,) defaults to +z of the base frame. Equivariant
    under rotations about ``up``.
    """
    rel, floor = _tol(a.dtype)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=a.dtype, device=a.device) if up is None else up.to(a)
    up = up / up.norm()
    up_b = up.expand_as(a)

    def horizontal(v: Tensor) -> tuple[Tensor, Tensor]:
        h = v - (v * up_b).sum(-1, keepdim=True) * up_b
        nh = safe_norm(h, keepdim=True)
        return h, nh <= rel * safe_norm(v, keepdim=True) + floor

    ha, bad_a = horizontal(a)
    fallback = _least_aligned_axis(up_b)
    fallback = fallback - (fallback * up_b).sum(-1, keepdim=True) * up_b
    if b is not None:
        hb, bad_b = horizontal(b)
        fallback = torch.where(bad_b, fallback, hb)
    h = torch.where(bad_a, fallback, ha)
    e1 = h / safe_norm(h, keepdim=True)
    e2 = torch.linalg.cross(up_b, e1, dim=-1)
    return torch.stack([e1, e2, up_b], dim=-1)


def matrix_to_rotation6d(m: Tensor) -> Tensor:
    """(..., 3, 3) -> (..., 6): the first two columns ``[M[:, 0], M[:, 1]]`` (project convention)."""
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"matrix_to_rotation6d needs (..., 3, 3), got {tuple(m.shape)}")
    return torch.cat([m[..., :, 0], m[..., :, 1]], dim=-1)


def rotation6d_to_matrix(r6: Tensor) -> Tensor:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt on the two columns (eq. 11); exact on valid 6-D rotations."""
    if r6.shape[-1] != 6:
        raise ValueError(f"rotation6d_to_matrix needs (..., 6), got {tuple(r6.shape)}")
    return gram_schmidt(r6[..., :3], r6[..., 3:])


def random_rotation(
    n: int, *, generator: torch.Generator | None = None, dtype: torch.dtype = torch.float64
) -> Tensor:
    """(n, 3, 3) rotations drawn uniformly from SO(3) (normalised Gaussian quaternions)."""
    q = torch.randn(n, 4, generator=generator, dtype=dtype)
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(n, 3, 3)  # fmt: skip


def random_yaw(
    n: int, *, generator: torch.Generator | None = None, dtype: torch.dtype = torch.float64
) -> Tensor:
    """(n, 3, 3) rotations about +z with uniform angle."""
    th = torch.rand(n, generator=generator, dtype=dtype) * (2 * torch.pi)
    c, s = th.cos(), th.sin()
    z, o = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack([c, -s, z, s, c, z, z, z, o], dim=-1).reshape(n, 3, 3)
