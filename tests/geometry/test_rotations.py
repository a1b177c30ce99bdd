"""Gram-Schmidt (eq. 11), 6-D rotations and the yaw frame: properties in float64 plus degenerate cases."""

import pytest
import torch

from lerobot_curveflow.geometry.rotations import (
    gram_schmidt,
    matrix_to_rotation6d,
    random_rotation,
    random_yaw,
    rotation6d_to_matrix,
    yaw_frame,
)


def _is_rotation(r, tol=1e-10):
    eye = torch.eye(3, dtype=r.dtype).expand_as(r)
    return torch.allclose(r.transpose(-1, -2) @ r, eye, atol=tol) and torch.allclose(
        torch.linalg.det(r), torch.ones(r.shape[:-2], dtype=r.dtype), atol=tol
    )


@pytest.mark.parametrize("seed", range(10))
def test_gram_schmidt_rotation_and_equivariance(seed):
    gen = torch.Generator().manual_seed(seed)
    a, b = torch.randn(2, 64, 3, generator=gen, dtype=torch.float64)
    q = random_rotation(64, generator=gen)
    r = gram_schmidt(a, b)
    assert _is_rotation(r)
    torch.testing.assert_close(r[..., 0], a / a.norm(dim=-1, keepdim=True))
    assert torch.allclose((r[..., 1] * b).sum(-1) ** 2 + (r[..., 0] * b).sum(-1) ** 2, (b * b).sum(-1))
    qa, qb = (q @ a.unsqueeze(-1)).squeeze(-1), (q @ b.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(gram_schmidt(qa, qb), q @ r)


def test_rotation6d_roundtrip():
    m = random_rotation(32, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(rotation6d_to_matrix(matrix_to_rotation6d(m)), m)
    r6 = matrix_to_rotation6d(m)
    torch.testing.assert_close(r6[..., :3], m[..., :, 0])
    torch.testing.assert_close(r6[..., 3:], m[..., :, 1])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_gram_schmidt_degenerate_inputs_are_rotations(dtype):
    a = torch.tensor([[0.0, 0, 0], [0, 0, 0], [1, 2, 3], [1, 2, 3], [0, 0, 1e-30], [0, 0, 0]], dtype=dtype)
    b = torch.tensor([[0.0, 0, 0], [0, 1, 0], [2, 4, 6], [-1, -2, -3], [0, 0, 0], [0, 0, 5]], dtype=dtype)
    r = gram_schmidt(a, b)
    assert torch.isfinite(r).all()
    assert _is_rotation(r.double(), tol=1e-5)
    # zero first vector falls back to the second one's direction
    torch.testing.assert_close(r[1, :, 0], torch.tensor([0.0, 1, 0], dtype=dtype))
    torch.testing.assert_close(r[5, :, 0], torch.tensor([0.0, 0, 1], dtype=dtype))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-7, 1e-4, 1e-2])
def test_gram_schmidt_gradients_finite_near_parallel(dtype, angle):
    a = torch.tensor([[1.0, 0.5, -0.2]], dtype=dtype, requires_grad=True)
    perp = torch.tensor([[0.0, 0.4, 1.0]], dtype=dtype)
    b = (a.detach() * 2 + angle * perp).requires_grad_(True)
    r = gram_schmidt(a, b)
    assert _is_rotation(r.detach().double(), tol=1e-5)
    (r * torch.arange(9, dtype=dtype).reshape(3, 3)).sum().backward()
    assert torch.isfinite(a.grad).all() and torch.isfinite(b.grad).all()


def test_gram_schmidt_gradcheck():
    gen = torch.Generator().manual_seed(3)
    a = torch.randn(4, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    b = torch.randn(4, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(gram_schmidt, (a, b))


@pytest.mark.parametrize("seed", range(5))
def test_yaw_frame_is_yaw_equivariant(seed):
    gen = torch.Generator().manual_seed(seed)
    a, b = torch.randn(2, 32, 3, generator=gen, dtype=torch.float64)
    q = random_yaw(32, generator=gen)
    r = yaw_frame(a, b)
    assert _is_rotation(r)
    torch.testing.assert_close(r[..., 2], torch.tensor([0.0, 0, 1], dtype=torch.float64).expand(32, 3))
    qa, qb = (q @ a.unsqueeze(-1)).squeeze(-1), (q @ b.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(yaw_frame(qa, qb), q @ r)


def test_yaw_frame_degenerate():
    a = torch.tensor([[0.0, 0, 2], [0, 0, 0], [0, 0, 1]], dtype=torch.float64)
    b = torch.tensor([[0.0, 3, 1], [0, 0, 0], [0, 0, -1]], dtype=torch.float64)
    r = yaw_frame(a, b)
    assert _is_rotation(r)
    torch.testing.assert_close(r[0, :, 0], torch.tensor([0.0, 1, 0], dtype=torch.float64))


def test_random_rotation_is_rotation():
    assert _is_rotation(random_rotation(100, generator=torch.Generator().manual_seed(0)))
    assert _is_rotation(random_yaw(100, generator=torch.Generator().manual_seed(0)))
