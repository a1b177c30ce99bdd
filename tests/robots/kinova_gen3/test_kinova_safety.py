"""Properties of the Kinova safety layer (pure NumPy, float64, random rotations)."""

import math

import numpy as np
import pytest

from lerobot_curveflow.robots.kinova_gen3.safety import (
    SafetyLimits,
    UnsafeActionError,
    Watchdog,
    clamp_tilt,
    limit_position_step,
    limit_rotation_step,
    make_safe,
    rotation_angle,
    rotation_from_6d,
    rotation_to_6d,
    tilt_angle,
)


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@pytest.fixture
def limits():
    return SafetyLimits(
        workspace_min=np.array([0.2, -0.4, 0.01]),
        workspace_max=np.array([0.8, 0.4, 0.5]),
        max_tilt=math.radians(45),
        max_position_step=0.03,
        max_rotation_step=math.radians(10),
    )


def test_rotation6d_round_trip_and_gram_schmidt():
    rng = np.random.default_rng(0)
    for _ in range(50):
        rot = random_rotation(rng)
        np.testing.assert_allclose(rotation_from_6d(rotation_to_6d(rot)), rot, atol=1e-12)
        # Scaled, skewed columns map to the same rotation (first column direction kept, plane kept).
        r6 = rotation_to_6d(rot)
        noisy = np.concatenate([2.5 * r6[:3], 0.7 * r6[3:] + 0.3 * r6[:3]])
        out = rotation_from_6d(noisy)
        np.testing.assert_allclose(out, rot, atol=1e-12)
        np.testing.assert_allclose(out.T @ out, np.eye(3), atol=1e-12)
        assert np.linalg.det(out) == pytest.approx(1.0)


@pytest.mark.parametrize("r6", [np.zeros(6), np.array([1.0, 0, 0, 2.0, 0, 0]), np.ones(5)])
def test_rotation6d_degenerate_raises(r6):
    with pytest.raises(UnsafeActionError):
        rotation_from_6d(r6)


def test_clamp_tilt_boundary_and_yaw_kept():
    rng = np.random.default_rng(1)
    max_tilt = math.radians(30)
    for _ in range(100):
        rot = random_rotation(rng)
        out, clamped = clamp_tilt(rot, max_tilt=max_tilt)
        assert clamped == (tilt_angle(rot) > max_tilt)
        assert tilt_angle(out) <= max_tilt + 1e-9
        if clamped:
            assert tilt_angle(out) == pytest.approx(max_tilt, abs=1e-9)
            # The smallest correction: exactly the excess tilt.
            assert rotation_angle(out, rot) == pytest.approx(tilt_angle(rot) - max_tilt, abs=1e-9)
        else:
            np.testing.assert_array_equal(out, rot)


def test_limit_steps_never_exceed_and_keep_direction():
    rng = np.random.default_rng(2)
    for _ in range(100):
        a, b = rng.normal(size=3), rng.normal(size=3)
        out, clamped = limit_position_step(a, b, max_step=0.1)
        assert np.linalg.norm(out - b) <= 0.1 + 1e-12
        assert clamped == (np.linalg.norm(a - b) > 0.1)
        if clamped:  # on the segment towards the target
            np.testing.assert_allclose(np.cross(out - b, a - b), 0.0, atol=1e-12)
        ra, rb = random_rotation(rng), random_rotation(rng)
        rout, rclamped = limit_rotation_step(ra, rb, max_angle=0.2)
        assert rotation_angle(rout, rb) <= 0.2 + 1e-9
        if rclamped:  # on the geodesic: the rest of the way is the remaining angle
            assert rotation_angle(rout, rb) + rotation_angle(rout, ra) == pytest.approx(
                rotation_angle(ra, rb), abs=1e-7
            )


def test_make_safe_reports_every_clamp(limits):
    down = np.diag([1.0, -1.0, -1.0])
    cur = np.array([0.5, 0.0, 0.2])
    ok = make_safe(
        position=cur + 0.01,
        rotation=down,
        gripper=0.5,
        current_position=cur,
        current_rotation=down,
        limits=limits,
    )
    assert not ok.clamped and ok.gripper == 0.5
    np.testing.assert_allclose(ok.position, cur + 0.01)

    tilted = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]) @ down  # 90 deg tilt
    bad = make_safe(
        position=np.array([2.0, 0.0, -1.0]),
        rotation=tilted,
        gripper=1.7,
        current_position=cur,
        current_rotation=down,
        limits=limits,
    )
    assert set(bad.clamps) == {"workspace", "orientation", "position_step", "rotation_step", "gripper"}
    assert np.all(bad.position >= limits.workspace_min) and np.all(bad.position <= limits.workspace_max)
    assert np.linalg.norm(bad.position - cur) <= limits.max_position_step + 1e-12
    assert tilt_angle(bad.rotation) <= limits.max_tilt + 1e-9
    assert rotation_angle(bad.rotation, down) <= limits.max_rotation_step + 1e-9
    assert bad.gripper == limits.gripper_max


def test_limits_validation():
    with pytest.raises(ValueError, match="empty workspace"):
        SafetyLimits(
            workspace_min=np.ones(3),
            workspace_max=np.zeros(3),
            max_tilt=1.0,
            max_position_step=0.1,
            max_rotation_step=0.1,
        )


def test_watchdog_trips_once_after_timeout_and_rearms():
    wd = Watchdog(periods=3, period_s=0.05)
    assert not wd.check(100.0)  # never armed: nothing to watch
    wd.arm(0.0)
    assert not wd.check(0.15)
    assert wd.check(0.16)
    assert wd.tripped and not wd.check(1.0)
    wd.arm(1.0)
    assert not wd.tripped and not wd.check(1.1)


def test_arm_outside_limits_moves_back_one_step_at_a_time(limits):
    """Starting outside the box and the cone (Kortex Home points the tool forward), no command jumps."""
    home = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # tool z horizontal: 90 deg tilt
    down = np.diag([1.0, -1.0, -1.0])
    cur = np.array([0.576, 0.0, 0.6])  # above the 0.5 m ceiling
    pos, rot = cur, home
    for _ in range(30):
        cmd = make_safe(
            position=np.array([0.5, 0.0, 0.2]),
            rotation=down,
            gripper=0.5,
            current_position=pos,
            current_rotation=rot,
            limits=limits,
        )
        assert np.linalg.norm(cmd.position - pos) <= limits.max_position_step + 1e-12
        assert rotation_angle(cmd.rotation, rot) <= limits.max_rotation_step + 1e-9
        assert tilt_angle(cmd.rotation) <= max(tilt_angle(rot), limits.max_tilt) + 1e-9
        pos, rot = cmd.position, cmd.rotation  # a perfect tracker
    np.testing.assert_allclose(pos, [0.5, 0.0, 0.2], atol=1e-9)
    assert rotation_angle(rot, down) < 1e-6


def test_rotation6d_is_the_policys_convention_and_gram_schmidt():
    """The NumPy 6-D helpers equal geometry/rotations.py (what the policy's layouts use) in float64.

    Both take the first two COLUMNS and orthonormalise them in that order; they differ only on degenerate
    input, where the safety layer raises and the policy's ``gram_schmidt`` falls back to a fixed frame.
    """
    import torch

    from lerobot_curveflow.geometry.rotations import matrix_to_rotation6d, rotation6d_to_matrix

    rng = np.random.default_rng(7)
    for _ in range(200):
        rot = random_rotation(rng)
        np.testing.assert_array_equal(
            rotation_to_6d(rot), matrix_to_rotation6d(torch.from_numpy(rot)).numpy()
        )
        # Arbitrary (non-orthonormal, unnormalised) predictions, columns from 1e-3 to 1e2 in length.
        r6 = rng.normal(size=6) * np.repeat(10.0 ** rng.uniform(-3, 2, size=2), 3)
        np.testing.assert_allclose(
            rotation_from_6d(r6), rotation6d_to_matrix(torch.from_numpy(r6)).numpy(), rtol=0, atol=1e-12
        )
    degenerate = np.array([1.0, 0, 0, 2.0, 0, 0])
    with pytest.raises(UnsafeActionError):
        rotation_from_6d(degenerate)
    fallback = rotation6d_to_matrix(torch.from_numpy(degenerate)).numpy()
    np.testing.assert_allclose(fallback.T @ fallback, np.eye(3), atol=1e-12)
