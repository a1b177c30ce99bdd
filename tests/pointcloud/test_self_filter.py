"""The self filter: exact capsule distances, its config and errors, and the depth step with it on the twin."""

import numpy as np
import pytest
import torch

from lerobot_curveflow.pointcloud.processor import (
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
    f = SelfFilter(robot="kinova_gen3", margin=0.02)
    with pytest.raises(ValueError, match="joint angles are values 10-16"):
        f.joints(torch.zeros(3, 10), num_clouds=3)
    with pytest.raises(ValueError, match="does not give 2 frame"):
        f.joints(torch.zeros(3, 17), num_clouds=2)
    bad = torch.zeros(1, 17)
    bad[0, 12] = float("nan")
    with pytest.raises(ValueError, match="not finite"):
        f.joints(bad, num_clouds=1)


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
    out = step({"observation": {key: depth[None], "observation.state": state[None]}})  # (B=1, T=2)
    want = step.points_from_depth({key: depth}, state=state)
    assert torch.equal(out["observation"]["observation.points"][0], want)
    assert torch.equal(out["observation"]["observation.state"][0], state)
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
