"""Fixtures: connected Kinova Gen3 twins in synchronous mode (one physics period per command)."""

import pytest

from lerobot_curveflow.robots.kinova_gen3 import KinovaGen3, KinovaGen3Config


@pytest.fixture
def make_twin_robot(tmp_path):
    """Factory: ``make_twin_robot(**config overrides)`` -> connected robot, disconnected at teardown."""
    made = []

    def make(**overrides) -> KinovaGen3:
        kwargs = {"twin_realtime": False, "calibration_dir": tmp_path, "watchdog_periods": 3}
        kwargs.update(overrides)
        robot = KinovaGen3(KinovaGen3Config(**kwargs))
        robot.connect()
        made.append(robot)
        return robot

    yield make
    for r in made:  # disconnect() also ends the supervisor of a robot whose connection was lost
        if r.is_connected or r.backend is not None:
            r.disconnect()


@pytest.fixture
def robot(make_twin_robot):
    return make_twin_robot()


@pytest.fixture(scope="session")
def tiny_depth_policy():
    """``tiny_depth_policy(robot, root, **config overrides)`` (see ``_tiny_depth_policy``)."""
    return _tiny_depth_policy


def _tiny_depth_policy(robot: KinovaGen3, root, *, self_filter: dict | None = None, **overrides):
    """A tiny untrained CurveFlow on this robot's depth camera and state, its preprocessor built from the
    camera as a trained checkpoint's is (the collector's ``meta/curveflow_pointcloud.json`` written under
    ``root``, with ``self_filter`` when given): ``(policy, preprocessor, postprocessor)``."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_curveflow.configuration_curveflow import CurveFlowConfig
    from lerobot_curveflow.modeling_curveflow import CurveFlowPolicy
    from lerobot_curveflow.pointcloud.processor import DepthToPointsStep, write_pointcloud_meta
    from lerobot_curveflow.processor_curveflow import make_curveflow_pre_post_processors
    from lerobot_curveflow.robots.kinova_gen3.collect import CROP_MAX, CROP_MIN, PLANE_Z
    from lerobot_curveflow.robots.kinova_gen3.schema import (
        ACTION_KEYS,
        ACTION_LAYOUT,
        STATE_KEYS,
        STATE_LAYOUT,
    )

    cam = robot.config.camera
    depth_key = f"observation.images.{cam.name}_depth"
    spec = {**robot.depth_to_points_camera_spec(), "key": depth_key, "depth_scale": 1e-3}
    step = DepthToPointsStep(
        cameras=[spec],
        crop_min=list(CROP_MIN),
        crop_max=list(CROP_MAX),
        plane_z=PLANE_Z,
        num_points=64,
        self_filter=self_filter,
    )
    write_pointcloud_meta(root=root, step=step)
    settings = dict(
        num_points=64,
        down_dims=(16, 32),
        horizon=8,
        n_action_steps=4,
        drop_n_last_frames=3,
        time_embed_dim=16,
        dp3_channels=(16, 32),
        dp3_out_channels=16,
        num_inference_steps=2,
        use_ema=False,
    )
    config = CurveFlowConfig(
        device="cpu",
        input_features={
            depth_key: PolicyFeature(type=FeatureType.VISUAL, shape=(1, cam.height, cam.width)),
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(len(STATE_KEYS),)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(len(ACTION_KEYS),))},
        state_layout=list(STATE_LAYOUT),
        action_layout=list(ACTION_LAYOUT),
        **{**settings, **overrides},
    )
    config._runtime_dataset_meta = root
    policy = CurveFlowPolicy(config).eval()
    pre, post = make_curveflow_pre_post_processors(config)
    return policy, pre, post
