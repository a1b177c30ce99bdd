"""The rotation-commuting normalizer and the processor pipelines (round trip, save/load)."""

import dataclasses

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.processor import PolicyProcessorPipeline

from lerobot_curveflow.configuration_curveflow import CurveFlowConfig
from lerobot_curveflow.envs import fetch_schema
from lerobot_curveflow.geometry.rotations import random_rotation
from lerobot_curveflow.processor_curveflow import (
    CurveFlowNormalizerStep,
    layout_scales,
    make_curveflow_pre_post_processors,
)
from lerobot_curveflow.validation import NonFiniteError


def _stats(gen):
    def block(d):
        lo = -torch.rand(d, generator=gen) - 0.5
        hi = torch.rand(d, generator=gen) + 0.5
        return {
            "mean": torch.randn(d, generator=gen),
            "std": torch.rand(d, generator=gen) + 0.1,
            "min": lo,
            "max": hi,
        }

    return {"observation.state": block(8), "action": block(4)}


def _config():
    return CurveFlowConfig(
        device="cpu",
        input_features={
            "observation.points": PolicyFeature(type=FeatureType.STATE, shape=(64, 3)),
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(8,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(4,))},
        state_layout=list(fetch_schema.STATE_LAYOUT),
        action_layout=list(fetch_schema.ACTION_LAYOUT),
    )


def test_vector_slices_get_one_isotropic_scale_and_positions_are_untouched():
    gen = torch.Generator().manual_seed(0)
    stats = _stats(gen)
    off, scale = layout_scales(
        ["vector:3", "scalar:1"], stats["action"], name="action_layout", size=4, eps=1e-4
    )
    assert torch.all(off[:3] == 0) and torch.allclose(scale[:3], scale[0].expand(3))
    expected = torch.sqrt((stats["action"]["std"][:3] ** 2 + stats["action"]["mean"][:3] ** 2).mean())
    assert torch.allclose(scale[0], expected)
    lo, hi = stats["action"]["min"][3], stats["action"]["max"][3]
    assert torch.allclose(off[3], (hi + lo) / 2) and torch.allclose(scale[3], (hi - lo) / 2)
    off, scale = layout_scales(FETCH := ["position:3", "position:3", "scalar:2"], stats["observation.state"],
                               name="state_layout", size=8, eps=1e-4)  # fmt: skip
    assert FETCH and torch.all(off[:6] == 0) and torch.all(scale[:6] == 1)


def test_normalisation_commutes_with_rotations():
    gen = torch.Generator().manual_seed(1)
    step = CurveFlowNormalizerStep(
        state_layout=["position:3", "position:3", "scalar:2"], action_layout=["vector:3", "scalar:1"],
        state_dim=8, action_dim=4, stats=_stats(gen),
    )  # fmt: skip
    rot = random_rotation(1, generator=gen, dtype=torch.float32)[0]
    action = torch.randn(5, 4, generator=gen)
    rotated = action.clone()
    rotated[:, :3] = action[:, :3] @ rot.T
    norm, norm_rot = step.normalize_action(action), step.normalize_action(rotated)
    assert torch.allclose(norm_rot[:, :3], norm[:, :3] @ rot.T, atol=1e-6)
    assert torch.allclose(norm_rot[:, 3], norm[:, 3])
    assert torch.allclose(step.unnormalize_action(norm), action, atol=1e-6)


def test_wrong_size_names_the_key():
    step = CurveFlowNormalizerStep(
        state_layout=["scalar:2"], action_layout=["scalar:1"], state_dim=2, action_dim=1
    )
    with pytest.raises(ValueError, match="'action' has last dimension 3"):
        step.normalize_action(torch.zeros(2, 3))
    with pytest.raises(ValueError, match=r"Statistics 'mean' of 'action_layout' have 2 values, expected 1"):
        layout_scales(["scalar:1"], {k: torch.zeros(2) for k in ("mean", "std", "min", "max")},
                      name="action_layout", size=1, eps=1e-4)  # fmt: skip


def test_pipelines_round_trip_and_reload(tmp_path):
    gen = torch.Generator().manual_seed(2)
    cfg = _config()
    pre, post = make_curveflow_pre_post_processors(cfg, dataset_stats=_stats(gen))
    batch = {
        "observation.points": torch.randn(2, 64, 3, generator=gen),
        "observation.state": torch.randn(2, 8, generator=gen),
        "action": torch.randn(2, 4, generator=gen),
    }
    out = pre(dict(batch))
    assert out["observation.points"].shape == (2, 64, 3)
    assert torch.equal(out["observation.points"], batch["observation.points"])  # points are untouched
    assert not torch.allclose(out["action"], batch["action"])
    assert torch.allclose(post(out["action"]), batch["action"], atol=1e-6)

    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    pre2 = PolicyProcessorPipeline.from_pretrained(tmp_path, config_filename="policy_preprocessor.json")
    out2 = pre2(dict(batch))
    for key in out:
        if isinstance(out[key], torch.Tensor):
            assert torch.equal(out[key], out2[key]), key
    # lerobot-train --resume and lerobot-eval --policy.path address LeRobot's steps by name.
    names = [type(s).__name__ for s in pre2.steps]
    assert "NormalizerProcessorStep" in names and "DeviceProcessorStep" in names


@pytest.mark.parametrize(
    "layouts, prefix",
    [
        ((["position:3", "position:3", "scalar:2"], ["vector:3", "scalar:1"]), False),  # Fetch: deltas
        ((["position:3", "scalar:1", "scalar:4"], ["position:3", "scalar:1"]), True),  # absolute targets
    ],
)
def test_hold_candidates_are_added_for_empty_views_and_unnormalise_to_the_raw_holds(layouts, prefix):
    from lerobot.lerobot_types import TransitionKey

    from lerobot_curveflow.configuration_curveflow import OBS_HOLD_STATE, OBS_HOLD_ZERO
    from lerobot_curveflow.pointcloud.processor import POINTS_EMPTY_KEY

    gen = torch.Generator().manual_seed(3)
    state_layout, action_layout = layouts
    common = dict(
        state_layout=state_layout, action_layout=action_layout, state_dim=8, action_dim=4, stats=_stats(gen)
    )
    norm, unnorm = CurveFlowNormalizerStep(**common), CurveFlowNormalizerStep(**common, inverse=True)
    state = torch.randn(2, 8, generator=gen)
    obs = {"observation.state": state, POINTS_EMPTY_KEY: torch.tensor([False, False])}
    assert OBS_HOLD_ZERO not in norm({TransitionKey.OBSERVATION: obs})[TransitionKey.OBSERVATION]
    obs[POINTS_EMPTY_KEY] = torch.tensor([True, False])
    out = norm({TransitionKey.OBSERVATION: obs})[TransitionKey.OBSERVATION]

    def raw(key):
        return unnorm({TransitionKey.ACTION: out[key]})[TransitionKey.ACTION]

    torch.testing.assert_close(raw(OBS_HOLD_ZERO), torch.zeros(2, 4), atol=1e-6, rtol=0)
    assert (OBS_HOLD_STATE in out) == prefix
    if prefix:
        torch.testing.assert_close(raw(OBS_HOLD_STATE), state[:, :4], atol=1e-6, rtol=0)


@pytest.mark.parametrize(
    ("key", "index", "message"),
    [
        (
            "observation.points",
            (1, 5, 2),
            r"'observation.points' contains 1 NaN and 0 inf values \(shape \(2, 64, 3\)\)",
        ),
        (
            "observation.state",
            (0, 3),
            r"'observation.state' contains 1 NaN and 0 inf values \(shape \(2, 8\)\)",
        ),
        ("action", (1, 0), r"'action' contains 1 NaN and 0 inf values \(shape \(2, 4\)\)"),
    ],
)
def test_the_preprocessor_rejects_non_finite_inputs_naming_the_key(key, index, message):
    gen = torch.Generator().manual_seed(3)
    pre, _ = make_curveflow_pre_post_processors(_config(), dataset_stats=_stats(gen))
    batch = {
        "observation.points": torch.randn(2, 64, 3, generator=gen),
        "observation.state": torch.randn(2, 8, generator=gen),
        "action": torch.randn(2, 4, generator=gen),
    }
    pre({k: v.clone() for k, v in batch.items()})  # finite: passes
    batch[key][index] = float("nan")
    with pytest.raises(NonFiniteError, match=message):
        pre(batch)


def test_a_live_non_finite_state_keeps_the_rows_last_finite_state_and_is_marked():
    from lerobot.lerobot_types import TransitionKey

    from lerobot_curveflow.configuration_curveflow import OBS_HOLD_STATE, STATE_NONFINITE_KEY

    gen = torch.Generator().manual_seed(5)
    norm = CurveFlowNormalizerStep(
        state_layout=["position:3", "scalar:1", "scalar:4"],
        action_layout=["position:3", "scalar:1"],
        state_dim=8,
        action_dim=4,
        stats=_stats(gen),
    )

    def live(state):
        return norm({TransitionKey.OBSERVATION: {"observation.state": state}})[TransitionKey.OBSERVATION]

    first = torch.randn(2, 8, generator=gen)
    bad = first + 1.0
    bad[1, 2] = float("nan")
    with pytest.raises(
        NonFiniteError, match=r"^'observation.state' contains 1 NaN .*no finite state of this shape before it"
    ):
        live(bad)  # nothing to hold at yet: the first frame of the episode raises, naming why
    out = live(first)
    assert out[STATE_NONFINITE_KEY].tolist() == [False, False] and OBS_HOLD_STATE not in out
    out = live(bad)
    assert out[STATE_NONFINITE_KEY].tolist() == [False, True]
    torch.testing.assert_close(out["observation.state"][0], norm.normalize_state(bad[0]))
    torch.testing.assert_close(out["observation.state"][1], norm.normalize_state(first[1]))
    torch.testing.assert_close(out[OBS_HOLD_STATE][1], norm.normalize_action(first[1, :4]))
    again = bad.clone()
    again[1] = float("inf")
    out = live(again)  # a second bad frame still holds at the last finite state, not the bad one
    torch.testing.assert_close(out["observation.state"][1], norm.normalize_state(first[1]))
    norm.reset()  # a new episode forgets it
    with pytest.raises(NonFiniteError):
        live(bad)
    # A dataset sample (with an action) is neither marked nor remembered as the last live state.
    sample = norm(
        {TransitionKey.OBSERVATION: {"observation.state": first}, TransitionKey.ACTION: first[:, :4]}
    )
    assert STATE_NONFINITE_KEY not in sample[TransitionKey.OBSERVATION] and norm._last_state is None
    # An unbatched (S,) frame and a (B, m, S) window: each row is replaced whole.
    one = first[0]
    live(one)
    broken = torch.full_like(one, float("nan"))
    out = live(broken)
    assert out[STATE_NONFINITE_KEY].tolist() == [True]
    torch.testing.assert_close(out["observation.state"], norm.normalize_state(one))
    norm.reset()
    window = torch.randn(2, 3, 8, generator=gen)
    live(window)
    glitch = window + 1.0
    glitch[0, 1, 5] = float("inf")
    out = live(glitch)
    assert out[STATE_NONFINITE_KEY].tolist() == [True, False]
    torch.testing.assert_close(out["observation.state"][0], norm.normalize_state(window[0]))
    torch.testing.assert_close(out["observation.state"][1], norm.normalize_state(glitch[1]))
    with pytest.raises(
        NonFiniteError, match=r"^'observation.state' contains 1 NaN and 0 inf values \(shape \(2, 8\)\)$"
    ):
        norm({TransitionKey.OBSERVATION: {"observation.state": bad}, TransitionKey.ACTION: torch.zeros(2, 4)})


def test_a_points_policy_through_its_preprocessor_acts_as_before_and_holds_on_a_non_finite_state():
    """Fetch-like inputs (points given, no depth step, delta actions): the always-present all-False mark
    changes no action; a NaN state gives the zero hold, and max_empty_frames of them in a row stop it."""
    from lerobot_curveflow.modeling_curveflow import CurveFlowPolicy
    from lerobot_curveflow.pointcloud.processor import EmptyViewError

    gen = torch.Generator().manual_seed(4)
    small = dict(
        num_points=64, down_dims=(16, 32), time_embed_dim=16, dp3_channels=(16, 32), dp3_out_channels=16
    )
    config = dataclasses.replace(_config(), max_empty_frames=3, num_inference_steps=2, use_ema=False, **small)
    torch.manual_seed(0)
    policy = CurveFlowPolicy(config).eval()
    pre, post = make_curveflow_pre_post_processors(config, dataset_stats=_stats(gen))
    frames = [
        {
            "observation.points": torch.randn(1, 64, 3, generator=gen),
            "observation.state": torch.randn(1, 8, generator=gen),
        }
        for _ in range(6)
    ]

    def run(drop_mark):
        policy.reset()
        pre.reset()
        out = []
        for i, frame in enumerate(frames):
            batch = pre(dict(frame))
            if drop_mark:
                batch.pop("observation.state_nonfinite")
            out.append(policy.select_action(batch, generator=torch.Generator().manual_seed(i)))
        return torch.cat(out)

    torch.testing.assert_close(run(drop_mark=True), run(drop_mark=False), rtol=0, atol=0)
    policy.reset()
    pre.reset()
    policy.select_action(pre(dict(frames[0])))
    nan = {**frames[1], "observation.state": torch.full((1, 8), float("nan"))}
    for _ in range(2):
        held = post(policy.select_action(pre(dict(nan))))
        torch.testing.assert_close(held, torch.zeros(1, 4), atol=1e-6, rtol=0)  # the zero delta
    with pytest.raises(EmptyViewError, match=r"^3 consecutive unusable live frame.*state feedback\.$"):
        policy.select_action(pre(dict(nan)))
    # lerobot-eval resets only the policy between episodes: the preprocessor still has the last episode's
    # state, and the policy refuses to hold with it on the new episode's first frame.
    policy.reset()
    with pytest.raises(NonFiniteError, match=r"first frame since policy.reset"):
        policy.select_action(pre(dict(nan)))
