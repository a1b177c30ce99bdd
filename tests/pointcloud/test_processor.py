"""The registered `curveflow_depth_to_points` step: shapes, fusion, pass-through, config round trip, errors."""

import numpy as np
import pytest
import torch
from lerobot.configs.types import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor.pipeline import DataProcessorPipeline, ProcessorStepRegistry

from lerobot_curveflow.pointcloud.processor import (
    POINTS_EMPTY_KEY,
    STEP_NAME,
    DepthToPointsStep,
    depth_to_points_step_from_dataset_meta,
    write_pointcloud_meta,
)
from lerobot_curveflow.pointcloud.sampling import EmptyPointCloudError

H, W = 16, 20


def _cam(key: str, tz: float) -> dict:
    T = np.eye(4)
    T[2, 3] = tz
    return {
        "key": key,
        "height": H,
        "width": W,
        "fx": 15.0,
        "fy": 15.0,
        "cx": 9.5,
        "cy": 7.5,
        "extrinsic": T.tolist(),
        "depth_scale": 1e-3,
    }


def _step(**kw) -> DepthToPointsStep:
    return DepthToPointsStep(
        cameras=[_cam("observation.images.a_depth", 0.0), _cam("observation.images.b_depth", 5.0)],
        crop_min=[-10, -10, -10],
        crop_max=[10, 10, 10],
        num_points=kw.pop("num_points", 32),
        **kw,
    )


def _depth(*lead) -> torch.Tensor:
    return torch.rand(*lead, 1, H, W) * 1000 + 500  # 0.5 .. 1.5 m in mm


def test_registered_under_the_agreed_name():
    assert ProcessorStepRegistry.get(STEP_NAME) is DepthToPointsStep


@pytest.mark.parametrize("lead", [(3,), (3, 2)])
def test_shapes_with_and_without_window(lead):
    step = _step()
    obs = {
        "observation.images.a_depth": _depth(*lead),
        "observation.images.b_depth": _depth(*lead),
        "observation.state": torch.zeros(*lead, 8),
    }
    out = step.observation(obs)
    assert (
        out["observation.points"].shape == (*lead, 32, 3) and out["observation.points"].dtype == torch.float32
    )
    assert "observation.images.a_depth" not in out and out["observation.state"].shape == (*lead, 8)


def test_fuses_cameras_in_the_base_frame():
    step = _step(num_points=2 * H * W)
    obs = {"observation.images.a_depth": _depth(1), "observation.images.b_depth": _depth(1)}
    pts = step.observation(obs)["observation.points"][0]
    # Camera b sits 5 m up: its points have z in 5.5..6.5, camera a's in 0.5..1.5; all pixels kept.
    assert ((pts[:, 2] > 5.4).sum(), (pts[:, 2] < 1.6).sum()) == (H * W, H * W)


def test_cpu_path_equals_the_dense_path_with_fused_cameras_holes_and_crop():
    """The CPU step back-projects only valid pixels; the result equals the dense (GPU-style) computation."""
    from lerobot_curveflow.pointcloud.depth import backproject, crop_mask
    from lerobot_curveflow.pointcloud.sampling import sample_fixed

    step = DepthToPointsStep(
        **{**_step(num_points=48).get_config(), "crop_max": [10, 10, 6.0], "plane_z": 0.9}
    )
    torch.manual_seed(0)
    obs = {"observation.images.a_depth": _depth(3, 2), "observation.images.b_depth": _depth(3, 2)}
    obs["observation.images.a_depth"][0, 1, 0, :8] = 0  # holes
    got = step.observation(dict(obs))["observation.points"]
    dense = []
    for spec in step._specs:
        d = obs[spec.key].reshape(-1, H, W)
        pts, valid = backproject(depth=d, camera=spec)
        valid &= crop_mask(points=pts, box_min=step.crop_min, box_max=step.crop_max, plane_z=step.plane_z)
        dense.append((pts, valid))
    want = sample_fixed(
        points=torch.cat([p for p, _ in dense], 1), valid=torch.cat([v for _, v in dense], 1), num_points=48
    ).reshape(3, 2, 48, 3)
    assert torch.equal(got, want.to(torch.float32))
    assert (got[..., 2] > 0.9).all() and (got[..., 2] <= 6.0).all() and (got[..., 2] > 5.4).any()


def test_crop_and_plane_remove_points():
    step = _step(num_points=8)
    step_cropped = DepthToPointsStep(**{**step.get_config(), "plane_z": 5.0})
    obs = {"observation.images.a_depth": _depth(2), "observation.images.b_depth": _depth(2)}
    assert (step_cropped.observation(obs)["observation.points"][..., 2] > 5.0).all()


def test_points_pass_through_unchanged_without_depth():
    pts = torch.randn(2, 32, 3)
    out = _step().observation({"observation.points": pts, "observation.state": torch.zeros(2, 8)})
    assert out["observation.points"] is pts


def test_given_points_of_another_size_are_resampled_as_if_sampled_directly():
    """An env cloud of 512 points fed to a 32-point policy: the same points as FPS to 32 directly."""
    from lerobot_curveflow.pointcloud.sampling import fps_numpy

    gen = np.random.default_rng(0)
    clouds = gen.normal(size=(3, 2000, 3)).astype(np.float32)
    big = np.stack([c[fps_numpy(points=c, num_points=512)] for c in clouds])
    direct = np.stack([c[fps_numpy(points=c, num_points=32)] for c in clouds])
    out = _step().observation({"observation.points": torch.from_numpy(big).reshape(3, 1, 512, 3)})
    assert out["observation.points"].shape == (3, 1, 32, 3)
    np.testing.assert_array_equal(out["observation.points"].reshape(3, 32, 3).numpy(), direct)
    few = torch.randn(2, 20, 3)
    padded = _step().observation({"observation.points": few})["observation.points"]
    assert padded.shape == (2, 32, 3)
    torch.testing.assert_close(padded[:, 20:], few[:, :12])
    bad = torch.randn(1, 40, 3)
    bad[0, 3, 1] = float("nan")
    with pytest.raises(ValueError, match="observation.points.*NaN"):
        _step().observation({"observation.points": bad})


def test_missing_keys_raise_naming_them():
    with pytest.raises(KeyError, match="observation.images.b_depth"):
        _step().observation({"observation.images.a_depth": _depth(1)})
    with pytest.raises(KeyError, match="neither depth keys"):
        _step().observation({"observation.state": torch.zeros(1, 8)})


def test_no_valid_pixel_and_wrong_shape_and_nan_raise_naming_key():
    zeros = {
        "observation.images.a_depth": torch.zeros(1, 1, H, W),
        "observation.images.b_depth": torch.zeros(1, 1, H, W),
    }
    with pytest.raises(
        EmptyPointCloudError, match="observation.images.a_depth,observation.images.b_depth': no valid point"
    ):
        _step(on_empty="error").observation(zeros)
    with pytest.raises(EmptyPointCloudError, match="no valid point"):  # collection and datasets
        _step().points_from_depth(zeros)
    with pytest.raises(ValueError, match="'observation.images.a_depth': expected depth"):
        _step().observation(
            {
                "observation.images.a_depth": torch.ones(1, 1, H, W + 1),
                "observation.images.b_depth": _depth(1),
            }
        )
    nan = _depth(1)
    nan[0, 0, 2, 2] = float("nan")
    with pytest.raises(ValueError, match="'observation.images.b_depth' contains .* NaN"):
        _step(on_empty="error").observation(
            {"observation.images.a_depth": _depth(1), "observation.images.b_depth": nan}
        )
    with pytest.raises(ValueError, match="missing"):
        DepthToPointsStep(cameras=[{k: v for k, v in _cam("x", 0).items() if k != "cx"}])


def test_transform_features_reports_points():
    feats = {
        PipelineFeatureType.OBSERVATION: {
            "observation.images.a_depth": PolicyFeature(type=FeatureType.VISUAL, shape=(1, H, W)),
            "observation.images.b_depth": PolicyFeature(type=FeatureType.VISUAL, shape=(1, H, W)),
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(8,)),
        }
    }
    out = _step().transform_features(feats)[PipelineFeatureType.OBSERVATION]
    assert set(out) == {"observation.state", "observation.points"}
    assert out["observation.points"].shape == (32, 3)


def test_config_round_trip_through_pipeline_json(tmp_path):
    step = _step(plane_z=-1.0)
    DataProcessorPipeline(steps=[step], name="pre").save_pretrained(tmp_path)
    loaded = DataProcessorPipeline.from_pretrained(tmp_path, config_filename="pre.json")
    (step2,) = loaded.steps
    assert isinstance(step2, DepthToPointsStep) and step2.get_config() == step.get_config()
    obs = {"observation.images.a_depth": _depth(2), "observation.images.b_depth": _depth(2)}
    torch.testing.assert_close(
        step2.observation(obs)["observation.points"], step.observation(obs)["observation.points"]
    )


def test_dataset_meta_round_trip(tmp_path):
    assert depth_to_points_step_from_dataset_meta(tmp_path) is None
    step = _step()
    write_pointcloud_meta(root=tmp_path, step=step)
    back = depth_to_points_step_from_dataset_meta(tmp_path, num_points=64)
    assert back.num_points == 64 and back.cameras == step.cameras and back.crop_min == step.crop_min


def _obs(a: torch.Tensor, b: torch.Tensor) -> dict:
    return {"observation.images.a_depth": a, "observation.images.b_depth": b}


def test_an_empty_view_is_marked_and_filled_with_the_last_valid_cloud():
    step = _step()
    blind = torch.zeros(1, 1, H, W)
    first = step.observation(_obs(_depth(1), _depth(1)))
    assert first[POINTS_EMPTY_KEY].tolist() == [False]
    for _ in range(3):
        out = step.observation(_obs(blind, blind))
        assert out[POINTS_EMPTY_KEY].tolist() == [True]
        assert torch.equal(out["observation.points"], first["observation.points"])
    back = step.observation(_obs(_depth(1), _depth(1)))
    assert not back[POINTS_EMPTY_KEY].any()
    assert not torch.equal(back["observation.points"], first["observation.points"])
    step.reset()  # a new rollout: no cloud to repeat, zeros (still marked)
    out = step.observation(_obs(blind, blind))
    assert out[POINTS_EMPTY_KEY].all() and not out["observation.points"].any()


def test_in_a_batch_only_the_empty_clouds_change_and_the_others_are_sampled_as_alone():
    step = _step()
    a, b = _depth(3), _depth(3)
    a[1], b[1] = 0.0, 0.0
    out = step.observation(_obs(a, b))
    assert out[POINTS_EMPTY_KEY].tolist() == [False, True, False]
    for i in (0, 2):
        alone = step.points_from_depth(_obs(a[i : i + 1], b[i : i + 1]))[0]
        assert torch.equal(out["observation.points"][i], alone)
    assert not out["observation.points"][1].any()  # no earlier cloud for that row


def test_nan_depth_pixels_are_holes_on_live_frames():
    a, b = _depth(1), _depth(1)
    b[0, 0, 3:9, 4:12] = float("nan")
    b[0, 0, 0, 0] = float("inf")
    holes = b.clone()
    holes[~torch.isfinite(holes)] = 0.0
    out = _step().observation(_obs(a, b))
    assert torch.equal(out["observation.points"], _step().points_from_depth(_obs(a, holes)))
    assert not out[POINTS_EMPTY_KEY].any() and torch.isfinite(out["observation.points"]).all()


def test_on_empty_is_checked():
    with pytest.raises(ValueError, match="on_empty must be one of"):
        _step(on_empty="hold")


def test_dataset_samples_keep_the_strict_rule_and_the_dataset_meta_leaves_on_empty_out(tmp_path):
    """A transition with an action is a training sample: an empty cloud or NaN depth raises, naming the key."""
    from lerobot.lerobot_types import TransitionKey

    step = _step()
    blind = torch.zeros(2, 2, 1, H, W)
    sample = {TransitionKey.OBSERVATION: _obs(blind, blind), TransitionKey.ACTION: torch.zeros(2, 8, 4)}
    with pytest.raises(EmptyPointCloudError, match="observation.images.a_depth,observation.images.b_depth'"):
        step(sample)
    nan = _depth(2, 2)
    nan[0, 1, 0, 3, 3] = float("nan")
    sample[TransitionKey.OBSERVATION] = _obs(_depth(2, 2), nan)
    with pytest.raises(ValueError, match="'observation.images.b_depth' contains .* NaN"):
        step(sample)
    live = step({TransitionKey.OBSERVATION: _obs(blind[:, 0], blind[:, 0])})[TransitionKey.OBSERVATION]
    assert live[POINTS_EMPTY_KEY].all()  # the same step on live frames marks instead
    write_pointcloud_meta(root=tmp_path, step=step)
    assert "on_empty" not in (tmp_path / "meta" / "curveflow_pointcloud.json").read_text()
