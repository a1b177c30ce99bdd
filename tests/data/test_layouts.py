"""The policy's layouts come from the dataset when none are given; a given one must equal the dataset's.

Through LeRobot's own ``make_policy`` / ``make_pre_post_processors`` (what ``lerobot-train`` calls) on the
tiny Fetch dataset of the collector; the Kinova twin dataset is tested in tests/robots/kinova_gen3/.
"""

import json
import shutil

import pytest
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.utils.feature_utils import dataset_to_policy_features

from lerobot_curveflow.configuration_curveflow import CurveFlowConfig
from lerobot_curveflow.data.layouts import dataset_layouts, resolve_layouts
from lerobot_curveflow.envs import fetch_schema
from lerobot_curveflow.modeling_curveflow import CurveFlowPolicy
from lerobot_curveflow.pointcloud.processor import DATASET_POINTCLOUD_META
from lerobot_curveflow.processor_curveflow import make_curveflow_pre_post_processors

# A small policy (the layouts are what is under test, not the network).
TINY = dict(
    device="cpu", down_dims=(16, 32), horizon=8, n_action_steps=4, drop_n_last_frames=3, num_points=64,
    dp3_channels=(16, 32), dp3_out_channels=16, time_embed_dim=16, num_inference_steps=2, use_ema=False,
)  # fmt: skip
FETCH_STATE, FETCH_ACTION = list(fetch_schema.STATE_LAYOUT), list(fetch_schema.ACTION_LAYOUT)


def _make(meta, **overrides):
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    cfg = CurveFlowConfig(**{**TINY, **overrides})
    policy = make_policy(cfg, ds_meta=meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    return cfg, policy, pre, post


def _normalizer_layouts(pipeline):
    (step,) = [s for s in pipeline.steps if type(s).__name__ == "CurveFlowNormalizerStep"]
    return step.state_layout, step.action_layout


def test_fetch_dataset_gives_its_layouts_and_the_checkpoint_keeps_them(tiny, tmp_path):
    meta = LeRobotDatasetMetadata("local/curveflow_fetch_push", root=tiny)
    assert dataset_layouts(meta) == {"state_layout": FETCH_STATE, "action_layout": FETCH_ACTION}
    cfg, policy, pre, post = _make(meta)  # no layouts given
    assert (cfg.state_layout, cfg.action_layout) == (FETCH_STATE, FETCH_ACTION)
    assert policy._hold_mode == "zero"  # from the dataset's layouts: delta actions
    assert _normalizer_layouts(pre) == (FETCH_STATE, FETCH_ACTION) == _normalizer_layouts(post)
    # The resolved layouts are saved: config.json and the processor JSON; loading needs no dataset.
    policy.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    assert (saved["state_layout"], saved["action_layout"]) == (FETCH_STATE, FETCH_ACTION)
    steps = json.loads((tmp_path / "policy_preprocessor.json").read_text())["steps"]
    (norm,) = [s["config"] for s in steps if s.get("registry_name") == "curveflow_normalizer"]
    assert (norm["state_layout"], norm["action_layout"]) == (FETCH_STATE, FETCH_ACTION)
    loaded = CurveFlowPolicy.from_pretrained(tmp_path)
    assert (loaded.config.state_layout, loaded.config.action_layout) == (FETCH_STATE, FETCH_ACTION)


def test_the_same_layouts_given_are_accepted(tiny):
    meta = LeRobotDatasetMetadata("local/curveflow_fetch_push", root=tiny)
    spaced = ["position: 3", "position:3", "scalar:2"]  # spelling aside, the dataset's
    cfg, *_ = _make(meta, state_layout=spaced, action_layout=FETCH_ACTION)
    assert cfg.state_layout == FETCH_STATE  # stored as the dataset spells it
    assert cfg.action_layout == FETCH_ACTION


def test_a_wrong_layout_of_the_right_size_is_an_error_naming_both(tiny):
    meta = LeRobotDatasetMetadata("local/curveflow_fetch_push", root=tiny)
    wrong = ["position:3", "vector:3", "scalar:2"]  # 8 values: no size check catches it
    with pytest.raises(ValueError, match="state_layout") as err:
        _make(meta, state_layout=wrong)
    message = str(err.value)
    assert str(wrong) in message and str(FETCH_STATE) in message and str(tiny) in message
    # The processor factory checks the same (it may be called on its own).
    features = dataset_to_policy_features(meta.features)
    cfg = CurveFlowConfig(
        **TINY,
        action_layout=["scalar:4"],
        input_features={k: v for k, v in features.items() if k != "action"},
        output_features={"action": features["action"]},
    )
    cfg._runtime_dataset_meta = meta
    with pytest.raises(ValueError, match=r"action_layout \['scalar:4'\].*\['vector:3', 'scalar:1'\]"):
        make_curveflow_pre_post_processors(cfg)


def _without_layouts(tiny, root):
    shutil.copytree(tiny, root)
    path = root / DATASET_POINTCLOUD_META
    payload = json.loads(path.read_text())
    del payload["state_layout"], payload["action_layout"]
    path.write_text(json.dumps(payload))
    return LeRobotDatasetMetadata("local/curveflow_fetch_push", root=root)


def test_an_older_dataset_without_layouts_needs_them_given(tiny, tmp_path):
    meta = _without_layouts(tiny, tmp_path / "old")
    with pytest.raises(ValueError, match=r"--policy\.state_layout=.*") as err:
        _make(meta)
    assert "older collector" in str(err.value) and str(tmp_path / "old") in str(err.value)
    cfg, *_ = _make(meta, state_layout=FETCH_STATE, action_layout=FETCH_ACTION)
    assert cfg.state_layout == FETCH_STATE


def test_no_dataset_and_no_layouts_names_the_flag():
    features = dict(
        input_features={
            "observation.points": PolicyFeature(type=FeatureType.STATE, shape=(64, 3)),
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(8,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(4,))},
    )
    with pytest.raises(ValueError, match=r"no dataset.*--policy\.state_layout"):
        CurveFlowPolicy(CurveFlowConfig(**TINY, **features))
    given = CurveFlowConfig(**TINY, **features, state_layout=FETCH_STATE, action_layout=FETCH_ACTION)
    assert CurveFlowPolicy(given).config.state_layout == FETCH_STATE


def test_resolve_layouts_on_a_root_path_and_a_single_string(tiny):
    class Bare:
        state_layout = None
        action_layout = None

    assert resolve_layouts(Bare(), tiny) == (FETCH_STATE, FETCH_ACTION)
    bare = Bare()
    bare.state_layout = "position:3,position:3,scalar:2"
    with pytest.raises(ValueError, match="single string"):
        resolve_layouts(bare, tiny)


def test_joint_space_layouts_put_the_actions_joints_first():
    cfg = CurveFlowConfig(joint_space=True)
    cfg.input_features = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(9,))}
    cfg.output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(6,))}
    assert resolve_layouts(cfg) == (["scalar:6", "scalar:3"], ["scalar:6"])
    cfg = CurveFlowConfig(joint_space=True, state_layout=["scalar:9"])  # a given layout wins
    cfg.input_features = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(9,))}
    cfg.output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(6,))}
    assert resolve_layouts(cfg) == (["scalar:9"], ["scalar:6"])
