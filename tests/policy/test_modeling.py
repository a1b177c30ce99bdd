"""CurveFlowPolicy: loss, sampling, queues, save/load, bad input, and end-to-end SE(3) equivariance."""

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_curveflow.configuration_curveflow import CurveFlowConfig
from lerobot_curveflow.envs import fetch_schema
from lerobot_curveflow.geometry.rotations import random_rotation, random_yaw
from lerobot_curveflow.modeling_curveflow import CurveFlowPolicy
from lerobot_curveflow.pointcloud.processor import EmptyViewError
from lerobot_curveflow.processor_curveflow import make_curveflow_pre_post_processors
from lerobot_curveflow.validation import NonFiniteError

N, STATE, ACT = 64, 8, 4
SMALL = dict(
    down_dims=(16, 32),
    horizon=8,
    n_action_steps=4,
    drop_n_last_frames=3,
    encoder_scalar_dim=16,
    encoder_vector_dim=4,
    encoder_num_layers=1,
    encoder_k_neighbors=8,
    encoder_num_rbf=8,
    time_embed_dim=16,
    num_points=N,
    num_inference_steps=3,
    use_ema=False,
)


def make_config(**overrides) -> CurveFlowConfig:
    """A small config with Fetch's feature sizes and layouts (given: no dataset to take them from)."""
    layouts = dict(
        state_layout=list(fetch_schema.STATE_LAYOUT), action_layout=list(fetch_schema.ACTION_LAYOUT)
    )
    kwargs = {**layouts, **SMALL, **overrides}
    return CurveFlowConfig(
        device="cpu",
        input_features={
            "observation.points": PolicyFeature(type=FeatureType.STATE, shape=(N, 3)),
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACT,))},
        **kwargs,
    )


def make_stats():
    g = torch.Generator().manual_seed(7)
    return {
        "observation.state": {"mean": torch.randn(STATE, generator=g), "std": torch.rand(STATE, generator=g) + 0.5,
                              "min": -torch.ones(STATE), "max": torch.ones(STATE)},
        "action": {"mean": torch.zeros(ACT), "std": torch.full((ACT,), 0.5), "min": -torch.ones(ACT),
                   "max": torch.ones(ACT)},
    }  # fmt: skip


def make_batch(b=3, *, m=2, horizon=8, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    # A scene with some structure: a box of points plus an off-centre blob.
    points = torch.randn(b, m, N, 3, generator=g, dtype=dtype) * torch.tensor([0.3, 0.2, 0.1], dtype=dtype)
    points[:, :, : N // 4] += torch.tensor([0.4, 0.1, 0.2], dtype=dtype)
    state = torch.randn(b, m, STATE, generator=g, dtype=dtype) * 0.3
    action = torch.randn(b, horizon, ACT, generator=g, dtype=dtype) * 0.3
    return {"observation.points": points, "observation.state": state, "action": action}


def test_forward_returns_loss_and_plain_floats():
    policy = CurveFlowPolicy(make_config())
    loss, info = policy.forward(make_batch())
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert set(info) >= {"flow_loss", "curvature_loss"} and all(isinstance(v, float) for v in info.values())
    loss.backward()
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in policy.parameters())


def test_a_few_training_steps_lower_the_loss():
    torch.manual_seed(0)
    policy = CurveFlowPolicy(make_config())
    batch = make_batch(b=8)
    opt = torch.optim.Adam(policy.get_optim_params(), lr=3e-3)
    losses = []
    rng0 = policy.train_rng_state.clone()
    for _ in range(30):
        policy.train_rng_state.copy_(rng0)  # same noise and times each step: the loss must go down
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]


def test_training_randomness_is_the_policys_own_and_advances():
    policy = CurveFlowPolicy(make_config())
    batch = make_batch()
    rng0 = policy.train_rng_state.clone()
    loss_a, _ = policy.forward(batch)
    assert not torch.equal(policy.train_rng_state, rng0)
    torch.manual_seed(123)  # the global RNG does not matter ...
    loss_b, _ = policy.forward(batch)
    policy.train_rng_state.copy_(rng0)  # ... the saved generator state does
    torch.manual_seed(456)
    loss_c, _ = policy.forward(batch)
    assert torch.equal(loss_a, loss_c) and not torch.equal(loss_a, loss_b)


def test_predict_chunk_shape_and_generator_reproducibility():
    policy = CurveFlowPolicy(make_config()).eval()
    batch = make_batch()
    a = policy.predict_action_chunk(batch, generator=torch.Generator().manual_seed(3))
    b = policy.predict_action_chunk(batch, generator=torch.Generator().manual_seed(3))
    c = policy.predict_action_chunk(batch, generator=torch.Generator().manual_seed(4))
    assert a.shape == (3, 8, ACT) and torch.equal(a, b) and not torch.equal(a, c)


@pytest.mark.parametrize("n_action_steps, chunks", [(3, 3), (4, 2)])
def test_select_action_uses_queues(n_action_steps, chunks):
    policy = CurveFlowPolicy(make_config(n_action_steps=n_action_steps)).eval()
    calls = []
    original = policy.predict_action_chunk
    policy.predict_action_chunk = lambda *a, **k: calls.append(1) or original(*a, **k)
    obs = {k: v[:, -1] for k, v in make_batch(b=2).items() if k != "action"}
    actions = [policy.select_action(obs) for _ in range(8)]
    assert all(a.shape == (2, ACT) for a in actions)
    assert len(calls) == chunks  # one chunk per n_action_steps actions: 8 actions
    policy.reset()
    policy.select_action(obs)
    assert len(calls) == chunks + 1


def test_select_action_holds_on_empty_views_and_replans_after():
    policy = CurveFlowPolicy(make_config()).eval()
    obs = {k: v[:, -1] for k, v in make_batch(b=2).items() if k != "action"}
    hold = torch.full((2, ACT), 0.25)
    policy.select_action(obs)
    window = [q.clone() for q in policy._queues["observation.points"]]
    blind = {**obs, "observation.points_empty": torch.tensor([True, True]), "observation.hold_zero": hold}
    assert torch.equal(policy.select_action(blind), hold)
    # All rows empty: the window keeps the real frames and the queued actions are dropped (replan next).
    assert all(torch.equal(a, b) for a, b in zip(policy._queues["observation.points"], window, strict=True))
    assert len(policy._queues["action"]) == 0
    g = torch.Generator().manual_seed(0)
    part = {**blind, "observation.points_empty": torch.tensor([False, True])}
    mixed = policy.select_action(part, generator=g)
    assert torch.equal(mixed[1], hold[1]) and not torch.equal(mixed[0], hold[0])
    assert len(policy._queues["action"]) == 0
    with pytest.raises(EmptyViewError, match="observation.hold_zero"):
        policy.select_action({**obs, "observation.points_empty": torch.tensor([True, False])})
    # Unmarked frames (all False) take the normal path: a chunk is queued.
    policy.select_action({**obs, "observation.points_empty": torch.tensor([False, False])})
    assert len(policy._queues["action"]) == policy.config.n_action_steps - 1


def test_a_streak_of_empty_views_is_logged_once_and_stops_at_max_empty_frames(caplog):
    policy = CurveFlowPolicy(make_config(max_empty_frames=3)).eval()
    obs = {k: v[:, -1] for k, v in make_batch(b=1).items() if k != "action"}
    blind = {
        **obs,
        "observation.points_empty": torch.tensor([True]),
        "observation.hold_zero": torch.zeros(1, ACT),
    }
    seen = {**obs, "observation.points_empty": torch.tensor([False])}
    with caplog.at_level("WARNING"):
        for frames in ([blind, blind, seen], [blind, blind, seen]):  # streaks of 2 < 3, each logged once
            for f in frames:
                policy.select_action(f)
    assert sum("no point inside the crop box" in r.message for r in caplog.records) == 2
    policy.select_action(blind)
    policy.select_action(blind)
    with pytest.raises(EmptyViewError, match="^3 consecutive unusable live frame"):
        policy.select_action(blind)
    policy.reset()  # a new episode starts a new count
    policy.select_action(blind)
    first = CurveFlowPolicy(make_config(max_empty_frames=0)).eval()
    with pytest.raises(EmptyViewError, match="^1 consecutive unusable live frame"):
        first.select_action(blind)


def test_a_non_finite_state_mark_holds_like_an_empty_view_and_shares_its_streak(caplog):
    policy = CurveFlowPolicy(make_config(max_empty_frames=3)).eval()
    obs = {k: v[:, -1] for k, v in make_batch(b=2).items() if k != "action"}
    hold = torch.full((2, ACT), 0.5)
    ok = {**obs, "observation.state_nonfinite": torch.tensor([False, False])}
    bad = {**ok, "observation.state_nonfinite": torch.tensor([False, True]), "observation.hold_zero": hold}
    policy.select_action(ok)
    with caplog.at_level("WARNING"):
        action = policy.select_action(bad)
    assert torch.equal(action[1], hold[1]) and not torch.equal(action[0], hold[0])
    assert [r.message for r in caplog.records if "non-finite 'observation.state' (row(s) [1])" in r.message]
    assert not [r.message for r in caplog.records if "no point inside the crop box" in r.message]
    blind = {**ok, "observation.points_empty": torch.tensor([False, True]), "observation.hold_zero": hold}
    policy.select_action(blind)  # the other cause, the same row 1: one streak of 2
    assert policy._empty_streak.tolist() == [0, 2]
    with pytest.raises(EmptyViewError, match=r"^3 consecutive unusable live frame") as err:
        policy.select_action(bad)
    message = str(err.value)
    assert "in row(s) [1]" in message
    assert "'observation.points_empty', 'observation.state_nonfinite'" in message
    assert "the camera" in message and "state feedback" in message
    policy.reset()  # a marked first frame since reset: no state of this episode to hold with
    with pytest.raises(NonFiniteError, match=r"row\(s\) \[1\] of the first frame since policy.reset"):
        policy.select_action(bad)
    # The advice names only what marked the rows that stopped: a state streak in row 1 ended, a points
    # streak in row 0 stops, while row 1 is in a state streak again (below the limit).
    policy.select_action(ok)
    policy.select_action(bad)
    policy.select_action(ok)
    blind_0 = {**ok, "observation.points_empty": torch.tensor([True, False]), "observation.hold_zero": hold}
    policy.select_action(blind_0)
    policy.select_action(blind_0)
    with pytest.raises(EmptyViewError, match=r"in row\(s\) \[0\].*Check the camera .*\)\.$") as err:
        policy.select_action({**blind_0, "observation.state_nonfinite": torch.tensor([False, True])})
    assert "state" not in str(err.value).split("Check")[1]
    assert policy._empty_streak.tolist() == [3, 1]


def test_hold_pose_keeps_the_measured_pose_and_the_last_gripper_command():
    layouts = dict(
        action_layout=["position:3", "scalar:1"], state_layout=["position:3", "scalar:1", "scalar:4"]
    )
    policy = CurveFlowPolicy(make_config(**layouts)).eval()
    assert policy._hold_mode == "pose"
    obs = {k: v[:, -1] for k, v in make_batch(b=2).items() if k != "action"}
    seen = {**obs, "observation.points_empty": torch.tensor([False, False])}
    state_hold = torch.tensor([[0.1, 0.2, 0.3, 0.9], [0.4, 0.5, 0.6, -0.9]])
    blind = {
        **obs,
        "observation.points_empty": torch.tensor([True, True]),
        "observation.hold_state": state_hold,
    }
    assert torch.equal(policy.select_action(blind), state_hold)  # nothing sent yet: the state's values
    policy.reset()
    sent = policy.select_action(seen)
    held = policy.select_action(blind)
    assert torch.equal(held[:, :3], state_hold[:, :3])  # where the arm is, per row
    assert torch.equal(held[:, 3], sent[:, 3])  # the gripper keeps its last command, per row
    assert torch.equal(policy.select_action(blind), held)
    policy.reset()  # a new episode forgets the last command
    assert torch.equal(policy.select_action(blind), state_hold)
    # The choice is read at inference: a policy whose layouts give no safe guess stops at once.
    unsure = CurveFlowPolicy(
        make_config(action_layout=["scalar:4"], state_layout=["position:3", "scalar:5"])
    ).eval()
    with pytest.raises(EmptyViewError, match="--policy.hold_action"):
        unsure.select_action({**blind, "observation.hold_zero": torch.zeros(2, ACT)})
    told = CurveFlowPolicy(
        make_config(action_layout=["scalar:4"], state_layout=["position:3", "scalar:5"], hold_action="zero")
    ).eval()
    z = torch.zeros(2, ACT)
    assert torch.equal(told.select_action({**blind, "observation.hold_zero": z}), z)


def test_the_window_restarts_from_the_frame_that_ends_a_streak():
    policy = CurveFlowPolicy(make_config()).eval()
    assert policy.config.n_obs_steps == 2
    frames = make_batch(b=1, m=2)
    before = {k: v[:, 0] for k, v in frames.items() if k != "action"}
    after = {k: v[:, 1] for k, v in frames.items() if k != "action"}
    mark = {"observation.points_empty": torch.tensor([False])}
    policy.select_action({**before, **mark})
    blind = {
        **before,
        "observation.points_empty": torch.tensor([True]),
        "observation.hold_zero": torch.zeros(1, ACT),
    }
    policy.select_action(blind)
    policy.select_action({**after, **mark})
    window = list(policy._queues["observation.points"])
    assert len(window) == 2 and all(torch.equal(q, after["observation.points"]) for q in window)


def test_float64_inputs_run_in_the_policys_dtype():
    """numpy/gym hand out float64; a float32 policy computes in float32 and gives the same actions."""
    policy = CurveFlowPolicy(make_config()).eval()
    batch = {k: v for k, v in make_batch().items() if k != "action"}
    wide = {k: v.double() for k, v in batch.items()}
    a = policy.predict_action_chunk(batch, generator=torch.Generator().manual_seed(0))
    b = policy.predict_action_chunk(wide, generator=torch.Generator().manual_seed(0))
    assert b.dtype == torch.float32
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    loss, _ = policy.forward({k: v.double() for k, v in make_batch().items()})
    assert loss.dtype == torch.float32


def test_training_refuses_empty_views():
    policy = CurveFlowPolicy(make_config())
    batch = {
        **make_batch(b=3),
        "observation.points_empty": torch.tensor([[False, False], [False, True], [False, False]]),
    }
    with pytest.raises(ValueError, match=r"'observation.points_empty': sample\(s\) \[1\]"):
        policy.forward(batch)


def test_ema_decay_ramps_to_its_setting_over_the_warmup():
    """decay_n = ema_decay * min(1, n / ema_warmup_steps): exact values on a weight moved by 1 per step."""
    policy = CurveFlowPolicy(make_config(use_ema=True, ema_warmup_steps=4, ema_decay=0.8))
    p_model, p_ema = next(policy.model.parameters()), next(policy.ema_model.parameters())
    ema = p_ema.detach().clone()
    for n, decay in enumerate([0.0, 0.2, 0.4, 0.6, 0.8, 0.8, 0.8]):
        with torch.no_grad():
            p_model.add_(1.0)
        policy.update()
        ema = decay * ema + (1 - decay) * p_model.detach()
        assert int(policy.ema_num_updates) == n + 1
        torch.testing.assert_close(p_ema, ema, rtol=0, atol=1e-6)
    assert not torch.equal(p_model, p_ema)


def test_scheduler_warms_up_as_configured_whatever_the_run_length():
    """LeRobot's cosine_decay_with_warmup would shrink the warmup of a short run; this preset does not."""
    cfg = make_config(scheduler_warmup_steps=100, optimizer_lr=1e-3)
    for steps in (400, 5000):
        param = torch.nn.Parameter(torch.zeros(1))
        opt = torch.optim.AdamW([param], lr=cfg.optimizer_lr)
        sched = cfg.get_scheduler_preset().build(opt, num_training_steps=steps)
        lrs = []
        for _ in range(steps):
            lrs.append(opt.param_groups[0]["lr"])
            opt.step()
            sched.step()
        assert lrs[0] == 0.0 and lrs[50] == pytest.approx(5e-4) and lrs[100] == pytest.approx(1e-3)
        assert lrs[-1] < 1e-6 * steps / 400  # cosine to zero over the rest of the run


@pytest.mark.parametrize("objective", ["velocity", "mean_velocity", "shortcut"])
def test_save_load_is_bit_exact(tmp_path, objective):
    policy = CurveFlowPolicy(make_config(use_ema=True, head_objective=objective)).eval()
    if objective != "velocity":  # the one-step heads' interval embedding is saved too
        loss, _ = policy.forward(make_batch())
        assert torch.isfinite(loss)
        assert any("interval_embedding" in k for k in policy.state_dict())
    policy.update()
    policy.save_pretrained(tmp_path)
    assert (tmp_path / "README.md").is_file() and (tmp_path / "model.safetensors").is_file()
    loaded = CurveFlowPolicy.from_pretrained(tmp_path)
    assert loaded.config.head_objective == objective
    sd, sd2 = policy.state_dict(), loaded.state_dict()
    assert sd.keys() == sd2.keys() and all(torch.equal(sd[k], sd2[k]) for k in sd)
    batch = make_batch()
    out = policy.predict_action_chunk(batch, generator=torch.Generator().manual_seed(0))
    out2 = loaded.predict_action_chunk(batch, generator=torch.Generator().manual_seed(0))
    assert torch.equal(out, out2)


def test_bfloat16_sampling_round_trips_and_stays_close_to_float32(tmp_path):
    policy = CurveFlowPolicy(make_config(use_ema=True, inference_dtype="bfloat16")).eval()
    policy.save_pretrained(tmp_path)
    loaded = CurveFlowPolicy.from_pretrained(tmp_path)
    assert loaded.config.inference_dtype == "bfloat16"
    reference = CurveFlowPolicy.from_pretrained(tmp_path, config=make_config(use_ema=True)).eval()
    assert reference.config.inference_dtype == "float32"
    batch = make_batch()
    low = loaded.predict_action_chunk(batch, generator=torch.Generator().manual_seed(0))
    full = reference.predict_action_chunk(batch, generator=torch.Generator().manual_seed(0))
    assert low.dtype == full.dtype == torch.float32
    assert 0 < ((low - full).norm() / full.norm()).item() < 0.05


def test_traced_sampling_round_trips_and_gives_the_eager_actions(tmp_path):
    policy = CurveFlowPolicy(make_config(use_ema=True, inference_graph="traced")).eval()
    policy.save_pretrained(tmp_path)
    loaded = CurveFlowPolicy.from_pretrained(tmp_path)
    assert loaded.config.inference_graph == "traced"
    reference = CurveFlowPolicy.from_pretrained(tmp_path, config=make_config(use_ema=True)).eval()
    assert reference.config.inference_graph == "eager"
    batch = make_batch()
    with torch.inference_mode():
        for _ in range(2):  # traced in the first chunk, reused in the second
            traced = loaded.predict_action_chunk(batch, generator=torch.Generator().manual_seed(0))
            eager = reference.predict_action_chunk(batch, generator=torch.Generator().manual_seed(0))
            torch.testing.assert_close(traced, eager, rtol=1e-4, atol=1e-5)
    assert loaded._inference_model().head._lowp_cache[1].traced  # a graph was traced under inference_mode


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda b: b.pop("observation.points"), "observation.points"),
        (lambda b: b.pop("observation.state"), "observation.state"),
        (
            lambda b: b.__setitem__("observation.points", b["observation.points"][..., :2]),
            "observation.points",
        ),
        (
            lambda b: b["observation.points"].__setitem__((0, 0, 0, 0), float("nan")),
            "observation.points.*NaN",
        ),
        (
            lambda b: b["observation.state"].__setitem__((0, 0, 0), float("inf")),
            r"'observation.state' contains 0 NaN and 1 inf values \(shape \(3, 2, 8\)\)",
        ),
        (lambda b: b.__setitem__("action", b["action"][:, :5]), "'action' must have shape"),
        (
            lambda b: b.__setitem__("observation.points", b["observation.points"][:, :, :7]),
            "observation.points' has 7 points.*num_points",
        ),
    ],
)
def test_bad_input_names_the_key(mutate, message):
    policy = CurveFlowPolicy(make_config())
    batch = make_batch()
    mutate(batch)
    with pytest.raises((KeyError, ValueError), match=message):
        policy.forward(batch)


def _transform(batch, rot, trans):
    """Apply x -> R x + t to points and the two position slices of the Fetch state."""
    out = dict(batch)
    out["observation.points"] = batch["observation.points"] @ rot.T + trans
    state = batch["observation.state"].clone()
    state[..., 0:3] = state[..., 0:3] @ rot.T + trans
    state[..., 3:6] = state[..., 3:6] @ rot.T + trans
    out["observation.state"] = state
    return out


@pytest.mark.parametrize(("dtype", "tol"), [(torch.float64, 1e-9), (torch.float32, 1e-3)])
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("group", ["se3", "so2"])
def test_end_to_end_equivariance_with_processors(dtype, tol, seed, group):
    """pi(T . o) = T . pi(o) (eq. 5): same generator seed, a random rigid motion of the frame's group
    (any rotation for se3, a rotation about gravity for so2, any translation), processors included."""
    torch.manual_seed(seed)
    cfg = make_config(canonical_group=group)
    policy = CurveFlowPolicy(cfg).eval().to(dtype)
    pre, post = make_curveflow_pre_post_processors(cfg, dataset_stats=make_stats())
    g = torch.Generator().manual_seed(100 + seed)
    draw = random_rotation if group == "se3" else random_yaw
    rot = draw(1, generator=g, dtype=dtype)[0]
    trans = torch.randn(3, generator=g, dtype=dtype)
    batch = make_batch(b=2, seed=seed, dtype=dtype)
    batch.pop("action")

    def run(obs):
        obs = pre(dict(obs))
        obs = {k: v.to(dtype) if torch.is_tensor(v) and v.is_floating_point() else v for k, v in obs.items()}
        chunk = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(5))
        return post(chunk)

    base = run(batch)
    moved = run(_transform(batch, rot, trans))
    expected = base.clone()
    expected[..., :3] = base[..., :3] @ rot.T
    err = (moved - expected).norm() / expected.norm()
    assert err < tol, f"relative error {err:.2e}"
    # And the symmetry is not trivial: the chunk does depend on the observation.
    other = run({**batch, "observation.points": batch["observation.points"].flip(-1)})
    assert (other - base).norm() / base.norm() > 1e-3


def _env_windows(n_points, steps=12):
    """Observation windows (1, 2, N, 3) / (1, 2, 8) of a Push expert episode (real clouds and states)."""
    import numpy as np

    from lerobot_curveflow.envs.experts import make_expert
    from lerobot_curveflow.envs.fetch import FetchPointCloudEnv

    env = FetchPointCloudEnv(task="push", num_points=n_points, render_mode=None)
    expert = make_expert("push")
    out, prev = [], None
    try:
        obs, _ = env.reset(seed=3)
        prev = obs
        for t in range(steps):
            if t % 4 == 3:
                out.append({
                    "observation.points": torch.from_numpy(np.stack([prev["points"], obs["points"]])).double()[None],
                    "observation.state": torch.from_numpy(np.stack([prev["agent_pos"], obs["agent_pos"]]))[None],
                })  # fmt: skip
            prev = obs
            obs, *_ = env.step(expert(env.privileged_obs()))
    finally:
        env.close()
    return out


def test_equivariance_through_a_saved_checkpoint_on_env_observations(tmp_path):
    """A trained-then-reloaded policy with the default frame (so2 at the gripper) on real Fetch clouds:
    pi(T o) = T pi(o) for yaw rotations about any vertical axis, float64 <= 1e-9, float32 <= 1e-3."""
    torch.manual_seed(0)
    cfg = make_config(use_ema=True, encoder_type="dp3")
    assert cfg.canonical_group == "so2" and cfg.canonical_origin == "state"
    policy = CurveFlowPolicy(cfg)
    opt = torch.optim.Adam(policy.get_optim_params(), lr=1e-3)
    batch = make_batch(b=8)
    batch["observation.points"] = batch["observation.points"] + torch.tensor([1.3, 0.75, 0.5])
    for _ in range(5):
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        policy.update()
    policy.save_pretrained(tmp_path)
    loaded = CurveFlowPolicy.from_pretrained(tmp_path).eval()
    gen = torch.Generator().manual_seed(1)
    for dtype, tol in ((torch.float64, 1e-9), (torch.float32, 1e-3)):
        loaded.to(dtype)
        for obs in _env_windows(N):
            rot = random_yaw(1, generator=gen)[0]
            trans = torch.randn(3, generator=gen, dtype=torch.float64) * 0.2
            moved = _transform({k: v.double() for k, v in obs.items()}, rot, trans)
            noise = torch.randn(1, cfg.horizon, ACT, generator=torch.Generator().manual_seed(2))

            def run(o, dtype=dtype, noise=noise):
                o = {k: v.to(dtype) for k, v in o.items()}
                return loaded.predict_action_chunk(o, noise=noise.to(dtype)).double()

            base, got = run(obs), run(moved)
            want = base.clone()
            want[..., :3] = base[..., :3] @ rot.T
            err = float((got - want).norm() / want.norm())
            assert err < tol, f"{dtype}: relative error {err:.2e}"


@pytest.mark.parametrize("key", ["observation.points", "observation.state"])
def test_select_action_rejects_a_non_finite_frame_when_it_arrives(key):
    """Also mid-chunk, when no chunk is predicted from it yet (the frame would otherwise wait in the queue)."""
    policy = CurveFlowPolicy(make_config()).eval()
    obs = {k: v[:, -1] for k, v in make_batch(b=2).items() if k != "action"}
    policy.select_action(obs)  # predicts a chunk; the next frames pop queued actions
    bad = {k: v.clone() for k, v in obs.items()}
    bad[key][1, 0] = float("nan")
    with pytest.raises(NonFiniteError, match=rf"'{key}' contains (1|3) NaN and 0 inf values \(shape \(2, "):
        policy.select_action(bad)


def test_non_finite_noise_given_to_the_policy_is_rejected():
    policy = CurveFlowPolicy(make_config()).eval()
    noise = torch.zeros(3, 8, ACT)
    noise[0, 0, 0] = float("inf")
    with pytest.raises(NonFiniteError, match=r"'noise' contains 0 NaN and 1 inf values"):
        policy.predict_action_chunk(make_batch(), noise=noise)
