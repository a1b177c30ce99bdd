"""Layout parsing and the canonical-frame maps (eq. 12-13) as properties in float64."""

import pytest
import torch

from lerobot_curveflow.geometry.layout import from_canonical, parse_layout, position_mask, to_canonical
from lerobot_curveflow.geometry.rotations import matrix_to_rotation6d, random_rotation, rotation6d_to_matrix

KINOVA = ["position:3", "rotation6d:6", "scalar:1"]
FETCH_STATE = ["position:3", "position:3", "scalar:2"]
ALL_KINDS = ["position:3", "vector:3", "rotation6d:6", "scalar:2"]


def test_parse_layout_slices():
    sl = parse_layout(KINOVA, size=10, name="action_layout")
    assert [(s.kind, s.start, s.size) for s in sl] == [
        ("position", 0, 3),
        ("rotation6d", 3, 6),
        ("scalar", 9, 1),
    ]
    assert position_mask(sl).tolist() == [True] * 3 + [False] * 7


def test_parse_layout_size_mismatch_names_both_numbers():
    with pytest.raises(ValueError, match=r"action_layout.*7 != 4"):
        parse_layout(["vector:3", "scalar:4"], size=4, name="action_layout")


@pytest.mark.parametrize(
    "bad", [["position:2"], ["rotation6d:3"], ["quat:4"], ["vector"], ["scalar:x"], "scalar:3"]
)
def test_parse_layout_rejects_bad_entries(bad):
    with pytest.raises(ValueError, match="state_layout"):
        parse_layout(bad, size=3, name="state_layout")


def _rigid(b, gen):
    return random_rotation(b, generator=gen), torch.randn(b, 3, generator=gen, dtype=torch.float64)


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("shape", [(4, 14), (4, 7, 14), (4, 2, 5, 14)])
def test_roundtrip_is_identity(seed, shape):
    gen = torch.Generator().manual_seed(seed)
    sl = parse_layout(ALL_KINDS, size=14, name="layout")
    x = torch.randn(*shape, generator=gen, dtype=torch.float64)
    rot, o = _rigid(shape[0], gen)
    y = to_canonical(x, sl, rotation=rot, origin=o)
    torch.testing.assert_close(from_canonical(y, sl, rotation=rot, origin=o), x, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(
        to_canonical(from_canonical(x, sl, rotation=rot, origin=o), sl, rotation=rot, origin=o), x
    )


@pytest.mark.parametrize("seed", range(5))
def test_each_kind_transforms_as_declared(seed):
    gen = torch.Generator().manual_seed(seed)
    b, h = 3, 6
    sl = parse_layout(ALL_KINDS, size=14, name="layout")
    p = torch.randn(b, h, 3, generator=gen, dtype=torch.float64)
    v = torch.randn(b, h, 3, generator=gen, dtype=torch.float64)
    m = random_rotation(b * h, generator=gen).reshape(b, h, 3, 3)
    s = torch.randn(b, h, 2, generator=gen, dtype=torch.float64)
    x = torch.cat([p, v, matrix_to_rotation6d(m), s], dim=-1)
    rot, o = _rigid(b, gen)
    y = to_canonical(x, sl, rotation=rot, origin=o)
    rt = rot.transpose(-1, -2)[:, None]
    torch.testing.assert_close(y[..., 0:3], (rt @ (p - o[:, None]).unsqueeze(-1)).squeeze(-1))
    torch.testing.assert_close(y[..., 3:6], (rt @ v.unsqueeze(-1)).squeeze(-1))
    torch.testing.assert_close(rotation6d_to_matrix(y[..., 6:12]), rt @ m)
    torch.testing.assert_close(y[..., 12:], s)


def test_canonical_form_is_invariant_under_a_common_motion():
    """Transforming both data and frame by g leaves the canonical form unchanged (eq. 13)."""
    gen = torch.Generator().manual_seed(0)
    sl = parse_layout(KINOVA, size=10, name="layout")
    b = 5
    pos = torch.randn(b, 4, 3, generator=gen, dtype=torch.float64)
    m = random_rotation(b * 4, generator=gen).reshape(b, 4, 3, 3)
    x = torch.cat(
        [pos, matrix_to_rotation6d(m), torch.randn(b, 4, 1, generator=gen, dtype=torch.float64)], -1
    )
    rot, o = _rigid(b, gen)
    g, t = _rigid(b, gen)
    gx = torch.cat(
        [
            (g[:, None] @ pos.unsqueeze(-1)).squeeze(-1) + t[:, None],
            matrix_to_rotation6d(g[:, None] @ m),
            x[..., 9:],
        ],
        -1,
    )
    y = to_canonical(x, sl, rotation=rot, origin=o)
    gy = to_canonical(gx, sl, rotation=g @ rot, origin=(g @ o.unsqueeze(-1)).squeeze(-1) + t)
    torch.testing.assert_close(gy, y)


def test_shape_errors_name_the_argument():
    sl = parse_layout(FETCH_STATE, size=8, name="state_layout")
    rot, o = torch.eye(3).expand(2, 3, 3), torch.zeros(2, 3)
    with pytest.raises(ValueError, match="last dimension 7"):
        to_canonical(torch.zeros(2, 7), sl, rotation=rot, origin=o)
    with pytest.raises(ValueError, match="rotation"):
        to_canonical(torch.zeros(2, 8), sl, rotation=torch.eye(3), origin=o)
    with pytest.raises(ValueError, match="origin"):
        from_canonical(torch.zeros(2, 8), sl, rotation=rot, origin=torch.zeros(3))


def test_float32_supported():
    sl = parse_layout(FETCH_STATE, size=8, name="state_layout")
    x = torch.randn(2, 8)
    rot = random_rotation(2, dtype=torch.float32)
    y = to_canonical(x, sl, rotation=rot, origin=torch.randn(2, 3))
    assert y.dtype == torch.float32


def test_hold_action_follows_the_layouts():
    from lerobot_curveflow.geometry.layout import resolve_hold_action

    fetch = dict(state_layout=["position:3", "position:3", "scalar:2"], state_dim=8)
    kinova = dict(state_layout=["position:3", "rotation6d:6", "scalar:1", "scalar:7"], state_dim=17)
    pose = dict(action_layout=["position:3", "rotation6d:6", "scalar:1"], action_dim=10)
    delta = dict(action_layout=["vector:3", "scalar:1"], action_dim=4)
    joints = dict(state_layout=["scalar:6"], state_dim=6, action_layout=["scalar:6"], action_dim=6)
    assert resolve_hold_action("auto", **fetch, **delta) == "zero"
    assert resolve_hold_action("auto", **kinova, **pose) == "pose"
    # Joint targets: absolute or relative is not in the layout, so there is no safe guess.
    assert resolve_hold_action("auto", **joints) is None
    assert resolve_hold_action("zero", **joints) == "zero"  # an explicit choice wins where it is safe
    assert resolve_hold_action("auto", state_layout=["scalar:7", "position:3"], state_dim=10, **pose) is None
    with pytest.raises(ValueError, match="would send position 0"):  # 0 is a place for absolute targets
        resolve_hold_action("zero", **kinova, **pose)
    with pytest.raises(ValueError, match="needs an action of absolute slices"):  # repeating deltas moves
        resolve_hold_action("pose", **fetch, **delta)
    with pytest.raises(ValueError, match="hold_action must be one of"):
        resolve_hold_action("last", **fetch, **delta)
