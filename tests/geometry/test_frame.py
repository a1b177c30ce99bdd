"""CanonicalFrame: exact inverses in float64, agreement with the layout maps, equivariance of the maps."""

import pytest
import torch

from lerobot_curveflow.geometry.frame import CanonicalFrame
from lerobot_curveflow.geometry.layout import parse_layout, to_canonical
from lerobot_curveflow.geometry.rotations import matrix_to_rotation6d, random_rotation

KINOVA = parse_layout(["position:3", "rotation6d:6", "vector:3", "scalar:1"], size=13, name="layout")


def _frame(b, gen, scale=0.1):
    return CanonicalFrame(
        rotation=random_rotation(b, generator=gen),
        origin=torch.randn(b, 3, generator=gen, dtype=torch.float64),
        scale=scale,
    )


def _state(b, t, gen):
    rot6 = matrix_to_rotation6d(random_rotation(b * t, generator=gen).reshape(b, t, 3, 3))
    pos = torch.randn(b, t, 3, generator=gen, dtype=torch.float64)
    vec = torch.randn(b, t, 3, generator=gen, dtype=torch.float64)
    return torch.cat([pos, rot6, vec, torch.randn(b, t, 1, generator=gen, dtype=torch.float64)], -1)


@pytest.mark.parametrize("shape", [(4, 3), (4, 50, 3), (4, 2, 50, 3)])
def test_points_round_trip_and_formula(shape):
    gen = torch.Generator().manual_seed(0)
    f = _frame(4, gen)
    x = torch.randn(*shape, generator=gen, dtype=torch.float64)
    cn = f.points_to_canonical(x)
    assert cn.shape == x.shape
    torch.testing.assert_close(f.points_from_canonical(cn), x, rtol=0, atol=1e-12)
    flat = x.reshape(4, -1, 3)
    want = torch.einsum("bji,bnj->bni", f.rotation, flat - f.origin[:, None]) / f.scale  # R^T (x - o) / s
    torch.testing.assert_close(cn.reshape(4, -1, 3), want, rtol=0, atol=1e-12)


def test_layout_maps_round_trip_and_scale_positions_only():
    gen = torch.Generator().manual_seed(1)
    f = _frame(3, gen, scale=0.25)
    x = _state(3, 5, gen)
    cn = f.to_canonical(x, KINOVA)
    torch.testing.assert_close(f.from_canonical(cn, KINOVA), x, rtol=0, atol=1e-12)
    plain = to_canonical(x, KINOVA, rotation=f.rotation, origin=f.origin)
    torch.testing.assert_close(cn[..., :3], plain[..., :3] / 0.25)  # positions in units of scale
    torch.testing.assert_close(cn[..., 3:], plain[..., 3:])  # rotations, vectors, scalars: no scale


def test_canonical_values_are_invariant_under_a_moved_frame():
    """Moving the world by (g, t) and the frame with it leaves every canonical value unchanged."""
    gen = torch.Generator().manual_seed(2)
    f = _frame(2, gen)
    g, t = random_rotation(2, generator=gen), torch.randn(2, 3, generator=gen, dtype=torch.float64)
    moved = CanonicalFrame(
        rotation=g @ f.rotation, origin=(g @ f.origin.unsqueeze(-1)).squeeze(-1) + t, scale=f.scale
    )
    x = torch.randn(2, 30, 3, generator=gen, dtype=torch.float64)
    gx = x @ g.transpose(1, 2) + t[:, None]
    torch.testing.assert_close(moved.points_to_canonical(gx), f.points_to_canonical(x), rtol=0, atol=1e-12)


def test_translation_frame_and_bad_input():
    o = torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64)
    f = CanonicalFrame.translation(o, scale=0.5)
    torch.testing.assert_close(f.points_to_canonical(o), torch.zeros(1, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="rotation"):
        CanonicalFrame(rotation=torch.eye(3).expand(2, 3, 3), origin=torch.zeros(3, 3))
    with pytest.raises(ValueError, match="scale"):
        CanonicalFrame.translation(o, scale=0.0)
