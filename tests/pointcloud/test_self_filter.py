"""The self filter: exact capsule distances, its config and errors, and the depth step with it on the twin."""

import numpy as np
import pytest
import torch
from lerobot.processor.pipeline import DataProcessorPipeline

from lerobot_curveflow.pointcloud.processor import (
    POINTS_EMPTY_KEY,
    DepthToPointsStep,
    depth_to_points_step_from_dataset_meta,
    write_pointcloud_meta,
)
from lerobot_curveflow.pointcloud.self_filter import SelfFilter, outside_capsules
from lerobot_curveflow.robots.kinova_gen3.link_capsules import link_capsules


def _one(points, a, b, r):
    p = torch.tensor(points, dtype=torch.float64)
    return outside_capsules(
        points=p,
        cloud=torch.zeros(len(p), dtype=torch.long),
        starts=torch.tensor([[a]], dtype=torch.float64),
        ends=torch.tensor([[b]], dtype=torch.float64),
        radii=torch.tensor([r], dtype=torch.float64),
    ).tolist()


def test_capsule_distance_exact_values():
    a, b, r = (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), 0.25
    # beside the segment, at its ends' caps (a point beyond an end is measured to that end), on the surface
    points = [
        (0.5, 0.2, 0.0), (0.5, 0.3, 0.0), (-0.2, 0.0, 0.1), (-0.2, 0.0, 0.2),
        (1.15, 0.2, 0.0), (1.15, 0.2, 0.1), (0.5, 0.0, 0.25),
    ]  # fmt: skip
    assert _one(points, a, b, r) == [False, True, False, True, False, True, False]
    # a segment of length 0 is a sphere
    assert _one([(0.0, 0.0, 0.24), (0.0, 0.26, 0.0)], a, a, r) == [False, True]


def test_both_paths_keep_exactly_the_points_off_the_capsules():
    """The dense (GPU) and ragged (CPU) calls against a brute-force distance to each capsule."""
    f = SelfFilter(robot="kinova_gen3", margin=0.01)
    joints = torch.tensor(np.random.default_rng(4).uniform(-2, 2, (3, 7)))
    starts, ends, radii = link_capsules(joints)
    # points scattered around each cloud's own arm, so that both sides of the surfaces are hit
    noise = torch.randn(3, 320, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    pts = starts.repeat_interleave(40, dim=1) + 0.06 * noise
    gap = torch.full((3, 320), float("inf"), dtype=torch.float64)  # distance beyond the nearest surface
    seg = torch.linspace(0, 1, 20001, dtype=torch.float64)[:, None]  # samples 2.5e-6 m apart or closer
    for k in range(3):
        for c in range(len(radii)):
            line = starts[k, c] + seg * (ends[k, c] - starts[k, c])
            gap[k] = torch.minimum(gap[k], torch.cdist(pts[k], line).min(1).values - radii[c])
    dense = f.keep_dense(points=pts, joints=joints)
    ragged = f.keep(points=pts.reshape(-1, 3), cloud=torch.arange(3).repeat_interleave(320), joints=joints)
    assert torch.equal(dense.reshape(-1), ragged) and 0.3 < float(dense.double().mean()) < 0.7, (
        dense.double().mean()
    )
    # kept exactly where the margin is exceeded, up to 1e-4 m of slack either side
    assert bool(dense[gap > 0.01 + 1e-4].all()) and not bool(dense[gap < 0.01 - 1e-4].any())


def test_each_cloud_is_filtered_by_its_own_capsules():
    starts = torch.tensor([[[0.0, 0, 0]], [[5.0, 0, 0]]], dtype=torch.float64)
    ends = starts + torch.tensor([0.0, 0, 1])
    pts = torch.tensor([[0.0, 0, 0.5], [0.0, 0, 0.5], [5.0, 0, 0.5]], dtype=torch.float64)
    keep = outside_capsules(
        points=pts, cloud=torch.tensor([0, 1, 1]), starts=starts, ends=ends, radii=torch.tensor([0.1])
    )
    assert keep.tolist() == [False, True, False]


def test_config_errors_name_the_problem():
    with pytest.raises(ValueError, match="unknown robot 'ur5'"):
        SelfFilter(robot="ur5")
    with pytest.raises(ValueError, match="in metres"):
        SelfFilter(robot="kinova_gen3", margin=10.0)
    for bad, words in (
        ({"robot": "kinova_gen3", "margin_m": 0.01}, "must be"),
        ({"robot": "kinova_gen3", "margin": None}, "number of metres"),
        ("kinova_gen3", "must be"),
    ):
        with pytest.raises(ValueError, match=words):
            SelfFilter.from_config(bad)
    f = SelfFilter(robot="kinova_gen3", margin=0.02)
    with pytest.raises(ValueError, match="joint angles at 10-16"):
        f.joints(torch.zeros(3, 10), lead=(3,))
    with pytest.raises(ValueError, match=r"expected \(\*\(2, 3\), >= 17\)"):
        f.joints(torch.zeros(3, 2, 17), lead=(2, 3))  # as many frames, in another order: refused
    bad = torch.zeros(2, 17)
    bad[1, 12] = float("nan")
    joints, placed = f.joints(bad, lead=(2,))
    assert joints.shape == (2, 7) and placed.tolist() == [True, False]
    with pytest.raises(ValueError, match="not this robot's state"):
        f.check_state_names([f"joint_{i}.pos" for i in range(8)], where="a joint-space dataset")
    f.check_state_names([*"x" * 10, *(f"joint_{i + 1}.pos" for i in range(7))], where="the Kinova's")


@pytest.fixture(scope="module")
def twin_frames():
    """Depth (2, 1, H, W) mm and state (2, 17) of the sorting twin at two arm poses, and its step's config."""
    from lerobot_curveflow.robots.kinova_gen3 import STATE_KEYS, KinovaGen3, KinovaGen3Config
    from lerobot_curveflow.robots.kinova_gen3.collect import CROP_MAX, CROP_MIN, PLANE_Z

    robot = KinovaGen3(KinovaGen3Config(twin_realtime=False))
    robot.connect()
    try:
        robot.backend.reset(seed=3)
        cam = robot.config.camera
        depths, states = [], []
        for joints_deg in ([0, 15, 180, 230, 0, 55, 90], [20, 40, 170, 250, 10, 70, 60]):
            robot.backend.move_joints(np.radians(joints_deg))
            obs = robot.get_observation()
            depths.append(torch.as_tensor(obs[f"{cam.name}_depth"][..., 0].astype(np.float32))[None])
            states.append(torch.tensor([obs[k] for k in STATE_KEYS], dtype=torch.float32))
        spec = {**robot.depth_to_points_camera_spec(), "key": "observation.images.front_depth"}
        config = dict(cameras=[spec], crop_min=list(CROP_MIN), crop_max=list(CROP_MAX), plane_z=PLANE_Z)
    finally:
        robot.disconnect()
    return torch.stack(depths), torch.stack(states), config


def _arm_distance(points: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
    """(N,) each point's distance beyond the nearest capsule's surface."""
    starts, ends, radii = link_capsules(state[10:17].double())
    p = points.double()[:, None]
    axis = ends - starts
    t = (((p - starts) * axis).sum(-1) / (axis * axis).sum(-1)).clamp(0, 1)
    gap = (p - starts - t[..., None] * axis).norm(dim=-1) - radii
    return gap.min(1).values


def test_the_step_drops_the_arm_and_keeps_the_scene(twin_frames):
    depth, state, config = twin_frames
    key = config["cameras"][0]["key"]
    plain = DepthToPointsStep(**config, num_points=256)
    filtered = DepthToPointsStep(
        **config, num_points=256, self_filter={"robot": "kinova_gen3", "margin": 0.01}
    )
    before = plain.points_from_depth({key: depth})
    after = filtered.points_from_depth({key: depth}, state=state)
    for i in range(2):
        near_before = int((_arm_distance(before[i], state[i]) < 0.01).sum())
        near_after = int((_arm_distance(after[i], state[i]) <= 0.01).sum())
        assert near_before > 60 and near_after == 0, (i, near_before, near_after)
        # what is left: the scene (table objects, gripper) spread over all 256 points
        assert len(torch.unique(after[i], dim=0)) == 256
    # each frame by its own state: swapping the states filters the other arm pose
    swapped = filtered.points_from_depth({key: depth}, state=state.flip(0))
    assert not torch.equal(swapped, after)


def test_the_step_reads_the_state_beside_the_depth(twin_frames):
    depth, state, config = twin_frames
    key = config["cameras"][0]["key"]
    step = DepthToPointsStep(**config, num_points=128, self_filter={"robot": "kinova_gen3"})
    # (B=2, T=2): each row's window with its own states (the second row's frames swapped)
    batch_depth, batch_state = torch.stack([depth, depth.flip(0)]), torch.stack([state, state.flip(0)])
    out = step({"observation": {key: batch_depth, "observation.state": batch_state}})
    points = out["observation"]["observation.points"]
    assert points.shape == (2, 2, 128, 3)
    want = step.points_from_depth({key: depth}, state=state)
    assert torch.equal(points[0], want) and torch.equal(points[1], want.flip(0))
    assert torch.equal(out["observation"]["observation.state"], batch_state)
    with pytest.raises(KeyError, match="needs 'observation.state'"):
        step({"observation": {key: depth}})
    with pytest.raises(KeyError, match="needs 'observation.state'"):
        step.points_from_depth({key: depth})


def test_the_filter_travels_with_the_dataset_meta(tmp_path, twin_frames):
    _, _, config = twin_frames
    step = DepthToPointsStep(**config, num_points=64, self_filter={"robot": "kinova_gen3", "margin": 0.015})
    write_pointcloud_meta(root=tmp_path, step=step)
    back = depth_to_points_step_from_dataset_meta(tmp_path)
    assert (
        back.self_filter == {"robot": "kinova_gen3", "margin": 0.015}
        and back.state_key == "observation.state"
    )
    plain = DepthToPointsStep(**config, num_points=64)
    assert "self_filter" not in plain.get_config() and plain.state_key is None


def test_a_live_frame_without_finite_joints_holds_and_training_raises(twin_frames):
    """A live frame whose joint angles are NaN cannot place the arm: its cloud is marked empty (the policy
    holds) and the other frames are filtered as usual; a dataset sample raises, naming the state."""
    depth, state, config = twin_frames
    key = config["cameras"][0]["key"]
    step = DepthToPointsStep(**config, num_points=64, self_filter={"robot": "kinova_gen3"})
    good = step({"observation": {key: depth[:1], "observation.state": state[:1]}})["observation"]
    bad_state = state[1:].clone()
    bad_state[0, 13] = float("nan")
    held = step({"observation": {key: depth[1:], "observation.state": bad_state}})["observation"]
    assert held[POINTS_EMPTY_KEY].tolist() == [True]
    assert torch.equal(held["observation.points"], good["observation.points"])  # the last valid cloud
    with pytest.raises(ValueError, match="non-finite joint angles in 'observation.state'"):
        step.points_from_depth({key: depth[1:]}, state=bad_state)


def test_a_saved_preprocessor_keeps_the_filter(tmp_path, twin_frames):
    _, _, config = twin_frames
    step = DepthToPointsStep(**config, num_points=64, self_filter={"robot": "kinova_gen3", "margin": 0.02})
    DataProcessorPipeline(steps=[step], name="pre").save_pretrained(tmp_path)
    (loaded,) = DataProcessorPipeline.from_pretrained(tmp_path, config_filename="pre.json").steps
    assert loaded.self_filter == {"robot": "kinova_gen3", "margin": 0.02}
    older = {k: v for k, v in step.get_config().items() if k != "self_filter"}  # saved before the filter
    assert DepthToPointsStep(**older).self_filter is None


def test_a_batch_with_frames_without_joints_keeps_the_others_as_alone(twin_frames):
    """Live frames [NaN joints, A, NaN joints, B]: the NaN rows are empty, A and B as each computed alone (the
    clouds renumbered past the empty rows)."""
    depth, state, config = twin_frames
    key = config["cameras"][0]["key"]
    step = DepthToPointsStep(**config, num_points=64, self_filter={"robot": "kinova_gen3"})
    nan_state = state[0].clone()
    nan_state[11] = float("nan")
    batch_state = torch.stack([nan_state, state[0], nan_state, state[1]])
    batch_depth = torch.stack([depth[0], depth[0], depth[1], depth[1]])
    points, empty = step.points_and_empty({key: batch_depth}, state=batch_state)
    assert empty.tolist() == [True, False, True, False]
    assert not bool(points[0].any()) and not bool(points[2].any())
    for row, i in ((1, 0), (3, 1)):
        alone, _ = step.points_and_empty({key: depth[i : i + 1]}, state=state[i : i + 1])
        assert torch.equal(points[row], alone[0])
