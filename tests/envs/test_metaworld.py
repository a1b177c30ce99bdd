"""Meta-World point-cloud env: spaces, DP3's state, seeded layouts, points against the scene, bad frames,
episode ends, the EnvConfig, and the scripted experts on a few layouts."""

import mujoco
import numpy as np
import pytest

from lerobot_curveflow.envs.configs import CurveFlowMetaWorldEnvConfig
from lerobot_curveflow.envs.metaworld import (
    BENCHMARK_TASKS,
    CROP_MAX,
    CROP_MIN,
    MetaWorldPointCloudEnv,
    _inner_env,
    canonical_task,
    make_expert,
    make_metaworld_env,
    task_level,
    task_names,
    zero_action_success,
)
from lerobot_curveflow.envs.metaworld_schema import ACTION_DIM, ENV_STATE_DIM, STATE_DIM
from lerobot_curveflow.pointcloud.sampling import EmptyPointCloudError


@pytest.fixture(scope="module")
def env():
    e = MetaWorldPointCloudEnv(task="push", num_points=256, render_mode=None)
    yield e
    e.close()


def test_task_names_and_levels():
    assert len(task_names()) == 50
    assert canonical_task("pick-place-v3") == canonical_task("pick_place") == "pick-place"
    with pytest.raises(ValueError, match="Unknown Meta-World task 'fly'"):
        canonical_task("fly")
    levels = [task_level(t) for t in BENCHMARK_TASKS]
    assert levels == ["easy"] * 3 + ["medium"] * 2 + ["hard"] * 3 + ["very_hard"] * 2


def test_spaces_and_dp3_state(env):
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    assert info == {"is_success": False, "empty_view": False, "empty_view_frames": 0}
    assert obs["points"].shape == (256, 3) and obs["agent_pos"].shape == (STATE_DIM,)
    assert obs["environment_state"].shape == (ENV_STATE_DIM,) and env.action_space.shape == (ACTION_DIM,)
    raw = env.privileged_obs()
    assert raw.shape == (39,)
    # The end-effector is the tool centre point, under Meta-World's hand body (raw[0:3]) between the pads.
    tcp, hand = obs["agent_pos"][0:3], raw[0:3]
    np.testing.assert_allclose(tcp[:2], hand[:2], atol=0.01)
    assert 0.02 < hand[2] - tcp[2] < 0.07
    right, left = obs["agent_pos"][3:6], obs["agent_pos"][6:9]
    np.testing.assert_allclose((right + left) / 2, obs["agent_pos"][0:3], atol=0.01)
    assert 0.05 < np.linalg.norm(right - left) < 0.15
    # The privileged block is the object's position and the goal, neither of which is in the state.
    np.testing.assert_allclose(obs["environment_state"][0:3], env.object_positions()[0])
    np.testing.assert_allclose(obs["environment_state"][-3:], raw[-3:])


def test_points_are_the_scene_without_the_table(env):
    obs, _ = env.reset(seed=5)
    pts = obs["points"].astype(np.float64)
    lo, hi = np.array(CROP_MIN), np.array(CROP_MAX)
    assert np.all(pts >= lo - 1e-6) and np.all(pts <= hi + 1e-6)
    assert pts[:, 2].min() > 0.005 - 1e-6  # the table top (z = 0) is removed
    # The puck is seen where the simulator has it: points on it within its radius and height (the arm,
    # 15 cm and more above, is excluded by the height bound), and nowhere else that low near it.
    obj = env.object_positions()[0]
    low = pts[:, 2] < 0.1
    near = (np.linalg.norm(pts[:, :2] - obj[:2], axis=1) < 0.03) & low
    assert near.sum() >= 3, "no point on the object"
    assert np.all(np.abs(pts[near, 2] - obj[2]) < 0.03)
    # A new layout moves the object's points with it (the cloud is not a fixed picture).
    obs2, _ = env.reset(seed=6)
    obj2 = env.object_positions()[0]
    assert np.linalg.norm(obj2[:2] - obj[:2]) > 0.01
    low2 = obs2["points"][:, 2] < 0.1
    assert ((np.linalg.norm(obs2["points"][:, :2] - obj2[:2], axis=1) < 0.03) & low2).sum() >= 3


def test_seeded_layouts_are_reproducible(env):
    a, _ = env.reset(seed=11)
    b, _ = env.reset(seed=12)
    c, _ = env.reset(seed=11)
    np.testing.assert_array_equal(a["environment_state"], c["environment_state"])
    # The arm settles from wherever the last episode left it (Meta-World's reset drives the hand home), so
    # the clouds agree to float32 rounding of the settled arm, not bit for bit.
    np.testing.assert_allclose(a["points"], c["points"], atol=1e-5)
    assert not np.allclose(a["environment_state"], b["environment_state"])
    # Another env instance gives the same layout for the same seed.
    other = MetaWorldPointCloudEnv(task="push", num_points=256, render_mode=None)
    try:
        d, _ = other.reset(seed=11)
    finally:
        other.close()
    np.testing.assert_array_equal(a["environment_state"], d["environment_state"])


def test_step_moves_the_hand_in_the_world_frame(env):
    obs, _ = env.reset(seed=0)
    start = obs["agent_pos"][0:3].copy()
    for _ in range(10):
        obs, _, term, trunc, info = env.step(np.array([1.0, 0.0, 0.0, -1.0]))
    assert obs["agent_pos"][0] - start[0] > 0.03 and abs(obs["agent_pos"][1] - start[1]) < 0.02
    assert not term and not trunc and info["success_steps"] == 0
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0, 0, 0]))
    with pytest.raises(ValueError, match=r"\(4,\)"):
        env.step(np.zeros(3))


def test_episode_ends_on_success_and_at_the_cap():
    e = make_metaworld_env(task="reach", num_points=64, max_episode_steps=200, render_mode=None)
    inner = e.unwrapped
    expert = make_expert("reach")
    try:
        e.reset(seed=0)
        for _ in range(200):
            _, _, term, trunc, info = e.step(expert(inner.privileged_obs()))
            if term or trunc:
                break
        assert term and not trunc and info["is_success"] and info["success_steps"] == 1
        assert inner._step_count < 200
    finally:
        e.close()
    short = make_metaworld_env(task="reach", num_points=64, max_episode_steps=5, render_mode=None)
    try:
        short.reset(seed=0)
        ends = [short.step(np.zeros(4))[3] for _ in range(5)]
        assert ends == [False] * 4 + [True]
    finally:
        short.close()


def test_a_blind_camera_does_not_end_the_episode():
    e = MetaWorldPointCloudEnv(task="reach", num_points=64, render_mode=None)
    try:
        obs, _ = e.reset(seed=0)
        e.render_depth = lambda: np.zeros((e.image_size, e.image_size), np.float32)  # covered camera
        obs2, _, _, _, info = e.step(np.zeros(4))
        np.testing.assert_array_equal(obs2["points"], obs["points"])  # the last valid cloud repeats
        assert info["empty_view"] and info["empty_view_frames"] == 1
        e.render_depth = lambda: np.full((e.image_size, e.image_size), np.nan, np.float32)
        _, _, _, _, info = e.step(np.zeros(4))
        assert info["empty_view_frames"] == 2
        assert e.frame_faults["empty_view"] == 2 and e.frame_faults["nonfinite_pixels"] == e.image_size**2
    finally:
        e.close()
    collecting = MetaWorldPointCloudEnv(task="reach", num_points=64, render_mode=None, bad_frames="error")
    try:
        collecting.render_depth = lambda: np.zeros((collecting.image_size,) * 2, np.float32)
        with pytest.raises(EmptyPointCloudError, match="corner2_depth"):
            collecting.reset(seed=0)
    finally:
        collecting.close()


def test_render_is_the_depth_frame_in_colour(env):
    env.reset(seed=0)
    img = env.render()
    assert img.shape == (env.image_size, env.image_size, 3) and img.dtype == np.uint8
    assert img.max() > 0


def test_env_config_for_lerobot_eval():
    cfg = CurveFlowMetaWorldEnvConfig(task="pick_place", num_points=128)
    assert cfg.task == "pick-place" and cfg.features["points"].shape == (128, 3)
    assert set(cfg.features_map) == {"action", "agent_pos", "points", "environment_state"}
    with pytest.raises(ValueError, match="Unknown Meta-World task"):
        CurveFlowMetaWorldEnvConfig(task="nope")
    envs = cfg.create_envs(n_envs=1)
    vec = envs["curveflow_metaworld"][0]
    try:
        obs, _ = vec.reset(seed=[1000])
        assert (
            obs["points"].shape == (1, 128, 3) and vec.envs[0]._max_episode_steps == 200
        )  # what lerobot-eval reads
    finally:
        vec.close()


def test_one_frame_in_two_is_noised_or_loses_points():
    """The paper's Table III test: every window of two frames holds one perturbed frame."""
    clean = MetaWorldPointCloudEnv(task="reach", num_points=128, render_mode=None)
    noisy = CurveFlowMetaWorldEnvConfig(task="reach", num_points=128, noise_std=0.01).make_env().unwrapped
    dropped = MetaWorldPointCloudEnv(task="reach", num_points=128, render_mode=None, drop_fraction=0.5)
    try:
        a, b, c = clean.reset(seed=5)[0], noisy.reset(seed=5)[0], dropped.reset(seed=5)[0]
        np.testing.assert_array_equal(a["points"], b["points"])  # step 0: clean
        np.testing.assert_array_equal(a["points"], c["points"])
        for t in range(1, 5):
            a, b, c = (e.step(np.zeros(ACTION_DIM))[0] for e in (clean, noisy, dropped))
            np.testing.assert_array_equal(a["agent_pos"], b["agent_pos"])  # the state is never perturbed
            if t % 2 == 0:
                np.testing.assert_array_equal(a["points"], b["points"])
                np.testing.assert_array_equal(a["points"], c["points"])
                continue
            assert 0.005 < float(np.std(b["points"] - a["points"])) < 0.015  # 1 cm noise
            assert c["points"].shape == (128, 3) and len(np.unique(c["points"], axis=0)) <= 64
            assert set(map(tuple, c["points"])) <= set(map(tuple, a["points"]))  # kept points, not new ones
    finally:
        for e in (clean, noisy, dropped):
            e.close()
    with pytest.raises(ValueError, match="drop_fraction"):
        MetaWorldPointCloudEnv(task="reach", drop_fraction=1.0)
    with pytest.raises(ValueError, match="perturb_every"):
        MetaWorldPointCloudEnv(task="reach", perturb_every=0)


def test_perturb_every_and_phase_reach_the_env_from_the_config():
    cfg = CurveFlowMetaWorldEnvConfig(
        task="reach", num_points=64, noise_std=0.01, perturb_every=3, perturb_phase=0
    )
    noisy, clean = (
        cfg.make_env().unwrapped,
        MetaWorldPointCloudEnv(task="reach", num_points=64, render_mode=None),
    )
    try:
        seen = [not np.array_equal(noisy.reset(seed=2)[0]["points"], clean.reset(seed=2)[0]["points"])]
        for _ in range(5):
            a, b = noisy.step(np.zeros(ACTION_DIM))[0], clean.step(np.zeros(ACTION_DIM))[0]
            seen.append(not np.array_equal(a["points"], b["points"]))
        assert seen == [True, False, False, True, False, False]  # steps 0 and 3
    finally:
        noisy.close()
        clean.close()


def test_doing_nothing_solves_no_reach_layout():
    assert zero_action_success(task="reach", seeds=[1000, 1001], max_episode_steps=20) == 0.0


@pytest.mark.parametrize("task", BENCHMARK_TASKS)
def test_experts_solve_their_tasks(task):
    """Meta-World's scripted expert solves most layouts of each benchmark task within DP3's 200 steps (not all:
    stick-pull and peg-insert-side fail some, which the collector's filter drops)."""
    mw = _inner_env(task, max_episode_steps=200)
    expert = make_expert(task)
    solved = 0
    try:
        for seed in (0, 1, 2):
            mw.seed(seed)
            obs, _ = mw.reset()
            for _ in range(200):
                obs, _, _, trunc, info = mw.step(np.clip(expert(obs), -1, 1).astype(np.float32))
                if info["success"] > 0.5:
                    solved += 1
                    break
                if trunc:
                    break
    finally:
        mw.close()
    assert solved >= 2, f"{task}: the expert solved {solved} of 3 layouts"


def test_camera_is_dp3s_corner2(env):
    cid = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_CAMERA, "corner2")
    np.testing.assert_allclose(env.model.cam_pos[cid], [0.6, 0.295, 0.8])
    spec = env.camera_spec()
    np.testing.assert_allclose(np.asarray(spec.extrinsic)[:3, 3], env.data.cam_xpos[cid])
