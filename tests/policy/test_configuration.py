"""CurveFlowConfig: registration, defaults from the paper, LeRobot hooks and feature validation."""

import dataclasses
import json
import re
from pathlib import Path

import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.optim.schedulers import CosineAnnealingWithWarmupSchedulerConfig

from lerobot_curveflow.configuration_curveflow import CurveFlowConfig
from lerobot_curveflow.envs import fetch_schema
from lerobot_curveflow.flow.curvature import CURVATURE_METHODS
from lerobot_curveflow.flow.path import TIME_SAMPLINGS
from lerobot_curveflow.flow.schedule import SCHEDULES
from lerobot_curveflow.optim import FusedAdamWConfig

FETCH_LAYOUTS = dict(
    state_layout=list(fetch_schema.STATE_LAYOUT), action_layout=list(fetch_schema.ACTION_LAYOUT)
)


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
    assert (cfg.n_obs_steps, cfg.horizon) == (2, 16)
    assert cfg.observation_delta_indices == [-1, 0]
    assert cfg.action_delta_indices == list(range(-1, 15))
    assert cfg.reward_delta_indices is None
    assert cfg.flow_schedule == "curved" and cfg.curvature_weight > 0
    assert cfg.use_canonical and cfg.use_temporal
    # Departures from the paper, measured (README, Results): a yaw frame about gravity at the gripper.
    assert (cfg.canonical_group, cfg.canonical_origin, cfg.encoder_type) == ("so2", "state", "dp3")
    # Replanning every 4 actions (Diffusion Policy: 8) is measured (README, Results); the training samples
    # stay those of Diffusion Policy's 8 executed actions (7 last frames dropped).
    assert (cfg.n_action_steps, cfg.drop_n_last_frames) == (4, 7)
    opt = cfg.get_optimizer_preset()
    assert isinstance(opt, FusedAdamWConfig) and opt.lr == cfg.optimizer_lr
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
        ({"shortcut_levels": 2.5}, "`shortcut_levels` must be an int"),
        ({"shortcut_levels": True}, "`shortcut_levels` must be an int"),
        (
            {"shortcut_levels": 17, "head_objective": "shortcut"},
            r"`shortcut_levels` must be an int in \[1, 16\]",
        ),
        ({"shortcut_levels": 0, "head_objective": "shortcut"}, "`shortcut_levels` must be an int"),
        ({"num_inference_steps": 0}, "`num_inference_steps` must be an int >= 1"),
        (
            {"use_temporal": False},
            r"encoder_type='dp3'.*set it true to load it.*n_obs_steps=1",
        ),  # a no-op there, so refused
    ],
)
def test_bad_values_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        CurveFlowConfig(device="cpu", **kwargs)


def test_temporal_layers_switch_off_on_the_transformer_only():
    cfg = CurveFlowConfig(device="cpu", encoder_type="equivariant", use_temporal=False)
    assert not cfg.use_temporal


def test_shortcut_levels_out_of_range_only_matter_to_the_shortcut_head():
    assert CurveFlowConfig(device="cpu", shortcut_levels=20).shortcut_levels == 20  # a velocity head's config


def test_a_shortcut_head_sampled_off_its_trained_jumps_warns(caplog):
    with caplog.at_level("WARNING"):
        CurveFlowConfig(device="cpu", head_objective="shortcut", num_inference_steps=4, shortcut_levels=3)
        CurveFlowConfig(device="cpu", head_objective="velocity", num_inference_steps=10)
    assert not caplog.records
    for steps, levels in ((10, 7), (8, 3)):  # between trained jumps; shorter than the shortest
        caplog.clear()
        with caplog.at_level("WARNING"):
            CurveFlowConfig(
                device="cpu", head_objective="shortcut", num_inference_steps=steps, shortcut_levels=levels
            )
        assert any(f"num_inference_steps={steps}" in r.getMessage() for r in caplog.records)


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


# --- wiring: every field documented, choices validated, new fields reach their modules -------------------

PINNED_CONFIG = Path(__file__).parent / "pinned" / "checkpoint"
NEW_FIELDS = {  # field: (default, a non-default value)
    "schedule_degree": (6, 4),
    "schedule_max_warp": (0.3, 0.2),
    "schedule_init_std": (0.0, 0.5),
    "curvature_method": ("finite_difference", "analytic"),
    "loss_power": (0.0, 0.5),
    "time_scale": (100.0, 10.0),
    "optimizer_fused": (True, False),
}


def _documented(doc: str) -> set[str]:
    """Names of the entries of a Google-style ``Args:`` section (``a / b: ...`` documents a and b)."""
    lines = doc.splitlines()
    start = next(i for i, line in enumerate(lines) if line.strip() == "Args:")
    indent = len(lines[start + 1]) - len(lines[start + 1].lstrip())
    names = set()
    for line in lines[start + 1 :]:
        if line.strip() and len(line) - len(line.lstrip()) < indent:
            break  # end of the section
        if len(line) - len(line.lstrip()) != indent:
            continue  # continuation of an entry
        head = re.match(r"\s*([A-Za-z0-9_ /]+):(\s|$)", line)
        assert head, f"not an Args entry: {line!r}"
        names.update(n.strip() for n in head.group(1).split("/"))
    return names


def test_every_field_is_documented_under_args():
    fields = {f.name for f in dataclasses.fields(CurveFlowConfig)}
    documented = _documented(CurveFlowConfig.__doc__)
    assert not fields - documented, f"fields without an Args entry: {sorted(fields - documented)}"
    assert not documented - fields, f"Args entries for no field: {sorted(documented - fields)}"
    # The check can fail: an entry renamed away is reported.
    broken = CurveFlowConfig.__doc__.replace("        time_sampling:", "        time_samplinx:")
    assert "time_sampling" not in _documented(broken)


@pytest.mark.parametrize(
    ("field", "allowed"),
    [
        ("time_sampling", ("uniform", "stratified", "logit_normal")),
        ("curvature_method", ("finite_difference", "analytic")),
        ("flow_schedule", ("curved", "linear")),
        ("solver", ("euler", "midpoint", "heun", "rk4")),
        ("head_objective", ("velocity", "mean_velocity", "shortcut")),
        ("inference_dtype", ("float32", "bfloat16")),
        ("inference_graph", ("eager", "traced")),
        ("hold_action", ("auto", "zero", "pose")),
        ("encoder_type", ("equivariant", "dp3")),
        ("canonical_group", ("se3", "so2")),
        ("canonical_origin", ("state", "centroid", "base")),
        ("canonical_network", ("pointnet", "dgcnn", "state")),
    ],
)
def test_a_bad_choice_names_the_field_and_the_allowed_values(field, allowed):
    with pytest.raises(ValueError, match=re.escape(f"`{field}` must be one of {allowed}, got 'bogus'")):
        CurveFlowConfig(device="cpu", **{field: "bogus"})


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"schedule_degree": 1}, "`schedule_degree` must be >= 2"),
        ({"schedule_max_warp": 0.5}, r"`schedule_max_warp` must be in \(0, 0.5\)"),
        ({"schedule_max_warp": 0.0}, r"`schedule_max_warp` must be in \(0, 0.5\)"),
        ({"schedule_init_std": -0.1}, "`schedule_init_std` must be >= 0"),
        ({"loss_power": -1.0}, "`loss_power` must be >= 0"),
        ({"time_scale": 0.0}, "`time_scale` must be > 0"),
    ],
)
def test_bad_schedule_values_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        CurveFlowConfig(device="cpu", **kwargs)


@pytest.mark.parametrize(
    ("field", "values"),
    [
        ("time_sampling", TIME_SAMPLINGS),
        ("curvature_method", CURVATURE_METHODS),
        ("flow_schedule", SCHEDULES),
    ],
)
def test_every_choice_the_modules_define_is_accepted(field, values):
    for value in values:
        assert getattr(CurveFlowConfig(device="cpu", **{field: value}), field) == value


def _tiny(**kw) -> CurveFlowConfig:
    inputs, outputs = _features(points=(16, 3))
    return CurveFlowConfig(
        device="cpu", input_features=inputs, output_features=outputs, num_points=16, horizon=8,
        n_action_steps=4, down_dims=(16, 32), dp3_channels=(16,), dp3_out_channels=8, time_embed_dim=8,
        canonical_channels=4, use_ema=False, **FETCH_LAYOUTS, **kw,
    )  # fmt: skip


def test_new_fields_round_trip_and_reach_the_modules(tmp_path):
    from lerobot_curveflow.flow.unet import SinusoidalTimeEmbedding
    from lerobot_curveflow.modeling_curveflow import CurveFlowPolicy

    changed = {name: value for name, (_, value) in NEW_FIELDS.items()}
    policy = CurveFlowPolicy(_tiny(time_sampling="logit_normal", **changed))
    policy.save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    assert {k: saved[k] for k in changed} == changed and saved["time_sampling"] == "logit_normal"
    loaded = CurveFlowPolicy.from_pretrained(tmp_path)
    assert {k: getattr(loaded.config, k) for k in changed} == changed
    for p in (policy, loaded):
        head = p.model.head
        assert (head.curvature_method, head.time_sampling) == ("analytic", "logit_normal")
        for warp in (head.schedule.warp_a, head.schedule.warp_b):
            assert (warp.degree, warp.max_warp, warp.logits.shape) == (4, 0.2, (4,))
        assert head.loss_power == 0.5
        assert {m.scale for m in head.unet.modules() if isinstance(m, SinusoidalTimeEmbedding)} == {10.0}
    # init_std > 0 is a random start (the default 0 starts at the linear path).
    assert bool((policy.model.head.schedule.warp_a.logits != 0).any())
    sd, sd2 = policy.state_dict(), loaded.state_dict()
    assert all(torch.equal(sd[k], sd2[k]) for k in sd)


def test_an_old_config_without_the_new_fields_loads_with_todays_behaviour():
    """The pinned checkpoint's config.json predates the fields: draccus fills in defaults equal to the values
    that were hard-coded, so its schedule and regulariser are what they were."""
    from lerobot_curveflow.modeling_curveflow import CurveFlowPolicy

    raw = json.loads((PINNED_CONFIG / "config.json").read_text())
    assert not set(NEW_FIELDS) & set(raw)
    cfg = PreTrainedConfig.from_pretrained(PINNED_CONFIG)
    assert isinstance(cfg, CurveFlowConfig)
    assert {k: getattr(cfg, k) for k in NEW_FIELDS} == {k: d for k, (d, _) in NEW_FIELDS.items()}
    head = CurveFlowPolicy.from_pretrained(PINNED_CONFIG).model.head
    assert head.curvature_method == "finite_difference"
    assert (head.schedule.warp_a.degree, head.schedule.warp_a.max_warp) == (6, 0.3)


def test_a_time_grid_must_fit_the_sampler_it_is_for(tmp_path):
    cfg = CurveFlowConfig(device="cpu", num_inference_steps=2, inference_time_grid=[1.0, 0.35, 0.0])
    assert cfg.inference_time_grid == (1.0, 0.35, 0.0)
    from lerobot_curveflow.modeling_curveflow import CurveFlowPolicy

    head = CurveFlowPolicy(_tiny(num_inference_steps=2, inference_time_grid=[1.0, 0.35, 0.0])).model.head
    assert (head.num_inference_steps, head.time_grid) == (2, [1.0, 0.35, 0.0])
    with pytest.raises(ValueError, match="3 times from 1.0 to 0.0.*inference_time_grid=null"):
        CurveFlowConfig(device="cpu", num_inference_steps=2, inference_time_grid=[1.0, 0.0])
    with pytest.raises(ValueError, match="strictly decreasing"):
        CurveFlowConfig(device="cpu", num_inference_steps=2, inference_time_grid=[1.0, 1.2, 0.0])
    for bad in (dict(solver="heun"), dict(head_objective="mean_velocity")):
        with pytest.raises(ValueError, match="Euler steps of the velocity head"):
            CurveFlowConfig(device="cpu", num_inference_steps=2, inference_time_grid=[1.0, 0.35, 0.0], **bad)
    # Saved with the checkpoint; evaluating at another NFE clears it from the command line.
    cfg.save_pretrained(tmp_path)
    assert CurveFlowConfig.from_pretrained(tmp_path).inference_time_grid == (1.0, 0.35, 0.0)
    with pytest.raises(Exception) as info:  # draccus wraps the config's ValueError
        CurveFlowConfig.from_pretrained(tmp_path, cli_overrides=["--num_inference_steps=4"])
    assert "inference_time_grid=null" in str(info.value) + str(info.value.__cause__)
    other = CurveFlowConfig.from_pretrained(
        tmp_path, cli_overrides=["--num_inference_steps=4", "--inference_time_grid=null"]
    )
    assert (other.num_inference_steps, other.inference_time_grid) == (4, None)


def test_a_saved_n_action_steps_wins_over_the_default_and_the_command_line_over_both(tmp_path):
    # Checkpoints trained before the default became 4 keep replanning every 8 unless told otherwise.
    CurveFlowConfig(device="cpu", n_action_steps=8).save_pretrained(tmp_path)
    assert CurveFlowConfig.from_pretrained(tmp_path).n_action_steps == 8
    assert CurveFlowConfig.from_pretrained(tmp_path, cli_overrides=["--n_action_steps=4"]).n_action_steps == 4
