"""The twin's tasks: registry and config, seeded layouts, splits, success predicates, the experts.

The experts run without rendering (``observe_camera=False``: the same episode, faster); the success
rates over 100 seeds and a recorded demo of a task are the slow tests
(``benchmarks/kinova_expert_success.py`` prints the rates).
"""

import json
import math

import mujoco
import numpy as np
import pytest

from lerobot_curveflow.robots.kinova_gen3 import KinovaGen3Config
from lerobot_curveflow.robots.kinova_gen3.collect import run_expert_episode
from lerobot_curveflow.robots.kinova_gen3.tasks import TASK_NAMES, get_task
from lerobot_curveflow.robots.kinova_gen3.tasks.base import SceneState, quat_yaw, yaw_rotation
from lerobot_curveflow.robots.kinova_gen3.tasks.battery_slot import CLEARANCE, block_in_slot
from lerobot_curveflow.robots.kinova_gen3.tasks.ring_peg import PEG_BASE_THICKNESS, PEG_HEIGHT, ring_on_peg
from lerobot_curveflow.robots.kinova_gen3.tasks.sort_shapes import BIN_HEIGHTS, part_in_matching_bin
from lerobot_curveflow.robots.kinova_gen3.tasks.tool_container import CONTAINER_WALL, tool_in_container

NEW_TASKS = ("sort_shapes", "ring_peg", "battery_slot", "tool_container")
ORIENTATION_TASKS = ("battery_slot", "tool_container")


def test_registry_and_config_name_the_tasks(tmp_path):
    assert set(NEW_TASKS) < set(TASK_NAMES) and "sort" in TASK_NAMES
    assert KinovaGen3Config(calibration_dir=tmp_path).task == "sort"  # the default stays the first task
    with pytest.raises(ValueError, match="task must be one of") as err:
        KinovaGen3Config(calibration_dir=tmp_path, task="stack")
    assert all(name in str(err.value) for name in TASK_NAMES)
    with pytest.raises(ValueError, match="task_split"):
        KinovaGen3Config(calibration_dir=tmp_path, task="ring_peg", task_split="test")
    with pytest.raises(ValueError, match="unknown kinova_gen3 twin task"):
        get_task("stack")
    assert {t for t in TASK_NAMES if get_task(t).orientation_matters} == set(ORIENTATION_TASKS)


@pytest.mark.parametrize("name", TASK_NAMES)
def test_layouts_are_seeded_random_in_yaw_and_split(name):
    task = get_task(name)
    a = task.sample_layout(np.random.default_rng(7))
    b = task.sample_layout(np.random.default_rng(7))
    c = task.sample_layout(np.random.default_rng(8))
    np.testing.assert_array_equal(a.object_position, b.object_position)
    np.testing.assert_array_equal(a.target_position, b.target_position)
    assert a.object_yaw == b.object_yaw and a.target_yaw == b.target_yaw
    assert not np.allclose(a.object_position, c.object_position)
    train = [task.sample_layout(np.random.default_rng(s)) for s in range(40)]
    unseen = [task.sample_layout(np.random.default_rng(s), split="unseen") for s in range(40)]
    train_objects, unseen_objects = {lay.object for lay in train}, {lay.object for lay in unseen}
    assert train_objects == {v.name for v in task.objects(split="train")}
    assert unseen_objects == {v.name for v in task.objects(split="unseen")}
    assert not train_objects & unseen_objects  # held-out objects
    train_geoms = {v.geoms for v in task.objects(split="train")}
    assert not train_geoms & {v.geoms for v in task.objects(split="unseen")}  # other shapes or sizes
    yaws = np.degrees([lay.object_yaw for lay in train])
    spread = 45 if name == "sort" else 90  # the first task's cube looks the same every 90 deg
    assert yaws.min() < -0.6 * spread and yaws.max() > 0.6 * spread
    for lay in train:  # object on the right of the arm, its target on the left
        assert lay.object_position[1] < 0 < lay.target_position[1]
    if task.orientation_matters:
        target_yaws = np.degrees([lay.target_yaw for lay in train])
        assert target_yaws.min() < -50 and target_yaws.max() > 50


def _state(*, task, layout, position, rotation=None, target=None, target_yaw=None):
    return SceneState(
        object_position=np.asarray(position, dtype=np.float64),
        object_rotation=np.eye(3) if rotation is None else rotation,
        target_position=layout.target_position if target is None else np.asarray(target),
        target_yaw=layout.target_yaw if target_yaw is None else target_yaw,
        layout=layout,
    )


def test_predicates_on_hand_placed_states():
    # Sorting by shape: inside the bin and below its rim.
    bin_ = np.array([0.5, 0.2, 0.0])
    h = BIN_HEIGHTS["cylinder"]
    assert part_in_matching_bin(part_position=bin_ + [0.05, -0.05, 0.03], bin_position=bin_, bin_height=h)
    assert not part_in_matching_bin(part_position=bin_ + [0.08, 0.0, 0.03], bin_position=bin_, bin_height=h)
    assert not part_in_matching_bin(
        part_position=bin_ + [0.0, 0.0, h + 0.01], bin_position=bin_, bin_height=h
    )
    # Ring: around the peg's axis and below its top.
    peg = np.array([0.5, 0.2, 0.0])
    low = PEG_BASE_THICKNESS + 0.01
    assert ring_on_peg(ring_position=peg + [0.01, 0.0, low], peg_position=peg, r_in=0.027, height=0.02)
    assert not ring_on_peg(ring_position=peg + [0.03, 0.0, low], peg_position=peg, r_in=0.027, height=0.02)
    assert not ring_on_peg(ring_position=peg + [0.0, 0.0, PEG_HEIGHT + 0.01], peg_position=peg, r_in=0.027,
                           height=0.02)  # fmt: skip
    # Battery: upright, down in the pocket (turned with the slot), not on top of it, not lying.
    half, slot, yaw = (0.025, 0.011, 0.035), np.array([0.5, 0.2, 0.0]), math.radians(60)
    rot = yaw_rotation(yaw)
    kw = dict(block_half=half, slot_position=slot, slot_yaw=yaw)
    assert block_in_slot(block_position=slot + [0, 0, half[2]], block_rotation=rot, **kw)
    off = slot + rot @ [0.0, half[1] + CLEARANCE, half[2]]  # beside the pocket, across its narrow axis
    assert not block_in_slot(block_position=off, block_rotation=rot, **kw)
    assert not block_in_slot(block_position=slot + [0, 0, half[2] + 0.03], block_rotation=rot, **kw)
    lying = rot @ np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    assert not block_in_slot(block_position=slot + [0, 0, half[1]], block_rotation=lying, **kw)
    # Tool: flat, both ends inside the long footprint and below the rim; across the box it is out.
    box, yaw = np.array([0.5, 0.2, 0.0]), math.radians(-30)
    kw = dict(tool_half_length=0.095, container_position=box, container_yaw=yaw)
    z = CONTAINER_WALL + 0.0125
    assert tool_in_container(tool_position=box + [0, 0, z], tool_rotation=yaw_rotation(yaw), **kw)
    assert tool_in_container(tool_position=box + [0, 0, z], tool_rotation=yaw_rotation(yaw + math.pi), **kw)
    assert not tool_in_container(tool_position=box + [0, 0, z], tool_rotation=yaw_rotation(yaw + 1.2), **kw)
    assert not tool_in_container(tool_position=box + [0, 0, 0.08], tool_rotation=yaw_rotation(yaw), **kw)
    tilted = yaw_rotation(yaw) @ np.array([[math.cos(0.6), 0, math.sin(0.6)], [0, 1, 0], [-math.sin(0.6), 0,
                                                                                          math.cos(0.6)]])  # fmt: skip
    assert not tool_in_container(tool_position=box + [0, 0, 0.04], tool_rotation=tilted, **kw)


def _place_and_settle(twin, *, position, yaw, periods=20):
    """Put the episode's object at ``position`` (3,) turned by ``yaw`` and let physics settle it."""
    q = twin._object_q[twin.layout.object]
    twin.data.qpos[q : q + 3] = position
    twin.data.qpos[q + 3 : q + 7] = quat_yaw(yaw)
    twin.data.qvel[:] = 0.0
    mujoco.mj_forward(twin.model, twin.data)
    twin.advance(periods)


@pytest.mark.parametrize("name", NEW_TASKS)
def test_simulator_success_of_hand_placed_objects(make_twin_robot, name):
    twin = make_twin_robot(task=name).backend
    layout = twin.reset(seed=4)
    variant = twin.task.variant(layout.object, split="train")
    assert not twin.is_success()  # the start layout is not solved
    target, yaw = twin.target_pose()
    assert yaw == pytest.approx(layout.target_yaw, abs=1e-9)
    floor = {"sort_shapes": 0.01, "ring_peg": PEG_BASE_THICKNESS, "battery_slot": 0.0,
             "tool_container": CONTAINER_WALL}[name]  # fmt: skip
    _place_and_settle(twin, position=target + [0, 0, floor + variant.half[2] + 2e-3], yaw=yaw)
    assert twin.is_success()
    if name == "sort_shapes":  # the part in the other bin is not sorted
        (other,) = layout.fixtures.values()
        _place_and_settle(twin, position=other[0] + [0, 0, 0.01 + variant.half[2] + 2e-3], yaw=0.0)
        assert not twin.is_success()
    if name in ORIENTATION_TASKS:  # turned across the slot / container it does not go in
        _place_and_settle(twin, position=target + [0, 0, 0.1], yaw=yaw + math.pi / 2, periods=30)
        assert not twin.is_success()


@pytest.mark.parametrize("name", TASK_NAMES)
def test_expert_solves_each_task(make_twin_robot, name):
    robot = make_twin_robot(task=name)
    assert run_expert_episode(robot, seed=1, observe_camera=False)
    assert not robot.last_clamps  # the expert stays inside the safety limits


@pytest.mark.parametrize("name", NEW_TASKS)
def test_expert_solves_the_unseen_objects(make_twin_robot, name):
    robot = make_twin_robot(task=name, task_split="unseen")
    assert robot.backend.reset(seed=2).object in {v.name for v in robot.backend.task.objects(split="unseen")}
    assert run_expert_episode(robot, seed=2, observe_camera=False)


@pytest.mark.parametrize("name", ORIENTATION_TASKS)
def test_yaw_forced_to_zero_fails_the_orientation_tasks(make_twin_robot, name):
    robot = make_twin_robot(task=name)
    for seed in (0, 1):
        assert not run_expert_episode(robot, seed=seed, observe_camera=False, force_yaw_zero=True)
        assert run_expert_episode(robot, seed=seed, observe_camera=False)


def test_the_expert_seeing_the_slot_off_fails_the_battery(make_twin_robot):
    """The battery's 1.25 mm a side: the expert aimed 5 mm or 8 deg off misses the slot it otherwise fills."""
    robot = make_twin_robot(task="battery_slot")
    assert run_expert_episode(robot, seed=1, observe_camera=False, target_error=(0.0, 0.0, 0.0))
    assert not run_expert_episode(robot, seed=1, observe_camera=False, target_error=(0.005, 0.0, 0.0))
    assert not run_expert_episode(
        robot, seed=1, observe_camera=False, target_error=(0.0, 0.0, math.radians(8))
    )


def test_the_target_error_is_fixed_per_episode_and_scales():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[3] / "benchmarks" / "kinova_expert_success.py"
    spec = importlib.util.spec_from_file_location("kinova_expert_success", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    a, b = bench.target_error(3, mm=2.0, deg=4.0), bench.target_error(3, mm=2.0, deg=4.0)
    assert a == b and a != bench.target_error(4, mm=2.0, deg=4.0)
    assert bench.target_error(3, mm=0.0, deg=0.0) == (0.0, 0.0, 0.0)
    double = bench.target_error(3, mm=4.0, deg=8.0)
    assert double == pytest.approx(tuple(2 * v for v in a))
    errors = np.array([bench.target_error(s, mm=2.0, deg=0.0)[:2] for s in range(400)])
    assert errors.std() == pytest.approx(0.002, rel=0.1)


def test_yaw_does_not_matter_for_the_ring(make_twin_robot):
    robot = make_twin_robot(task="ring_peg")
    assert run_expert_episode(robot, seed=3, observe_camera=False, force_yaw_zero=True)


def _rate(make_twin_robot, name, *, split="train", force_yaw_zero=False, seeds=100):
    robot = make_twin_robot(task=name, task_split=split)
    ok = [
        run_expert_episode(robot, seed=s, observe_camera=False, force_yaw_zero=force_yaw_zero)
        for s in range(seeds)
    ]
    return sum(ok) / seeds


@pytest.mark.slow
@pytest.mark.parametrize("split", ["train", "unseen"])
@pytest.mark.parametrize("name", TASK_NAMES)
def test_expert_success_over_100_seeds(make_twin_robot, name, split):
    assert _rate(make_twin_robot, name, split=split) >= 0.95


@pytest.mark.slow
@pytest.mark.parametrize("name", ORIENTATION_TASKS)
def test_yaw_zero_success_over_100_seeds(make_twin_robot, name):
    assert _rate(make_twin_robot, name, force_yaw_zero=True) <= 0.2


@pytest.mark.slow
def test_collect_a_task_demo_with_its_description(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_curveflow.robots.kinova_gen3 import KinovaGen3CameraConfig
    from lerobot_curveflow.robots.kinova_gen3.collect import collect

    small = KinovaGen3CameraConfig(width=64, height=48)  # a small image: the test is about the task
    config = KinovaGen3Config(twin_realtime=False, calibration_dir=tmp_path / "calib", camera=small)
    root = tmp_path / "battery"
    collect(episodes=1, root=root, task="battery_slot", split="unseen", seed=3, progress=False, config=config,
            num_points=64, layout="depth")  # fmt: skip
    assert (config.task, config.task_split, config.camera_failure) == (
        KinovaGen3Config.task,
        KinovaGen3Config.task_split,
        KinovaGen3Config.camera_failure,
    )  # the caller's config is not changed
    ds = LeRobotDataset("local/kinova_gen3_battery_slot_unseen", root=root)
    assert ds.meta.total_episodes == 1
    assert ds[len(ds) - 1]["task"] == get_task("battery_slot").description
    meta = json.loads((root / "meta" / "curveflow_pointcloud.json").read_text())
    assert (meta["task"], meta["task_split"], meta["seeds"]) == ("kinova_gen3_battery_slot", "unseen", [3])


def test_collect_rejects_an_unknown_task_or_split(tmp_path):
    from lerobot_curveflow.robots.kinova_gen3.collect import collect, main

    with pytest.raises(ValueError, match="unknown kinova_gen3 twin task"):
        collect(episodes=1, root=tmp_path / "a", task="stack", progress=False)
    with pytest.raises(ValueError, match="split must be one of"):
        collect(episodes=1, root=tmp_path / "b", task="ring_peg", split="test", progress=False)
    with pytest.raises(SystemExit):
        main(["--root", str(tmp_path / "c"), "--task", "stack"])


@pytest.mark.parametrize("name", ["battery_slot", "tool_container"])
def test_an_object_still_held_in_its_target_is_no_success(make_twin_robot, name):
    """The expert pushes the block into its slot (the tool into its box) before it opens the fingers: on those
    steps the task's geometric test holds, but the twin's success waits for the release."""
    robot = make_twin_robot(task=name)
    twin = robot.backend
    held_in_target = []
    send = robot.send_action

    def spy(action):
        out = send(action)
        if twin.task.is_success(twin.scene_state()) and twin.object_held():
            held_in_target.append(twin.is_success())
        return out

    robot.send_action = spy
    assert run_expert_episode(robot, seed=0, observe_camera=False)
    assert held_in_target and not any(held_in_target)
    assert not twin.object_held() and twin.is_success()
