"""Canonicaliser (eq. 11-12): R(g x) = R_g R(x), det R = +1, invariant canonical points, degenerate clouds."""

import itertools

import pytest
import torch

from lerobot_curveflow.geometry.canonical import Canonicalizer
from lerobot_curveflow.geometry.rotations import random_rotation, random_yaw


def _net(group="se3", seed=0, network="dgcnn"):
    torch.manual_seed(seed)
    return Canonicalizer(group=group, network=network, hidden_channels=8, k_neighbors=8).double()


def _cloud(b, n, gen):
    return torch.randn(b, n, 3, generator=gen, dtype=torch.float64) * torch.tensor(
        [1.0, 0.6, 0.3], dtype=torch.float64
    )


@pytest.mark.parametrize("network", ["dgcnn", "pointnet"])
@pytest.mark.parametrize("seed", range(6))
def test_rotation_equivariant_and_points_invariant(seed, network):
    gen = torch.Generator().manual_seed(seed)
    net = _net(seed=seed, network=network)
    x = _cloud(4, 64, gen)
    g, t = random_rotation(4, generator=gen), torch.randn(4, 3, generator=gen, dtype=torch.float64)
    gx = x @ g.transpose(1, 2) + t[:, None]
    r, o = net(x)
    rg, og = net(gx)
    torch.testing.assert_close(rg, g @ r, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(og, (g @ o.unsqueeze(-1)).squeeze(-1) + t)
    torch.testing.assert_close(torch.linalg.det(r), torch.ones(4, dtype=torch.float64))
    torch.testing.assert_close(o, x.mean(1))
    cn, cn_g = (x - o[:, None]) @ r, (gx - og[:, None]) @ rg
    rel = (cn - cn_g).norm() / cn.norm()
    assert rel < 1e-6


@pytest.mark.parametrize("network", ["dgcnn", "pointnet"])
@pytest.mark.parametrize("seed", range(3))
def test_so2_group_is_yaw_only_and_yaw_equivariant(seed, network):
    gen = torch.Generator().manual_seed(seed)
    net = _net("so2", seed, network)
    x = _cloud(3, 64, gen)
    g, t = random_yaw(3, generator=gen), torch.randn(3, 3, generator=gen, dtype=torch.float64)
    r, _ = net(x)
    rg, _ = net(x @ g.transpose(1, 2) + t[:, None])
    torch.testing.assert_close(rg, g @ r)
    torch.testing.assert_close(r[..., 2], torch.tensor([0.0, 0, 1], dtype=torch.float64).expand(3, 3))


@pytest.mark.parametrize("network", ["dgcnn", "pointnet"])
def test_a_given_origin_is_used_and_moves_with_the_cloud(network):
    gen = torch.Generator().manual_seed(3)
    net = _net(network=network)
    x = _cloud(3, 40, gen)
    o = x[:, 5] + 0.1  # e.g. a gripper near the cloud
    g, t = random_rotation(3, generator=gen), torch.randn(3, 3, generator=gen, dtype=torch.float64)
    r, o_out = net(x, origin=o)
    assert torch.equal(o_out, o)
    rg, _ = net(x @ g.transpose(1, 2) + t[:, None], origin=(g @ o.unsqueeze(-1)).squeeze(-1) + t)
    torch.testing.assert_close(rg, g @ r, rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="origin must be"):
        net(x, origin=o[:2])


def test_order_of_points_does_not_matter():
    gen = torch.Generator().manual_seed(0)
    net = _net()
    x = _cloud(2, 50, gen)
    r, o = net(x)
    rp, op = net(x[:, torch.randperm(50, generator=gen)])
    torch.testing.assert_close(rp, r)
    torch.testing.assert_close(op, o)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_degenerate_clouds_give_rotations(dtype):
    gen = torch.Generator().manual_seed(0)
    line = torch.linspace(-1, 1, 32, dtype=dtype)[:, None] * torch.tensor([1.0, 2.0, -0.5], dtype=dtype)
    plane = torch.cat([torch.rand(32, 2, generator=gen, dtype=dtype), torch.zeros(32, 1, dtype=dtype)], -1)
    clouds = {
        "all points equal": torch.full((32, 3), 0.7, dtype=dtype),
        "collinear": line,
        "planar": plane,
        "fewer points than k": torch.randn(3, 3, generator=gen, dtype=dtype),
        "one point": torch.ones(1, 3, dtype=dtype),
        "duplicates": torch.randn(4, 3, generator=gen, dtype=dtype).repeat(8, 1),
    }
    for (name, c), network in itertools.product(clouds.items(), ["dgcnn", "pointnet"]):
        net = _net(network=network).to(dtype)
        x = c.unsqueeze(0).requires_grad_(True)
        r, o = net(x)
        assert torch.isfinite(r).all() and torch.isfinite(o).all(), name
        eye = torch.eye(3, dtype=dtype)
        assert torch.allclose(r[0].T @ r[0], eye, atol=1e-5), name
        assert abs(float(torch.linalg.det(r[0].detach())) - 1.0) < 1e-5, name
        r.sum().backward()
        assert torch.isfinite(x.grad).all(), name


def test_collinear_cloud_canonical_points_are_invariant():
    """The frame of a line is ambiguous about the line, but its canonical points are not.

    The points are spaced unevenly: a line symmetric about its centroid is mapped onto itself by a half turn
    that flips it, so an equivariant network must output r1 = 0 there and the frame is rounding noise.
    """
    net = _net()
    d = torch.tensor([1.0, 2.0, -0.5], dtype=torch.float64)
    t = torch.linspace(0, 1, 20, dtype=torch.float64) ** 2 * 2 - 1
    x = (t[:, None] * d).unsqueeze(0)
    g = random_rotation(1, generator=torch.Generator().manual_seed(5))
    r, o = net(x)
    rg, og = net(x @ g.transpose(1, 2))
    torch.testing.assert_close(
        (x - o[:, None]) @ r, (x @ g.transpose(1, 2) - og[:, None]) @ rg, atol=1e-9, rtol=0
    )


def test_bad_input():
    net = _net()
    with pytest.raises(ValueError, match="empty"):
        net(torch.zeros(1, 0, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        net(torch.zeros(1, 5, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="canonical_group"):
        Canonicalizer(group="so3x")
    with pytest.raises(ValueError, match="canonical_network"):
        Canonicalizer(network="pointnet++")


@pytest.fixture(scope="module")
def push_episode():
    """Clouds (T, 2, 256, 3) and states (T, 2, 8) of the observation windows of one Push expert episode."""
    import numpy as np

    from lerobot_curveflow.envs.experts import make_expert
    from lerobot_curveflow.envs.fetch import FetchPointCloudEnv

    env = FetchPointCloudEnv(task="push", num_points=256, render_mode=None)
    expert = make_expert("push")
    pts, st = [], []
    try:
        obs, _ = env.reset(seed=500)
        for _ in range(30):
            pts.append(obs["points"])
            st.append(obs["agent_pos"])
            obs, *_ = env.step(expert(env.privileged_obs()))
    finally:
        env.close()
    p = torch.from_numpy(np.stack(pts)).double()
    s = torch.from_numpy(np.stack(st)).double()
    return torch.stack([p[:-1], p[1:]], 1), torch.stack([s[:-1], s[1:]], 1)


def _step_angles(rot):
    rel = rot[:-1].transpose(-1, -2) @ rot[1:]
    return torch.rad2deg(torch.arccos(((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)))


def test_policy_frame_is_steadier_than_the_papers_on_recorded_clouds(push_episode):
    """Measured on a real expert episode (40 ms between windows), at initialisation: the policy's frames (yaw
    at the gripper, from the VN network or from the state's gripper -> goal direction) turn less per step
    than the paper's (SE(3) at the centroid), and keep gravity exactly."""
    from lerobot_curveflow.geometry.encoder import CurveFlowEncoder

    pts, state = push_episode
    medians = {}
    for name, kw in {
        "paper": dict(canonical_group="se3", canonical_origin="centroid", canonical_network="dgcnn"),
        "policy": dict(canonical_group="so2", canonical_origin="state", canonical_network="pointnet"),
        "state": dict(canonical_group="so2", canonical_origin="state", canonical_network="state"),
    }.items():
        per_seed = []
        for seed in range(3):
            torch.manual_seed(seed)
            enc = CurveFlowEncoder(n_obs_steps=2, state_dim=8, state_layout=["position:3", "position:3", "scalar:2"],
                                   encoder_type="dp3", position_scale=0.1, canonical_channels=8, **kw).double()  # fmt: skip
            with torch.no_grad():
                rot = enc.canonical_frame(pts, state).rotation
            per_seed.append(float(_step_angles(rot).median()))
            if name != "paper":
                torch.testing.assert_close(
                    rot[..., 2], torch.tensor([0.0, 0, 1], dtype=torch.float64).expand(len(rot), 3)
                )
        medians[name] = per_seed
    assert max(medians["policy"]) < min(medians["paper"]), medians
    assert max(medians["state"]) < min(medians["paper"]), medians


@pytest.mark.parametrize("seed", range(3))
def test_r1_starts_as_the_mean_of_the_cloud_about_the_origin(seed):
    """The head's initialisation: r1 = mean(x - o) + a small learned part, so an untrained frame is as
    steady as that mean (a large vector when the origin is not the centroid)."""
    gen = torch.Generator().manual_seed(seed)
    net = _net(seed=seed, network="pointnet")
    x = _cloud(4, 64, gen) + torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    o = torch.zeros(4, 3, dtype=torch.float64)  # the origin 1 unit below the cloud
    r = net.vectors(x - o[:, None])
    mean = (x - o[:, None]).mean(1)
    cos = torch.nn.functional.cosine_similarity(r[:, 0], mean, dim=-1)
    assert (cos > 0.95).all(), cos
