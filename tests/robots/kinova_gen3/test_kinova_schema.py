"""The Kinova's one schema: the robot's features and the collector's dataset features agree with it."""

from lerobot_curveflow.geometry.layout import parse_layout, state_starts_with_action
from lerobot_curveflow.robots.kinova_gen3 import KinovaGen3, KinovaGen3Config, schema
from lerobot_curveflow.robots.kinova_gen3.collect import dataset_features


def test_layouts_add_up_to_the_keys_and_the_state_starts_with_the_action():
    state = parse_layout(schema.STATE_LAYOUT, size=schema.STATE_DIM, name="state_layout")
    action = parse_layout(schema.ACTION_LAYOUT, size=schema.ACTION_DIM, name="action_layout")
    assert (schema.STATE_DIM, schema.ACTION_DIM) == (17, 10)
    assert schema.STATE_KEYS[: schema.ACTION_DIM] == schema.ACTION_KEYS
    assert state_starts_with_action(state, action)  # what hold_action="auto" -> "pose" needs


def test_robot_and_collector_features_are_the_schemas(tmp_path):
    config = KinovaGen3Config(twin_realtime=False, calibration_dir=tmp_path)
    robot = KinovaGen3(config)  # features need no connection
    scalars = [k for k, v in robot.observation_features.items() if v is float]
    assert scalars == list(schema.STATE_KEYS)
    assert list(robot.action_features) == list(schema.ACTION_KEYS)
    for layout in ("depth_video", "depth"):
        features = dataset_features(config=config, rgb=False, layout=layout)
        assert features["observation.state"]["shape"] == (schema.STATE_DIM,)
        assert features["observation.state"]["names"] == list(schema.STATE_KEYS)
        assert features["action"]["shape"] == (schema.ACTION_DIM,)
        assert features["action"]["names"] == list(schema.ACTION_KEYS)
        depth = features[f"observation.images.{config.camera.name}_depth"]
        assert depth["dtype"] == ("video" if layout == "depth_video" else "image")
        assert depth["info"] == {"is_depth_map": True}
