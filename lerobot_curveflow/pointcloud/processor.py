"""The LeRobot processor step `curveflow_depth_to_points`: depth images -> `observation.points`.

One code path for simulation, datasets and deployment: depth images of one or more cameras (intrinsics,
camera-to-base extrinsics and units in the step's config, saved in `policy_preprocessor.json`) are
back-projected into the robot base frame, fused, cropped to a workspace box, the support plane removed,
optionally the robot's own links removed (``self_filter.py``, placed by the frame's joint angles), and
reduced to N points by farthest point sampling (cyclic padding when fewer survive, see sampling.py).

Datasets written by `lerobot_curveflow.data.collect` carry the step's config in
`<root>/meta/curveflow_pointcloud.json`; `depth_to_points_step_from_dataset_meta(meta)` rebuilds the
step from a `LeRobotDatasetMetadata`, so camera parameters travel with the dataset.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from lerobot.configs.types import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.lerobot_types import TransitionKey
from lerobot.processor.pipeline import ObservationProcessorStep, ProcessorStepRegistry

from lerobot_curveflow.constants import OBS_POINTS
from lerobot_curveflow.validation import check_finite

from .depth import CameraSpec, backproject, backproject_valid, crop_mask, depth_unit_check
from .sampling import sample_fixed, sample_fixed_ragged
from .self_filter import SelfFilter

logger = logging.getLogger(__name__)


class EmptyViewError(RuntimeError):
    """Live frames were unusable (no point in the crop box, or a non-finite state) for ``max_empty_frames``
    in a row, or the policy cannot hold this robot (raised by the policy)."""


# (*lead,) bool: which clouds of the batch had no point after the depth range and crop.
POINTS_EMPTY_KEY = "observation.points_empty"
ON_EMPTY = ("mark", "error")
DATASET_POINTCLOUD_META = "meta/curveflow_pointcloud.json"
STEP_NAME = "curveflow_depth_to_points"


@ProcessorStepRegistry.register(name=STEP_NAME)
@dataclass
class DepthToPointsStep(ObservationProcessorStep):
    """Depth (B, [m,] 1, H, W) per camera -> points (B, [m,] N, 3) float32 in the base frame.

    cameras: list of `CameraSpec` dicts (key, height, width, fx, fy, cx, cy, extrinsic, depth_scale,
        min_depth, max_depth). crop_min / crop_max: the workspace box corners in the base frame (closed box).
    plane_z: support-plane height; points with z <= plane_z are removed (None: keep).
    self_filter: ``{"robot": <a key of self_filter.ROBOTS>, "margin": m}`` removes the points within ``margin``
        of the robot's link capsules, placed by each frame's joint angles from its state (the robot's
        ``state_key``, which must then be in the observation beside the depth); None: keep them.
    If no camera key is in the observation but `points_key` is, the observation passes through unchanged.
    drop_depth: remove the depth keys from the observation after conversion.
    Depth that cannot be in a camera's unit (``depth.depth_unit_mismatch``: millimetres read as metres or the
    reverse) raises :class:`~lerobot_curveflow.pointcloud.depth.DepthUnitError`, naming the key, the unit
    found and the flag; on live frames, once a frame has passed, such a frame counts as holes instead.
    on_empty: what a live frame's cloud with no point after the depth range and crop does (a covered
        camera, everything outside the box). "mark": it becomes its row's last valid cloud (zeros if none
        yet), ``observation.points_empty`` (*lead,) bool marks it, and NaN/inf depth pixels count as holes;
        the policy then holds (and stops after ``max_empty_frames`` in a row). "error": raise
        :class:`EmptyPointCloudError`. Dataset samples (a transition with an action: training) and
        ``points_from_depth`` (collection) always raise, naming the camera keys.
    """

    cameras: list[dict[str, Any]] = field(default_factory=list)
    crop_min: list[float] | None = None
    crop_max: list[float] | None = None
    plane_z: float | None = None
    num_points: int = 512
    points_key: str = OBS_POINTS
    drop_depth: bool = True
    on_empty: str = "mark"
    self_filter: dict[str, Any] | None = None

    def __post_init__(self):
        if not self.cameras:
            raise ValueError(f"{STEP_NAME}: at least one camera spec is required")
        specs = [c if isinstance(c, CameraSpec) else CameraSpec.from_dict(dict(c)) for c in self.cameras]
        self._specs = specs
        self.cameras = [s.to_dict() for s in specs]
        if self.num_points <= 0:
            raise ValueError(f"{STEP_NAME}: num_points must be positive, got {self.num_points}")
        if self.on_empty not in ON_EMPTY:
            raise ValueError(f"{STEP_NAME}: on_empty must be one of {ON_EMPTY}, got {self.on_empty!r}")
        self._warned_padding = False
        self._warned_joints = False
        self._self_filter = SelfFilter.from_config(self.self_filter)
        self.self_filter = None if self._self_filter is None else self._self_filter.to_config()
        self._units_confirmed: set[str] = set()  # cameras with a live frame past the unit check
        self.reset()
        for name in ("crop_min", "crop_max"):
            box = getattr(self, name)
            if box is not None:
                if len(box) != 3:
                    raise ValueError(f"{STEP_NAME}: {name} must have 3 entries, got {box}")
                setattr(self, name, [float(x) for x in box])

    @property
    def camera_keys(self) -> list[str]:
        return [s.key for s in self._specs]

    @property
    def state_key(self) -> str | None:
        """The state the self filter reads the joint angles from (None: no self filter)."""
        return None if self._self_filter is None else self._self_filter.state_key

    def points_from_depth(
        self, depths: dict[str, torch.Tensor], *, state: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Fuse cameras' depth (*lead, 1, H, W) or (*lead, H, W) into points (*lead, N, 3) float32.

        ``state`` (*lead, S): the frames' states, needed (and only read) with a self filter; its lead dims
        must be the depth's, and a frame with non-finite joint angles raises.

        On the CPU only the valid pixels are back-projected and cropped (ragged, with each point's cloud
        index); on a GPU the dense images go to the vectorised FPS. Both crop the same points; the FPS start
        differs (see `sampling.fps_numpy`), so the two paths sample different, equally valid subsets.
        Raises :class:`EmptyPointCloudError` (naming the camera keys) when a cloud has no point and
        ValueError on NaN/inf depth: what collection and training want.
        """
        points, _ = self._fuse_and_sample(depths, state=state, allow_empty=False, nonfinite="error")
        return points

    def points_and_empty(
        self, depths: dict[str, torch.Tensor], *, state: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Like `points_from_depth`, for live frames: (points (*lead, N, 3), empty (*lead,) bool).

        A cloud with no point after the depth range and crop is all zeros with ``empty`` True instead of an
        error; NaN/inf depth pixels count as holes, and so does every pixel of a frame whose joint angles
        (with a self filter) are not finite. A missing or misshapen ``state`` still raises.
        """
        return self._fuse_and_sample(depths, state=state, allow_empty=True, nonfinite="invalid")

    def _fuse_and_sample(
        self,
        depths: dict[str, torch.Tensor],
        *,
        state: torch.Tensor | None,
        allow_empty: bool,
        nonfinite: str,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        lead: tuple[int, ...] | None = None
        device: torch.device | None = None
        passed: list[str] = []  # cameras whose live frame passed the unit check
        all_pts, all_index = (
            [],
            [],
        )  # CPU: (M, 3) points and (M,) cloud indices; GPU: (B, P, 3) and (B, P) masks
        for spec in self._specs:
            if spec.key not in depths:
                raise KeyError(f"{STEP_NAME}: depth key '{spec.key}' missing from the observation")
            d = torch.as_tensor(depths[spec.key])
            if d.ndim >= 3 and d.shape[-3] == 1:
                d = d.squeeze(-3)
            if d.ndim < 2 or tuple(d.shape[-2:]) != (spec.height, spec.width):
                raise ValueError(
                    f"'{spec.key}': expected depth of shape (B, [m,] 1, {spec.height}, {spec.width}), "
                    f"got {tuple(torch.as_tensor(depths[spec.key]).shape)}: the camera must stream at the size "
                    "its spec (the dataset's camera) has (the Kinova twin: --env.camera_width / --env.camera_height)"
                )
            this_lead = tuple(d.shape[:-2])
            if lead is None:
                lead, device = this_lead, d.device
            elif this_lead != lead:
                raise ValueError(
                    f"'{spec.key}': batch/window dims {this_lead} differ from other cameras' {lead}"
                )
            elif d.device != device:
                raise ValueError(f"'{spec.key}': depth is on {d.device}, other cameras' on {device}")
            d = d.reshape(-1, spec.height, spec.width)
            # Live frames of a camera after one of its frames passed the unit check (holes only do not count):
            # a frame that fails it is a bad frame (holes). Before that, and in training, it raises.
            units = "holes" if allow_empty and spec.key in self._units_confirmed else "error"
            if allow_empty:
                wrong, judged = depth_unit_check(torch.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0), spec)
                if bool((judged & ~wrong).any()):
                    passed.append(spec.key)
            if device.type == "cpu":  # only the valid pixels, cropped as they are computed
                pts, index = backproject_valid(
                    depth=d,
                    camera=spec,
                    nonfinite=nonfinite,
                    units=units,
                    box_min=self.crop_min,
                    box_max=self.crop_max,
                    plane_z=self.plane_z,
                )
            else:
                pts, index = backproject(depth=d, camera=spec, nonfinite=nonfinite, units=units)
                keep = crop_mask(
                    points=pts, box_min=self.crop_min, box_max=self.crop_max, plane_z=self.plane_z
                )
                index = index & keep
            all_pts.append(pts)
            all_index.append(index)
        self._units_confirmed.update(passed)
        key = ",".join(self.camera_keys)
        num_clouds = math.prod(lead)
        joints = placed = None  # the self filter's joint angles (K, J) and which frames have finite ones (K,)
        if self._self_filter is not None:
            joints, placed = self._place_robot(state, lead=lead, allow_empty=allow_empty)
        if device.type == "cpu":
            pts, cloud = torch.cat(all_pts), torch.cat(all_index)
            if len(all_pts) > 1:  # one cloud's points together, each camera's in its own order (stable)
                order = torch.sort(cloud, stable=True).indices
                pts, cloud = pts[order], cloud[order]
            if joints is not None:
                off_robot = self._self_filter.keep(points=pts, cloud=cloud, joints=joints)
                off_robot &= placed.to(cloud.device)[cloud]  # a frame without joints: no point (empty)
                pts, cloud = pts[off_robot], cloud[off_robot]
            empty = torch.bincount(cloud, minlength=num_clouds) == 0
        else:
            pts, valid = torch.cat(all_pts, dim=1), torch.cat(all_index, dim=1)
            if joints is not None:
                valid = valid & self._self_filter.keep_dense(points=pts, joints=joints)
                valid &= placed.to(valid.device)[:, None]
            empty = ~valid.any(dim=1)
        # Without allow_empty every cloud goes to the sampler, which raises (naming the keys) on an empty one.
        rows = ~empty if allow_empty else torch.ones_like(empty)
        out = torch.zeros(num_clouds, self.num_points, 3, dtype=pts.dtype, device=pts.device)
        if bool(rows.any()):
            if device.type == "cpu":
                if not bool(rows.all()):  # renumber the non-empty clouds 0, 1, ...
                    cloud = (torch.cumsum(rows, 0) - 1)[cloud]
                out[rows] = sample_fixed_ragged(
                    points=pts, cloud=cloud, num_clouds=int(rows.sum()), num_points=self.num_points, key=key
                )
            else:
                out[rows] = sample_fixed(
                    points=pts[rows], valid=valid[rows], num_points=self.num_points, key=key
                )
        return (
            out.to(torch.float32).reshape(*lead, self.num_points, 3),
            empty.to(device).reshape(lead),
        )

    def _place_robot(
        self, state: torch.Tensor | None, *, lead: tuple[int, ...], allow_empty: bool
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The self filter's joint angles (K, J) and which of the K frames have finite ones.

        Training and collection raise on a frame without finite joints; a live frame's cloud is then empty
        (marked), warned once per step object. (In the policy's preprocessor the normalizer after this step
        also marks the frame's non-finite state and gives it the last finite one, and the policy holds.)
        """
        if state is None:
            raise KeyError(
                f"{STEP_NAME}: the self filter ({self._self_filter.robot}) needs '{self.state_key}' (the joint "
                "angles) beside the depth"
            )
        joints, placed = self._self_filter.joints(state, lead=lead)
        if not bool(placed.all()):
            bad = int((~placed).sum())
            if not allow_empty:
                raise ValueError(
                    f"{STEP_NAME}: {bad} of {len(placed)} frame(s) have non-finite joint angles in "
                    f"'{self.state_key}': the self filter cannot place the arm"
                )
            if not self._warned_joints:
                self._warned_joints = True
                logger.warning(
                    "curveflow: a live frame's joint angles in '%s' are not finite: its cloud counts as "
                    "empty; further such frames are not logged",
                    self.state_key,
                )
            joints = torch.where(placed[:, None], joints, torch.zeros_like(joints))
        return joints, placed

    def reset(self) -> None:
        """Forget the last valid clouds (a new episode or rollout)."""
        self._last_points = None

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        present = [k for k in self.camera_keys if k in observation]
        if not present:
            if self.points_key in observation:
                return self._resample_points(observation)
            raise KeyError(
                f"{STEP_NAME}: observation has neither depth keys {self.camera_keys} nor '{self.points_key}' "
                f"(keys: {sorted(observation)})"
            )
        missing = [k for k in self.camera_keys if k not in observation]
        if missing:
            raise KeyError(f"{STEP_NAME}: depth key(s) {missing} missing from the observation")
        observation = dict(observation)
        depths = {k: observation[k] for k in present}
        device = torch.as_tensor(observation[present[0]]).device
        state = None
        if self.state_key is not None:
            if self.state_key not in observation:
                raise KeyError(
                    f"{STEP_NAME}: the self filter ({self._self_filter.robot}) needs '{self.state_key}' (the "
                    f"joint angles) beside the depth (keys: {sorted(observation)})"
                )
            state = torch.as_tensor(observation[self.state_key])
        if self.on_empty == "error" or self._is_dataset_sample():
            points = self.points_from_depth(depths, state=state)
            empty = torch.zeros(points.shape[:-2], dtype=torch.bool)
        else:
            points, empty = self.points_and_empty(depths, state=state)
            points = self._fill_empty(points, empty)
        observation[self.points_key] = points.to(device)
        observation[POINTS_EMPTY_KEY] = empty.to(device)
        if self.drop_depth:
            for k in present:
                observation.pop(k)
        return observation

    def _is_dataset_sample(self) -> bool:
        """Whether the transition being processed carries an action: a dataset sample (training), not a
        live frame. Dataset samples keep the strict rule (an empty cloud or NaN depth raises, naming the key)."""
        transition = self._current_transition
        return transition is not None and transition.get(TransitionKey.ACTION) is not None

    def _fill_empty(self, points: torch.Tensor, empty: torch.Tensor) -> torch.Tensor:
        """Each empty cloud (*lead, N, 3) becomes the last valid cloud of its row (zeros if none yet).

        The filled cloud keeps the batch's shape and the policy's observation window real; the policy
        itself acts on the mark, not on the filled cloud (it holds).
        """
        if self._last_points is None or self._last_points.shape != points.shape:
            self._last_points = torch.zeros_like(points)
        last = self._last_points.to(points.device)
        points = torch.where(empty[..., None, None].to(points.device), last, points)
        self._last_points = points.detach().clone()
        return points

    def _resample_points(self, observation: dict[str, Any]) -> dict[str, Any]:
        """A cloud given directly (e.g. by the env) with another N is brought to ``num_points``.

        More points: farthest point sampling, which keeps a prefix of the same greedy order, so a cloud the
        env already sampled to a larger N gives the same points as sampling to ``num_points`` directly.
        Fewer: cyclic padding (see ``sampling.py``). Same N: untouched.
        """
        pts = torch.as_tensor(observation[self.points_key])
        if pts.ndim < 2 or pts.shape[-1] != 3:
            raise ValueError(f"'{self.points_key}': expected (..., N, 3) points, got {tuple(pts.shape)}")
        if pts.shape[-2] == self.num_points:
            return observation
        lead, n = tuple(pts.shape[:-2]), pts.shape[-2]
        if n < self.num_points and not self._warned_padding:
            self._warned_padding = True
            logger.warning(
                "curveflow: '%s' clouds have %d points, fewer than num_points=%d: they are padded by repeating "
                "points. With the fast reader, its cached clouds have the dataset's N: store the policy's "
                "with `curveflow-camera --num-points %d` (or collect at that N).",
                self.points_key,
                n,
                self.num_points,
                self.num_points,
            )
        flat = pts.reshape(-1, n, 3)
        check_finite(pts, self.points_key)
        valid = torch.ones(flat.shape[:2], dtype=torch.bool)
        out = sample_fixed(points=flat.cpu(), valid=valid, num_points=self.num_points, key=self.points_key)
        observation = dict(observation)
        observation[self.points_key] = out.to(pts.dtype).reshape(*lead, self.num_points, 3).to(pts.device)
        return observation

    def get_config(self) -> dict[str, Any]:
        return {
            "cameras": [dict(c) for c in self.cameras],
            "crop_min": self.crop_min,
            "crop_max": self.crop_max,
            "plane_z": self.plane_z,
            "num_points": self.num_points,
            "points_key": self.points_key,
            "drop_depth": self.drop_depth,
            "on_empty": self.on_empty,
            **({} if self.self_filter is None else {"self_filter": dict(self.self_filter)}),
        }

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        obs = dict(features.get(PipelineFeatureType.OBSERVATION, {}))
        if self.drop_depth:
            for k in self.camera_keys:
                obs.pop(k, None)
        obs[self.points_key] = PolicyFeature(type=FeatureType.STATE, shape=(self.num_points, 3))
        return {**features, PipelineFeatureType.OBSERVATION: obs}


def write_pointcloud_meta(*, root: str | Path, step: DepthToPointsStep) -> Path:
    """Write the step's config to `<root>/meta/curveflow_pointcloud.json` (read back by the function below).

    What a live frame without a view does (``on_empty``) is the policy's choice, not the dataset's: it is
    left out, so that datasets stay readable by versions without it.
    """
    path = Path(root) / DATASET_POINTCLOUD_META
    path.parent.mkdir(parents=True, exist_ok=True)
    config = {k: v for k, v in step.get_config().items() if k != "on_empty"}
    path.write_text(json.dumps({"step": STEP_NAME, "config": config}, indent=2))
    return path


def depth_to_points_step_from_dataset_meta(
    meta: Any, *, num_points: int | None = None
) -> DepthToPointsStep | None:
    """Rebuild the dataset's `DepthToPointsStep` from a `LeRobotDatasetMetadata` (or a dataset root path).

    From `meta/curveflow_pointcloud.json` (this package's collectors) or, without it, from the camera
    parameters in `meta/info.json` (`curveflow-camera`, or LeRobot's per-frame intrinsics feature; see
    `calibration.py`). Returns None when the dataset has neither (e.g. it stores points directly).
    `num_points` overrides the stored N (the policy's choice wins; without one in info.json: 512).
    """
    root = Path(meta) if isinstance(meta, (str, Path)) else Path(getattr(meta, "root", ""))
    path = root / DATASET_POINTCLOUD_META
    if not path.is_file():
        if not (root / "meta" / "info.json").is_file():
            return None
        from .calibration import points_step_config_from_info

        config = points_step_config_from_info(root, num_points=num_points)
        return None if config is None else DepthToPointsStep(**config)
    payload = json.loads(path.read_text())
    if payload.get("step") != STEP_NAME or "config" not in payload:
        raise ValueError(f"{path}: not a {STEP_NAME} config")
    config = dict(payload["config"])
    if num_points is not None:
        config["num_points"] = int(num_points)
    return DepthToPointsStep(**config)
