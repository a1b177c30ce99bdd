"""The Kinova Gen3's links as capsules in the base frame, placed by its joint angles (batched, in torch).

Forward kinematics of the twin's chain (``twin_model.GEN3_JOINTS``): link i's frame is link i-1's moved by
the joint's offset, turned about x by its fixed angle, then about its own z by the joint angle; each link is
a capsule from its joint to the next one (link 7's to the tool flange), as in the twin's MJCF. The base
column is a capsule too. The gripper has no capsule of its own: its points show the grasp. Link 7's capsule
ends at the flange, so its round end (radius 36 mm, plus the filter's margin) covers the first ~4-5 cm of
the gripper's body; the fingers (from 67 mm past the flange) and the object between them are kept.

These are what ``pointcloud/self_filter.py`` removes from a cloud, so that the points go to the scene. On a
real arm the capsules are the twin's, not the vendor's link meshes: the filter's margin has to cover the
difference, which was not measured on an arm.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .twin_model import FLANGE_OFFSET, GEN3_JOINTS

NUM_JOINTS = len(GEN3_JOINTS)
# The base column under joint 1 (the twin's "base" geom: a cylinder of radius 0.05 m from z 0 to 0.15 m).
BASE_CAPSULE = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.15), 0.05)
CAPSULE_NAMES = ("base", *(f"link_{i + 1}" for i in range(NUM_JOINTS)))


def _rot_x(angle: float, *, dtype, device) -> Tensor:
    c, s = torch.cos(torch.tensor(angle, dtype=dtype)), torch.sin(torch.tensor(angle, dtype=dtype))
    one, zero = torch.ones((), dtype=dtype), torch.zeros((), dtype=dtype)
    return torch.stack(
        [torch.stack([one, zero, zero]), torch.stack([zero, c, -s]), torch.stack([zero, s, c])]
    ).to(device)


def _rot_z(angle: Tensor) -> Tensor:
    """(...,) angles -> (..., 3, 3) rotations about z."""
    c, s = torch.cos(angle), torch.sin(angle)
    one, zero = torch.ones_like(angle), torch.zeros_like(angle)
    return torch.stack(
        [torch.stack([c, -s, zero], -1), torch.stack([s, c, zero], -1), torch.stack([zero, zero, one], -1)],
        -2,
    )


def link_frames(joints: Tensor) -> tuple[Tensor, Tensor]:
    """Joint angles (..., 7) rad -> each link's frame in the base frame: rotations (..., 7, 3, 3), origins (..., 7, 3)."""
    if joints.shape[-1] != NUM_JOINTS:
        raise ValueError(f"expected the Gen3's {NUM_JOINTS} joint angles (..., 7), got {tuple(joints.shape)}")
    dtype, device = joints.dtype, joints.device
    rot = torch.eye(3, dtype=dtype, device=device).expand(*joints.shape[:-1], 3, 3)
    origin = torch.zeros(*joints.shape[:-1], 3, dtype=dtype, device=device)
    rots, origins = [], []
    for i, (offset, rx, *_rest) in enumerate(GEN3_JOINTS):
        origin = origin + rot @ torch.tensor(offset, dtype=dtype, device=device)
        rot = rot @ _rot_x(rx, dtype=dtype, device=device) @ _rot_z(joints[..., i])
        rots.append(rot)
        origins.append(origin)
    return torch.stack(rots, -3), torch.stack(origins, -2)


def link_capsules(joints: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Joint angles (..., 7) rad -> capsules: starts (..., 8, 3), ends (..., 8, 3), radii (8,) m.

    In ``CAPSULE_NAMES`` order: the base column, then links 1-7 (each from its joint to the next joint, link
    7's to the tool flange).
    """
    rots, origins = link_frames(joints)
    dtype, device = joints.dtype, joints.device
    child = torch.tensor(
        [GEN3_JOINTS[i + 1][0] for i in range(NUM_JOINTS - 1)] + [FLANGE_OFFSET], dtype=dtype, device=device
    )  # (7, 3): each link's far end in its own frame
    ends = origins + (rots @ child[..., None])[..., 0]
    lead = joints.shape[:-1]
    base_start = torch.tensor(BASE_CAPSULE[0], dtype=dtype, device=device).expand(*lead, 1, 3)
    base_end = torch.tensor(BASE_CAPSULE[1], dtype=dtype, device=device).expand(*lead, 1, 3)
    radii = torch.tensor([BASE_CAPSULE[2], *(j[4] for j in GEN3_JOINTS)], dtype=dtype, device=device)
    return torch.cat([base_start, origins], -2), torch.cat([base_end, ends], -2), radii


__all__ = ["CAPSULE_NAMES", "NUM_JOINTS", "link_capsules", "link_frames"]
