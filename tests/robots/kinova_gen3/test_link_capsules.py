"""The Gen3's link capsules from its joint angles are the twin's own geoms, placed by MuJoCo (float64)."""

import mujoco
import numpy as np
import pytest
import torch

from lerobot_curveflow.robots.kinova_gen3 import twin_model
from lerobot_curveflow.robots.kinova_gen3.link_capsules import CAPSULE_NAMES, link_capsules, link_frames


def tool_position(joints: torch.Tensor) -> torch.Tensor:
    """The pinch (3,) from link 7's frame: the flange offset, then TCP_OFFSET along the flipped flange z."""
    rots, origins = link_frames(joints)
    flange = origins[-1] + rots[-1] @ torch.tensor(twin_model.FLANGE_OFFSET, dtype=joints.dtype)
    return flange - twin_model.TCP_OFFSET * rots[-1][:, 2]


def _twin_at(q: np.ndarray) -> tuple[mujoco.MjModel, mujoco.MjData]:
    model = mujoco.MjModel.from_xml_string(twin_model.scene_xml(camera_to_base=np.eye(4)))
    data = mujoco.MjData(model)
    for name, angle in zip(twin_model.JOINT_NAMES, q):
        data.qpos[model.jnt_qposadr[model.joint(name).id]] = angle
    mujoco.mj_kinematics(model, data)
    return model, data


def _geom_ends(model, data, geom: int) -> np.ndarray:
    """(2, 3): the two ends of a capsule's or cylinder's axis in the world frame."""
    axis = data.geom_xmat[geom].reshape(3, 3)[:, 2] * model.geom_size[geom][1]
    return np.stack([data.geom_xpos[geom] - axis, data.geom_xpos[geom] + axis])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_capsules_are_the_twins_geoms_where_mujoco_puts_them(seed):
    q = np.random.default_rng(seed).uniform(-np.pi, np.pi, 7)
    model, data = _twin_at(q)
    starts, ends, radii = link_capsules(torch.tensor(q, dtype=torch.float64))
    assert starts.shape == ends.shape == (len(CAPSULE_NAMES), 3) and radii.shape == (len(CAPSULE_NAMES),)
    for c, name in enumerate(CAPSULE_NAMES):
        if name == "base":
            geom = model.geom("base").id
        else:  # the link body's one geom
            geom = int(np.flatnonzero(model.geom_bodyid == model.body(name).id)[0])
        want = _geom_ends(model, data, geom)
        got = np.stack([starts[c].numpy(), ends[c].numpy()])
        # the same segment, whichever end MuJoCo's axis starts at
        err = min(np.abs(got - want).max(), np.abs(got[::-1] - want).max())
        assert err < 1e-9, (name, err)
        assert radii[c].item() == pytest.approx(model.geom_size[geom][0], abs=1e-12), name
    pinch = data.site_xpos[model.site(twin_model.TCP_SITE).id]
    np.testing.assert_allclose(tool_position(torch.tensor(q, dtype=torch.float64)).numpy(), pinch, atol=1e-9)


def test_batched_joints_give_each_frame_its_own_capsules():
    q = torch.tensor(np.random.default_rng(3).uniform(-2, 2, (4, 5, 7)))
    starts, ends, _ = link_capsules(q)
    assert starts.shape == (4, 5, 8, 3)
    alone, _, _ = link_capsules(q[2, 3])
    assert torch.allclose(starts[2, 3], alone, atol=1e-12) and torch.allclose(
        ends[2, 3], link_capsules(q[2, 3])[1]
    )


def test_wrong_number_of_joints_is_named():
    with pytest.raises(ValueError, match="7 joint angles"):
        link_capsules(torch.zeros(6))
