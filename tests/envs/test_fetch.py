"""Fetch point-cloud env: spaces, state content, cube exactness, variants, TimeLimit, EnvConfig for eval."""

import math
import os

import mujoco
import numpy as np
import pytest
import torch

from lerobot_curveflow.envs.fetch import CROP_MAX, CROP_MIN, SECTORS, FetchPointCloudEnv, make_fetch_env


@pytest.fixture(scope="module")
def env():
    e = FetchPointCloudEnv(task="push", num_points=256)
    yield e
    e.close()


def _cube_surface_error(e: FetchPointCloudEnv, points: np.ndarray) -> tuple[int, float]:
    gid = mujoco.mj_name2id(e.model, mujoco.mjtObj.mjOBJ_GEOM, "object0")
    R, c, h = e.data.geom_xmat[gid].reshape(3, 3), e.data.geom_xpos[gid], e.model.geom_size[gid]
    loc = (points - c) @ R
    near = np.all(np.abs(loc) < h + 0.003, axis=1)
    return int(near.sum()), float(np.min(np.abs(np.abs(loc[near]) - h), axis=1).max())


def test_spaces_and_observation(env):
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    assert info == {"is_success": False, "empty_view": False, "empty_view_frames": 0}
    assert obs["points"].shape == (256, 3) and obs["points"].dtype == np.float32
    raw = env.privileged_obs()
    np.testing.assert_allclose(obs["agent_pos"][:3], raw["observation"][:3])
    np.testing.assert_allclose(obs["agent_pos"][3:6], raw["desired_goal"])
    assert env.action_space.shape == (4,)
    lo, hi = np.array(CROP_MIN), np.array(CROP_MAX)
    assert np.all(obs["points"] >= lo - 1e-6) and np.all(obs["points"] <= hi + 1e-6)


def test_cube_points_lie_on_its_surface_below_1mm(env):
    env.reset(seed=5)
    spec = env.camera_spec()
    from lerobot_curveflow.pointcloud.depth import backproject, crop_mask

    pts, valid = backproject(depth=torch.from_numpy(env.last_depth)[None].double(), camera=spec)
    valid &= crop_mask(points=pts, box_min=list(CROP_MIN), box_max=list(CROP_MAX))
    n, err = _cube_surface_error(env, pts[0][valid[0]].numpy())
    assert n > 20 and err < 1e-3


def test_seeded_reset_is_deterministic(env):
    a, _ = env.reset(seed=11)
    b, _ = env.reset(seed=11)
    np.testing.assert_array_equal(a["points"], b["points"])
    c, _ = env.reset(seed=12)
    assert not np.allclose(a["agent_pos"][3:6], c["agent_pos"][3:6])


def test_bad_action_raises(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"\(4,\)"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([0, 0, math.nan, 0]))


@pytest.mark.parametrize("sector", ["train", "test"])
def test_sector_places_object_and_goal_in_sector(sector):
    e = FetchPointCloudEnv(task="push", sector=sector, num_points=64)
    lo, hi = SECTORS[sector]
    try:
        for seed in range(5):
            e.reset(seed=seed)
            raw = e.privileged_obs()
            for xy in (raw["observation"][3:5], raw["desired_goal"][:2]):
                rel = xy - e.table_centre
                ang = math.degrees(math.atan2(rel[1], rel[0])) % 360
                assert lo <= ang <= hi
    finally:
        e.close()


def test_orbited_camera_keeps_clouds_in_world_frame():
    e = FetchPointCloudEnv(task="push", camera_orbit_deg=30.0, num_points=512)
    try:
        e.reset(seed=5)
        base = FetchPointCloudEnv(task="push").camera_spec()
        moved = e.camera_spec()
        c = np.array([*e.table_centre, 0])
        p0, p1 = np.array(base.extrinsic)[:3, 3] - c, np.array(moved.extrinsic)[:3, 3] - c
        ang = math.degrees(math.atan2(p1[1], p1[0]) - math.atan2(p0[1], p0[0]))
        assert abs(ang - 30.0) < 1e-6 and abs(p1[2] - p0[2]) < 1e-9
        n, err = _cube_surface_error(e, e.step(np.zeros(4))[0]["points"].astype(np.float64))
        assert n > 5 and err < 2e-3  # float32 cloud
    finally:
        e.close()


def test_perturbation_hits_one_frame_in_two():
    clean = FetchPointCloudEnv(task="push", num_points=128)
    noisy = FetchPointCloudEnv(task="push", num_points=128, noise_std=0.01, perturb_every=2, perturb_phase=1)
    try:
        a, _ = clean.reset(seed=2)
        b, _ = noisy.reset(seed=2)
        np.testing.assert_array_equal(a["points"], b["points"])  # step 0: clean
        for t in range(1, 4):
            a = clean.step(np.zeros(4))[0]
            b = noisy.step(np.zeros(4))[0]
            assert np.array_equal(a["points"], b["points"]) == (t % 2 == 0)
    finally:
        clean.close()
        noisy.close()


def test_drop_fraction_keeps_n_points_from_the_clean_cloud():
    e = FetchPointCloudEnv(task="push", num_points=128, drop_fraction=0.5, perturb_every=1, perturb_phase=0)
    try:
        obs, _ = e.reset(seed=1)
        assert obs["points"].shape == (128, 3) and len(np.unique(obs["points"], axis=0)) <= 64
    finally:
        e.close()


def test_time_limit_and_render():
    e = make_fetch_env(task="reach", num_points=64, max_episode_steps=3)
    try:
        e.reset(seed=0)
        truncs = [e.step(np.zeros(4))[3] for _ in range(3)]
        assert truncs == [False, False, True]
        frame = e.render()
        assert frame.shape == (256, 256, 3) and frame.dtype == np.uint8
        assert e.unwrapped.metadata["render_fps"] == 25
    finally:
        e.close()


def test_env_config_for_lerobot_eval():
    from lerobot.envs.configs import EnvConfig
    from lerobot.envs.utils import env_to_policy_features, preprocess_observation

    import lerobot_curveflow  # noqa: F401

    cfg = EnvConfig.get_choice_class("curveflow_fetch")(task="reach", num_points=64, episode_length=4)
    feats = env_to_policy_features(cfg)
    assert feats["observation.points"].shape == (64, 3) and feats["observation.state"].shape == (8,)
    assert feats["action"].shape == (4,)
    envs = cfg.create_envs(n_envs=2)
    vec = envs["curveflow_fetch"][0]
    try:
        obs, _ = vec.reset(seed=[0, 1])
        batch = preprocess_observation(obs)
        assert batch["observation.points"].shape == (2, 64, 3) and batch["observation.state"].shape == (2, 8)
        assert vec.call("_max_episode_steps")[0] == 4
        assert list(vec.call("task_description"))[0].startswith("Move")
        _, _, _, _, info = vec.step(np.zeros((2, 4), dtype=np.float32))
        assert "is_success" in info
    finally:
        vec.close()
    with pytest.raises(ValueError, match="task"):
        EnvConfig.get_choice_class("curveflow_fetch")(task="slide")


def test_mocap_crosshair_is_not_in_the_depth(env):
    """Fetch's mocap body carries 2 m long crosshair boxes (a viewer aid): they must not become points."""
    from lerobot_curveflow.pointcloud.depth import backproject, crop_mask

    env.reset(seed=1)
    for _ in range(3):
        env.step(np.array([0.3, -0.2, -0.5, 0.0], dtype=np.float32))
    pts, valid = backproject(depth=torch.from_numpy(env.last_depth)[None].double(), camera=env.camera_spec())
    valid &= crop_mask(points=pts, box_min=list(CROP_MIN), box_max=list(CROP_MAX))
    p = pts[0][valid[0]].numpy()
    mocap = env.data.mocap_pos[0]
    rel = p - mocap
    far = np.linalg.norm(rel, axis=1) > 0.12  # away from the gripper itself
    # The horizontal x and y lines through the mocap point (the vertical one would run into the arm).
    on_line = [np.linalg.norm(np.delete(rel, k, axis=1), axis=1) < 0.006 for k in (0, 1)]
    assert far.sum() > 100
    assert not np.any(far & np.any(on_line, axis=0))


def _run_to_time_limit(e):
    """Zero actions until the TimeLimit ends the episode; returns (observations, infos)."""
    obs, info = e.reset(seed=4)
    observations, infos = [obs], [info]
    while True:
        obs, _, terminated, truncated, info = e.step(np.zeros(4))
        observations.append(obs)
        infos.append(info)
        if terminated or truncated:
            return observations, infos


def test_a_blinded_camera_does_not_end_the_episode(caplog):
    e = make_fetch_env(task="push", num_points=64, max_episode_steps=12)
    inner = e.unwrapped
    render = inner.render_depth
    inner.render_depth = lambda: render() * (0.0 if inner._step_count >= 5 else 1.0)  # camera covered at 5
    try:
        with caplog.at_level("WARNING"):
            observations, infos = _run_to_time_limit(e)
            e.close()
        assert len(observations) == 13  # ran to its time limit
        assert [i["empty_view"] for i in infos] == [False] * 5 + [True] * 8
        assert infos[-1]["empty_view_frames"] == 8
        for obs in observations[5:]:  # the last valid cloud, not a made-up one
            np.testing.assert_array_equal(obs["points"], observations[4]["points"])
        assert inner.frame_faults["empty_view"] == 8 and inner.frame_faults["frames"] == 13
        assert sum("no point inside the crop box at step 5" in r.message for r in caplog.records) == 1
        assert any("8 of 13 frames in 1 episode(s)" in r.message for r in caplog.records)  # close()
    finally:
        e.close()


def test_nothing_in_the_crop_from_the_first_frame_gives_the_gripper_cloud():
    e = make_fetch_env(task="push", num_points=32, max_episode_steps=4)
    step = e.unwrapped._points_step
    step.crop_min, step.crop_max = [0.0, 0.0, 5.0], [1.0, 1.0, 6.0]  # a box above everything
    try:
        observations, infos = _run_to_time_limit(e)
        assert len(observations) == 5 and infos[-1]["empty_view_frames"] == 5
        grip = observations[0]["agent_pos"][:3].astype(np.float32)
        np.testing.assert_array_equal(observations[0]["points"], np.repeat(grip[None], 32, axis=0))
    finally:
        e.close()


def test_render_failures_and_nan_depth_are_survived():
    e = make_fetch_env(task="push", num_points=64, max_episode_steps=6)
    inner = e.unwrapped
    render = inner.render_depth
    calls = {"n": 0}

    def flaky():
        calls["n"] += 1
        if calls["n"] == 3:  # one hiccup: the retry with a new renderer succeeds
            raise RuntimeError("EGL context lost")
        if inner._step_count >= 4:  # then the renderer is gone for good
            raise RuntimeError("EGL context lost")
        depth = render()
        depth[:40, :40] = np.nan  # a NaN block: holes
        return depth

    inner.render_depth = flaky
    try:
        observations, infos = _run_to_time_limit(e)
        assert len(observations) == 7
        assert [i["empty_view"] for i in infos] == [False] * 4 + [True] * 3
        assert all(np.isfinite(o["points"]).all() for o in observations)
        faults = inner.frame_faults
        assert faults["render_failed"] == 3 and faults["render_retries"] == 4 and faults["empty_view"] == 3
        assert faults["nonfinite_pixels"] == 4 * 40 * 40
    finally:
        e.close()


def test_blackout_variant_blinds_one_frame_in_two():
    e = make_fetch_env(task="push", num_points=64, max_episode_steps=6, blackout=True)
    try:
        _, infos = _run_to_time_limit(e)
        assert [i["empty_view"] for i in infos] == [False, True, False, True, False, True, False]
    finally:
        e.close()


def test_a_repeated_frame_is_perturbed_and_the_kept_cloud_stays_clean():
    e = FetchPointCloudEnv(task="push", num_points=64, blackout=True, noise_std=0.01)
    try:
        obs, _ = e.reset(seed=0)  # step 0: clean, kept as the last valid cloud
        kept = e._last_cloud.copy()
        np.testing.assert_array_equal(obs["points"], kept.astype(np.float32))
        obs, _, _, _, info = e.step(np.zeros(4))  # step 1: blinded, so repeated, and noised
        assert info["empty_view"] and not np.array_equal(obs["points"], kept.astype(np.float32))
        assert float(np.abs(obs["points"] - kept).max()) < 0.1  # the repeated cloud, noised
        np.testing.assert_array_equal(e._last_cloud, kept)  # the noise never reaches the kept cloud
    finally:
        e.close()
    with pytest.raises(ValueError, match="perturb_every"):
        FetchPointCloudEnv(task="push", perturb_every=0)


def test_collection_mode_refuses_an_empty_crop_naming_the_camera():
    from lerobot_curveflow.pointcloud.sampling import EmptyPointCloudError

    e = FetchPointCloudEnv(task="push", num_points=32, bad_frames="error")
    e._points_step.crop_min, e._points_step.crop_max = [0.0, 0.0, 5.0], [1.0, 1.0, 6.0]
    try:
        with pytest.raises(
            EmptyPointCloudError, match="'observation.images.external_camera_0_depth': no valid"
        ):
            e.reset(seed=0)
    finally:
        e.close()
    with pytest.raises(ValueError, match="bad_frames must be one of"):
        FetchPointCloudEnv(task="push", bad_frames="skip")


def test_renders_offscreen_without_a_display_or_a_gl_choice(tmp_path):
    """A user who runs lerobot-eval without MUJOCO_GL on a headless machine gets EGL, not an abort."""
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY")}
    code = (
        "import numpy as np\n"
        "from lerobot_curveflow.envs.fetch import make_fetch_env\n"
        "env = make_fetch_env(task='push', num_points=64, image_size=32, render_mode=None)\n"
        "obs, _ = env.reset(seed=0)\n"
        "assert np.isfinite(obs['points']).all() and obs['points'].shape == (64, 3)\n"
        "import os; print('GL', os.environ['MUJOCO_GL'])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "GL egl" in out.stdout
