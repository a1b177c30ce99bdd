"""CurveFlowConfig: registration, defaults from the paper, LeRobot hooks and feature validation."""

import pytest
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.optim import AdamWConfig
from lerobot.optim.schedulers import CosineAnnealingWithWarmupSchedulerConfig

from lerobot_curveflow.configuration_curveflow import CurveFlowConfig
from lerobot_curveflow.envs import fetch_schema

FETCH_LAYOUTS = dict(state_layout=list(fetch_schema.STATE_LAYOUT), action_layout=list(fetch_schema.ACTION_LAYOUT))


def _features(points=(512, 3), state=(8,), action=(4,)):
    inputs = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=state)}
    if points is not None:
        inputs["observation.points"] = PolicyFeature(type=FeatureType.STATE, shape=points)
    return inputs, {"action": PolicyFeature(type=FeatureType.ACTION, shape=action)}


def test_registered_under_curveflow():
    assert PreTrainedConfig.get_choice_class("curveflow") is CurveFlowConfig
    assert CurveFlowConfig(device="cpu").type == "curveflow"


def test_defaults_follow_the_paper_where_it_is_specific():
    cfg = CurveFlowConfig(device="cpu")
    assert (cfg.n_obs_steps, cfg.horizon, cfg.n_action_steps) == (2, 16, 8)
    assert cfg.observation_delta_indices == [-1, 0]
    assert cfg.action_delta_indices == list(range(-1, 15))
    assert cfg.reward_delta_indices is None
    assert cfg.flow_schedule == "curved" and cfg.curvature_weight > 0
    assert cfg.use_canonical and cfg.use_temporal
    # Departures from the paper, measured (README, Results): a yaw frame about gravity at the gripper.
    assert (cfg.canonical_group, cfg.canonical_origin, cfg.encoder_type) == ("so2", "state", "dp3")
    assert cfg.drop_n_last_frames == cfg.horizon - cfg.n_action_steps - cfg.n_obs_steps + 1
    opt = cfg.get_optimizer_preset()
    assert isinstance(opt, AdamWConfig) and opt.lr == cfg.optimizer_lr
    sched = cfg.get_scheduler_preset()
    assert isinstance(sched, CosineAnnealingWithWarmupSchedulerConfig)
    assert sched.num_warmup_steps == cfg.scheduler_warmup_steps


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"flow_schedule": "spline"}, "flow_schedule"),
        ({"solver": "dopri5"}, "solver"),
        ({"n_action_steps": 20}, "n_action_steps"),
        ({"horizon": 10}, "horizon"),
        ({"position_scale": 0.0}, "position_scale"),
        ({"canonical_group": "so3"}, "canonical_group"),
        ({"canonical_origin": "gripper"}, "canonical_origin"),
        ({"canonical_network": "pointnet++"}, "canonical_network"),
        ({"encoder_type": "pointnet"}, "encoder_type"),
    ],
)
def test_bad_values_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        CurveFlowConfig(device="cpu", **kwargs)


def test_validate_features_names_what_is_missing_and_found():
    inputs, outputs = _features(points=None)
    cfg = CurveFlowConfig(device="cpu", input_features=inputs, output_features=outputs)
    with pytest.raises(ValueError, match=r"observation\.points.*found.*observation\.state"):
        cfg.validate_features()
    inputs, _ = _features()
    cfg = CurveFlowConfig(device="cpu", input_features=inputs, output_features={})
    with pytest.raises(ValueError, match="'action'"):
        cfg.validate_features()


def test_depth_input_counts_as_point_source():
    inputs, outputs = _features(points=None)
    inputs["observation.images.external_depth"] = PolicyFeature(type=FeatureType.VISUAL, shape=(1, 64, 64))
    cfg = CurveFlowConfig(device="cpu", input_features=inputs, output_features=outputs, **FETCH_LAYOUTS)
    cfg.validate_features()
    assert list(cfg.depth_features) == ["observation.images.external_depth"]


def test_layout_sizes_must_add_up():
    inputs, outputs = _features(action=(7,))
    cfg = CurveFlowConfig(device="cpu", input_features=inputs, output_features=outputs, **FETCH_LAYOUTS)
    with pytest.raises(ValueError, match=r"action_layout.*(4.*7|7.*4)"):
        cfg.validate_features()
