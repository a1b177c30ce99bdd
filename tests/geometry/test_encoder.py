"""CurveFlowEncoder: invariance of cond, frame convention, ablations, layouts, bad and degenerate input."""

import pytest
import torch

from lerobot_curveflow.geometry.encoder import CurveFlowEncoder
from lerobot_curveflow.geometry.layout import from_canonical, parse_layout, to_canonical
from lerobot_curveflow.geometry.rotations import matrix_to_rotation6d, random_rotation, random_yaw

FETCH = ["position:3", "position:3", "scalar:2"]
KINOVA = ["position:3", "rotation6d:6", "vector:3", "scalar:1"]
SMALL = dict(scalar_dim=8, vector_dim=4, num_layers=1, k_neighbors=6, k_temporal=3, canonical_channels=8)


def _enc(layout, dim, seed=0, **kw):
    torch.manual_seed(seed)
    return CurveFlowEncoder(
        n_obs_steps=2, state_dim=dim, state_layout=layout, position_scale=0.5, **{**SMALL, **kw}
    ).double()


def _inputs(b, n, layout, gen):
    pts = torch.randn(b, 2, n, 3, generator=gen, dtype=torch.float64) * torch.tensor(
        [0.5, 0.3, 0.1], dtype=torch.float64
    )
    pts = pts + torch.tensor([0.4, 0.0, 0.8], dtype=torch.float64)
    parts = []
    for sl in parse_layout(layout, size=sum(int(e.split(":")[1]) for e in layout), name="state_layout"):
        if sl.kind == "rotation6d":
            parts.append(matrix_to_rotation6d(random_rotation(b * 2, generator=gen).reshape(b, 2, 3, 3)))
        else:
            parts.append(torch.randn(b, 2, sl.size, generator=gen, dtype=torch.float64))
    return pts, torch.cat(parts, -1)


def _move(pts, state, layout, g, t):
    """Apply the rigid motion (g, t) to the points and the geometric slices of the state."""
    sl = parse_layout(layout, size=state.shape[-1], name="state_layout")
    # from_canonical with the frame (g, t) maps data x to g x + t, slice by slice
    return pts @ g.transpose(1, 2)[:, None] + t[:, None, None], from_canonical(
        state, sl, rotation=g, origin=t
    )


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("layout", [FETCH, KINOVA], ids=["fetch", "kinova"])
@pytest.mark.parametrize("encoder_type", ["equivariant", "dp3"])
def test_cond_invariant_and_frame_equivariant(seed, layout, encoder_type):
    gen = torch.Generator().manual_seed(seed)
    dim = 8 if layout is FETCH else 13
    enc = _enc(layout, dim, seed, encoder_type=encoder_type)
    pts, state = _inputs(3, 48, layout, gen)
    g, t = random_rotation(3, generator=gen), torch.randn(3, 3, generator=gen, dtype=torch.float64)
    out = enc(pts, state)
    gp, gs = _move(pts, state, layout, g, t)
    out_g = enc(gp, gs)
    assert out.cond.shape == (3, enc.out_dim)
    rel = (out_g.cond - out.cond).norm() / out.cond.norm()
    assert rel < 1e-6, rel
    torch.testing.assert_close(out_g.rotation, g @ out.rotation)
    torch.testing.assert_close(out.origin, pts[:, -1].mean(1))  # the LATEST frame defines the origin
    torch.testing.assert_close(torch.linalg.det(out.rotation), torch.ones(3, dtype=torch.float64))


def test_action_chunk_roundtrip_through_the_frame():
    """Policy usage: canonicalise a chunk with the encoder's frame, map it back: identity, and invariant."""
    gen = torch.Generator().manual_seed(0)
    enc = _enc(FETCH, 8)
    pts, state = _inputs(2, 40, FETCH, gen)
    act_layout = parse_layout(["position:3", "rotation6d:6", "scalar:1"], size=10, name="action_layout")
    acts = torch.cat(
        [
            torch.randn(2, 5, 3, generator=gen, dtype=torch.float64),
            matrix_to_rotation6d(random_rotation(10, generator=gen).reshape(2, 5, 3, 3)),
            torch.rand(2, 5, 1, generator=gen, dtype=torch.float64),
        ],
        -1,
    )
    out = enc(pts, state)
    cn = to_canonical(acts, act_layout, rotation=out.rotation, origin=out.origin)
    torch.testing.assert_close(from_canonical(cn, act_layout, rotation=out.rotation, origin=out.origin), acts)
    g, t = random_rotation(2, generator=gen), torch.randn(2, 3, generator=gen, dtype=torch.float64)
    gp, gs = _move(pts, state, FETCH, g, t)
    out_g = enc(gp, gs)
    g_acts = from_canonical(acts, act_layout, rotation=g, origin=t)
    torch.testing.assert_close(
        to_canonical(g_acts, act_layout, rotation=out_g.rotation, origin=out_g.origin), cn
    )


def test_so2_option_invariant_under_yaw():
    gen = torch.Generator().manual_seed(1)
    enc = _enc(FETCH, 8, canonical_group="so2")
    pts, state = _inputs(2, 40, FETCH, gen)
    g, t = random_yaw(2, generator=gen), torch.randn(2, 3, generator=gen, dtype=torch.float64)
    out, out_g = enc(pts, state), enc(*_move(pts, state, FETCH, g, t))
    assert (out_g.cond - out.cond).norm() / out.cond.norm() < 1e-6
    torch.testing.assert_close(
        out.rotation[..., 2], torch.tensor([0.0, 0, 1], dtype=torch.float64).expand(2, 3)
    )


@pytest.mark.parametrize("origin", ["centroid", "state"])
def test_canonical_off_is_a_translation_to_the_same_origin(origin):
    """The non-canonical variant keeps the frame's origin (points near 0), with the identity rotation."""
    gen = torch.Generator().manual_seed(2)
    enc = _enc(FETCH, 8, use_canonical=False, canonical_origin=origin)
    pts, state = _inputs(2, 40, FETCH, gen)
    out = enc(pts, state)
    torch.testing.assert_close(out.rotation, torch.eye(3, dtype=torch.float64).expand(2, 3, 3))
    want = pts[:, -1].mean(1) if origin == "centroid" else state[:, -1, :3]
    torch.testing.assert_close(out.origin, want)
    expected = state.clone()
    expected[..., 0:3] = (state[..., 0:3] - want[:, None]) / 0.5
    expected[..., 3:6] = (state[..., 3:6] - want[:, None]) / 0.5
    torch.testing.assert_close(out.cond.view(2, 2, -1)[..., -8:], expected)
    # Translation-equivariant: a shifted scene gives the same condition.
    t = torch.randn(2, 3, generator=gen, dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64).expand(2, 3, 3)
    torch.testing.assert_close(enc(*_move(pts, state, FETCH, eye, t)).cond, out.cond)


def test_base_origin_keeps_the_points_where_they_are():
    """The joint-space preset's frame: no rotation, origin 0: a shifted scene is a different condition (joint
    targets depend on where the object is), the points only scaled."""
    gen = torch.Generator().manual_seed(3)
    layout = ["scalar:6"]
    enc = _enc(layout, 6, use_canonical=False, canonical_origin="base")
    pts, state = _inputs(2, 40, layout, gen)
    out = enc(pts, state)
    torch.testing.assert_close(out.origin, torch.zeros(2, 3, dtype=torch.float64))
    torch.testing.assert_close(out.frame.points_to_canonical(pts), pts / 0.5)
    shifted = pts + torch.tensor([0.1, 0.0, 0.0], dtype=torch.float64)
    assert not torch.allclose(enc(shifted, state).cond, out.cond)


POLICY_FRAME = dict(canonical_origin="state", canonical_network="pointnet", canonical_window=True)


@pytest.mark.parametrize("group", ["se3", "so2"])
@pytest.mark.parametrize("num_points", [None, 16])
@pytest.mark.parametrize("encoder_type", ["equivariant", "dp3"])
def test_policy_frame_options_are_exactly_equivariant(group, num_points, encoder_type):
    """Gripper origin, VN-PointNet on the whole window (or an FPS prefix): cond invariant in float64,
    R(g x) = g R(x), origin = the latest gripper position."""
    gen = torch.Generator().manual_seed(7)
    enc = _enc(FETCH, 8, canonical_group=group, canonical_num_points=num_points, encoder_type=encoder_type,
               point_coords=True, **POLICY_FRAME)  # fmt: skip
    pts, state = _inputs(3, 40, FETCH, gen)
    draw = random_rotation if group == "se3" else random_yaw
    g, t = draw(3, generator=gen), torch.randn(3, 3, generator=gen, dtype=torch.float64)
    out, out_g = enc(pts, state), enc(*_move(pts, state, FETCH, g, t))
    assert (out_g.cond - out.cond).norm() / out.cond.norm() < 1e-12
    torch.testing.assert_close(out_g.rotation, g @ out.rotation, rtol=0, atol=1e-12)
    torch.testing.assert_close(out.origin, state[:, -1, :3])


def test_the_window_option_and_an_order_free_subsample():
    gen = torch.Generator().manual_seed(8)
    pts, state = _inputs(2, 40, FETCH, gen)
    older = pts.clone()
    older[:, 0] += 0.3 * torch.randn(2, 40, 3, generator=gen, dtype=torch.float64)
    window = _enc(FETCH, 8, **POLICY_FRAME)
    assert not torch.allclose(window(older, state).rotation, window(pts, state).rotation)  # frame t-1 counts
    latest = _enc(FETCH, 8, **{**POLICY_FRAME, "canonical_window": False})
    torch.testing.assert_close(latest(older, state).rotation, latest(pts, state).rotation)  # it does not
    # A subsample of 16 of the 40 points, chosen by distance from the origin: the order of the points does
    # not matter, and it is not the whole cloud (the frame differs from the all-points frame).
    sub = _enc(FETCH, 8, canonical_num_points=16, **POLICY_FRAME)
    perm = torch.randperm(40, generator=gen)
    torch.testing.assert_close(sub(pts[:, :, perm], state).rotation, sub(pts, state).rotation)
    assert not torch.allclose(sub(pts, state).rotation, window(pts, state).rotation)


def test_state_origin_needs_a_position_slice():
    with pytest.raises(ValueError, match="position:3"):
        CurveFlowEncoder(n_obs_steps=2, state_dim=4, state_layout=["scalar:4"], canonical_origin="state")
    with pytest.raises(ValueError, match="canonical_origin"):
        CurveFlowEncoder(n_obs_steps=2, state_dim=8, state_layout=FETCH, canonical_origin="gripper")


@pytest.mark.parametrize(
    "kw", [{}, {"use_temporal": False}, {"encoder_type": "dp3"}, {"use_canonical": False}]
)
def test_point_order_does_not_matter(kw):
    gen = torch.Generator().manual_seed(3)
    enc = _enc(FETCH, 8, **kw)
    pts, state = _inputs(2, 40, FETCH, gen)
    perm = torch.randperm(40, generator=gen)
    torch.testing.assert_close(enc(pts[:, :, perm], state).cond, enc(pts, state).cond)


def test_temporal_off_is_refused_where_there_are_no_temporal_layers():
    with pytest.raises(ValueError, match="n_obs_steps=1"):
        _enc(FETCH, 8, encoder_type="dp3", use_temporal=False)


def test_float32_and_backward():
    gen = torch.Generator().manual_seed(4)
    enc = _enc(FETCH, 8).float()
    pts, state = _inputs(2, 40, FETCH, gen)
    pts, state = pts.float().requires_grad_(True), state.float()
    out = enc(pts, state)
    assert out.cond.dtype == torch.float32
    out.cond.square().sum().backward()
    assert torch.isfinite(pts.grad).all()
    assert all(torch.isfinite(p.grad).all() for p in enc.parameters() if p.grad is not None)


@pytest.mark.parametrize(
    "case", ["all points equal", "collinear", "planar", "fewer points than k", "duplicates"]
)
def test_degenerate_clouds_give_finite_output(case):
    gen = torch.Generator().manual_seed(5)
    enc = _enc(FETCH, 8)
    n = 3 if case == "fewer points than k" else 32
    base = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    if case == "all points equal":
        base = torch.full((n, 3), 0.3, dtype=torch.float64)
    elif case == "collinear":
        base = torch.linspace(0, 1, n, dtype=torch.float64)[:, None] * torch.tensor(
            [1.0, -1.0, 0.5], dtype=torch.float64
        )
    elif case == "planar":
        base[:, 2] = 0.1
    elif case == "duplicates":
        base = base[:4].repeat(8, 1)
    pts = base.expand(1, 2, n, 3).clone().requires_grad_(True)
    out = enc(pts, torch.zeros(1, 2, 8, dtype=torch.float64))
    assert torch.isfinite(out.cond).all() and torch.isfinite(out.rotation).all()
    assert abs(float(torch.linalg.det(out.rotation.detach())) - 1) < 1e-9
    out.cond.sum().backward()
    assert torch.isfinite(pts.grad).all()


def test_bad_input_raises_named_errors():
    enc = _enc(FETCH, 8)
    pts, state = _inputs(2, 20, FETCH, torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match=r"observation.points must be \(B, m, N, 3\)"):
        enc(pts[..., :2], state)
    with pytest.raises(ValueError, match="m=1 frames but n_obs_steps=2"):
        enc(pts[:, :1], state[:, :1])
    with pytest.raises(ValueError, match="empty"):
        enc(pts[:, :, :0], state)
    with pytest.raises(ValueError, match="observation.state must be"):
        enc(pts, state[..., :7])
    with pytest.raises(ValueError, match=r"state_layout.*7 != 8"):
        CurveFlowEncoder(n_obs_steps=2, state_dim=8, state_layout=["position:3", "scalar:4"])
    with pytest.raises(ValueError, match="encoder_type"):
        CurveFlowEncoder(n_obs_steps=2, state_dim=8, state_layout=FETCH, encoder_type="pointnet")


def test_from_config_builds_what_the_keyword_constructor_builds():
    from lerobot_curveflow.configuration_curveflow import CurveFlowConfig
    from lerobot_curveflow.modeling_curveflow import _encoder_from_config

    cfg = CurveFlowConfig(
        device="cpu", encoder_type="equivariant", canonical_network="dgcnn", canonical_window=True,
        canonical_num_points=12, canonical_origin="centroid", position_scale=0.25, encoder_scalar_dim=8,
        encoder_vector_dim=4, encoder_num_layers=1, encoder_k_neighbors=6, encoder_k_temporal=3,
        encoder_num_rbf=5, encoder_rbf_cutoff=2.0, encoder_point_coords=False, canonical_channels=4,
        state_layout=FETCH, use_temporal=False, encoder_num_heads=1, encoder_feature_attention=False,
        encoder_temporal_consensus=False, canonical_layers=1,
    )  # fmt: skip
    torch.manual_seed(0)
    enc = _encoder_from_config(cfg, state_dim=8)
    torch.manual_seed(0)
    ref = CurveFlowEncoder(
        n_obs_steps=2, state_dim=8, state_layout=FETCH, encoder_type="equivariant", canonical_group="so2",
        canonical_origin="centroid", canonical_network="dgcnn", canonical_window=True, canonical_num_points=12,
        position_scale=0.25, scalar_dim=8, vector_dim=4, num_layers=1, num_heads=1, k_neighbors=6,
        k_temporal=3, num_rbf=5, rbf_cutoff=2.0, point_coords=False, canonical_channels=4, canonical_layers=1,
        use_temporal=False, feature_attention=False, temporal_consensus=False,
    )  # fmt: skip
    assert not enc.use_temporal and len(enc.canonicalizer.convs) == 1
    assert (enc.canonical_origin, enc.canonical_window, enc.canonical_num_points) == ("centroid", True, 12)
    assert enc.position_scale == 0.25 and enc.out_dim == ref.out_dim
    a, b = enc.state_dict(), ref.state_dict()
    assert list(a) == list(b) and all(torch.equal(a[k], b[k]) for k in a)
    pts, state = _inputs(2, 20, FETCH, torch.Generator().manual_seed(1))
    torch.testing.assert_close(
        enc.float()(pts.float(), state.float()).cond, ref.float()(pts.float(), state.float()).cond
    )
    dp3 = _encoder_from_config(
        CurveFlowConfig(device="cpu", dp3_channels=[8, 16], dp3_out_channels=12, state_layout=FETCH),
        state_dim=8,
    )
    assert dp3.backbone.out_channels == 12 and dp3.backbone.mlp[3].out_features == 16


def test_values_are_not_scanned_inside_the_encoder():
    """Only shapes are checked here: NaN scans happen once where data enters (``validation.py``)."""
    enc = _enc(FETCH, 8)
    pts, state = _inputs(2, 20, FETCH, torch.Generator().manual_seed(0))
    bad_state = state.clone()
    bad_state[0, 0, 7] = float("nan")  # a scalar slice of the older frame: only row 0's cond is NaN
    cond = enc(pts, bad_state).cond
    assert torch.isnan(cond[0]).any() and torch.isfinite(cond[1]).all()


def test_from_config_needs_a_resolved_state_layout():
    from lerobot_curveflow.configuration_curveflow import CurveFlowConfig
    from lerobot_curveflow.modeling_curveflow import _encoder_from_config

    with pytest.raises(ValueError, match="state_layout is None"):
        _encoder_from_config(CurveFlowConfig(device="cpu"), state_dim=8)


@pytest.mark.parametrize("encoder_type", ["equivariant", "dp3"])
def test_state_direction_frame_is_exact_and_equivariant(encoder_type):
    """canonical_network='state': x axis = horizontal gripper -> goal direction, no network; cond invariant
    under yaw + translation in float64."""
    gen = torch.Generator().manual_seed(11)
    enc = _enc(FETCH, 8, canonical_group="so2", canonical_network="state", encoder_type=encoder_type)
    assert enc.canonicalizer is None
    pts, state = _inputs(3, 40, FETCH, gen)
    out = enc(pts, state)
    heading = state[:, -1, 3:6] - state[:, -1, 0:3]
    heading[:, 2] = 0
    torch.testing.assert_close(out.rotation[..., 0], heading / heading.norm(dim=-1, keepdim=True))
    torch.testing.assert_close(
        out.rotation[..., 2], torch.tensor([0.0, 0, 1], dtype=torch.float64).expand(3, 3)
    )
    g, t = random_yaw(3, generator=gen), torch.randn(3, 3, generator=gen, dtype=torch.float64)
    out_g = enc(*_move(pts, state, FETCH, g, t))
    assert (out_g.cond - out.cond).norm() / out.cond.norm() < 1e-12
    torch.testing.assert_close(out_g.rotation, g @ out.rotation, rtol=0, atol=1e-12)


@pytest.mark.parametrize("encoder_type", ["equivariant", "dp3"])
def test_gripper_yaw_frame_with_one_position_is_exact_and_equivariant(encoder_type):
    """canonical_network='state' on a state with one position (Kinova): x axis = the horizontal part of the
    tool rotation's first column, its second column where the first is vertical; equivariant in float64."""
    gen = torch.Generator().manual_seed(12)
    enc = _enc(
        KINOVA,
        13,
        canonical_group="so2",
        canonical_network="state",
        canonical_origin="state",
        encoder_type=encoder_type,
    )
    assert enc.canonicalizer is None
    pts, state = _inputs(3, 40, KINOVA, gen)
    # Sample 2: the tool's x axis straight down, so its y axis gives the yaw.
    state[2, -1, 3:6] = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
    state[2, -1, 6:9] = torch.tensor([0.6, 0.8, 0.0], dtype=torch.float64)
    out = enc(pts, state)
    heading = state[:, -1, 3:6].clone()
    heading[2] = state[2, -1, 6:9]
    heading[:, 2] = 0
    torch.testing.assert_close(out.rotation[..., 0], heading / heading.norm(dim=-1, keepdim=True))
    torch.testing.assert_close(out.frame.origin, state[:, -1, 0:3])
    g, t = random_yaw(3, generator=gen), torch.randn(3, 3, generator=gen, dtype=torch.float64)
    out_g = enc(*_move(pts, state, KINOVA, g, t))
    assert (out_g.cond - out.cond).norm() / out.cond.norm() < 1e-12
    torch.testing.assert_close(out_g.rotation, g @ out.rotation, rtol=0, atol=1e-12)
    # The tool turned about the vertical by a: the frame turns by a, the points stay put.
    turned = state.clone()
    a = random_yaw(3, generator=gen)
    rot = turned[:, -1, 3:9].reshape(3, 2, 3).transpose(1, 2)
    turned[:, -1, 3:9] = (a @ rot).transpose(1, 2).reshape(3, 6)
    torch.testing.assert_close(enc(pts, turned).rotation, a @ out.rotation, rtol=0, atol=1e-12)


def test_state_direction_frame_needs_so2_and_two_positions():
    with pytest.raises(ValueError, match="canonical_network='state' needs"):
        _enc(FETCH, 8, canonical_group="se3", canonical_network="state")
    with pytest.raises(ValueError, match="canonical_network='state' needs"):
        _enc(["position:3", "scalar:5"], 8, canonical_group="so2", canonical_network="state")
    with pytest.raises(ValueError, match="or a 'rotation6d:6' slice"):
        _enc(KINOVA, 13, canonical_group="se3", canonical_network="state")
    with pytest.raises(ValueError, match="canonical_network must be one of"):
        _enc(FETCH, 8, canonical_network="mlp")
