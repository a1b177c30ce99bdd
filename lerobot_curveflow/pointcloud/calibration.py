"""Camera parameters of a LeRobot dataset recorded with LeRobot's own tools, kept where its tools keep them.

``lerobot-record`` stores depth (``observation.images.<cam>_depth``) but no intrinsics and no camera pose.
The policy's ``curveflow_depth_to_points`` step needs both, so they are written into the depth feature's
``info`` in ``meta/info.json`` under ``"curveflow.camera"`` (by ``curveflow-camera``, or by the collectors of
this package). LeRobot copies a feature's ``info`` through ``delete_episodes`` and ``merge_datasets``
(measured on 0.6.1, ``tests/pointcloud/test_calibration.py``), and a Hub upload or download carries
``meta/`` whole.

A calibration (a dict, or a JSON file of one) holds:

- intrinsics: ``fx``, ``fy``, ``cx``, ``cy`` (pixels, OpenCV convention) or ``K`` (3x3);
- optionally the camera-to-base extrinsic: ``extrinsic`` (4x4, row-major) or ``xyz`` (metres) with
  ``quaternion_xyzw`` (scalar last, as ROS and SciPy). Without one the points stay in the camera's optical
  frame (x right, y down, z forward): the policy's ``so2`` frame then turns about the optical axis instead of
  gravity, and a table plane (``plane_z``) is a height along the optical axis;
- optionally the workspace: ``crop_min`` / ``crop_max`` (the box corners, metres, in the points' frame) and
  ``plane_z`` (points at or below it are removed);
- ``depth_unit``: the unit of the depth the policy is given, ``"mm"`` (LeRobot's reader default,
  ``--dataset.depth_output_unit=mm``, and a RealSense's uint16 live frames) or ``"m"``;
- ``stride``: back-project every stride-th pixel of every stride-th row (1: all; see ``CameraSpec``);
- optionally ``min_depth`` / ``max_depth`` (metres): the camera's valid range, within the video's clamps;
- optionally ``self_filter``: ``{"robot": "kinova_gen3", "margin": 0.01}`` drops the robot's own points,
  placed by each frame's joint angles (``self_filter.py``; ``curveflow-camera --self-filter kinova_gen3``);
- optionally ``num_points``: the points per cloud of the dataset's clouds (the fast reader caches them at
  this size; default 512, the policy's default: a policy with more points would see padded clouds).

This package's collectors write the same entries (and the state and action layouts, under
``"curveflow.layout"`` in those features' ``info``) besides their ``meta/curveflow_pointcloud.json``, so
that their datasets keep their camera and layouts through LeRobot's tools, which drop that file.

A robot that knows its camera writes a *robot file*, ``{"cameras": {depth key: calibration}, "layouts":
{"observation.state": [...], "action": [...]}}`` (the Kinova Gen3 of this package writes one next to its
LeRobot calibration on every ``connect()``, so also during ``lerobot-record``); ``curveflow-camera
--calibration <that file>`` stores both, so such a recording trains with no flag.

A dataset without such an entry but with LeRobot's per-frame intrinsics feature ``observation.intrinsics.<cam>``
(float32 (3, 3), the convention of LeRobot's DP3 work) gets its intrinsics from the first frame, and its
points in the camera frame.

Holes: LeRobot's default depth video (12-bit log quantisation over 0.01-10 m) decodes a 0 mm hole as the
quantiser's minimum (10 mm) and a far pixel as its maximum; both clamps are holes here, so a dataset's
cloud is the cloud the live camera gives (``clamp_depth_range``).
"""

from __future__ import annotations

import json
import logging
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

INFO_KEY = "curveflow.camera"
INTRINSICS_PREFIX = "observation.intrinsics."
DEPTH_UNITS = {"mm": 1e-3, "m": 1.0}
_INTRINSIC_NAMES = ("fx", "fy", "cx", "cy")
_WORKSPACE_NAMES = ("crop_min", "crop_max", "plane_z", "self_filter")
_KNOWN = {
    *_INTRINSIC_NAMES,
    "K",
    "extrinsic",
    "xyz",
    "quaternion_xyzw",
    *_WORKSPACE_NAMES,
    "depth_unit",
    "stride",
    "min_depth",
    "max_depth",
    "num_points",
}
LAYOUT_INFO_KEY = "curveflow.layout"  # in the info of observation.state / action (this package's collectors)
DEFAULT_NUM_POINTS = 512  # the policy's default N, for datasets that store none
_QMAX = 4095  # 12-bit depth codes (LeRobot's gray12le depth video)


def quaternion_xyzw_to_matrix(q) -> np.ndarray:
    """Rotation matrix (3, 3) of a unit quaternion (x, y, z, w); a quaternion off unit norm by > 1e-3 raises."""
    x, y, z, w = (float(v) for v in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(n) or abs(n - 1.0) > 1e-3:
        raise ValueError(
            f"quaternion_xyzw must be a unit quaternion (x, y, z, w), got {list(q)} (norm {n:.4g})"
        )
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def normalize_calibration(calib: dict[str, Any], *, key: str = "?") -> dict[str, Any]:
    """A calibration dict (module docstring) in its stored form: fx, fy, cx, cy, extrinsic (4x4 or None),
    crop_min, crop_max, plane_z, depth_unit, stride. Raises ValueError naming the camera key and the entry."""
    unknown = sorted(set(calib) - _KNOWN)
    if unknown:
        raise ValueError(f"camera '{key}': unknown calibration entries {unknown} (known: {sorted(_KNOWN)})")
    out: dict[str, Any] = {}
    if calib.get("K") is not None:
        K = np.asarray(calib["K"], dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"camera '{key}': K must be 3x3, got shape {K.shape}")
        given = [n for n in _INTRINSIC_NAMES if calib.get(n) is not None]
        if given:
            raise ValueError(
                f"camera '{key}': give K or {list(_INTRINSIC_NAMES)}, not both (also got {given})"
            )
        out.update(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2])
    else:
        missing = [n for n in _INTRINSIC_NAMES if calib.get(n) is None]
        if missing:
            raise ValueError(f"camera '{key}': intrinsics {missing} missing (give fx, fy, cx, cy or K)")
        out.update({n: calib[n] for n in _INTRINSIC_NAMES})
    for n in _INTRINSIC_NAMES:
        v = float(out[n])
        if not math.isfinite(v) or (n in ("fx", "fy") and v <= 0):
            raise ValueError(
                f"camera '{key}': {n} must be finite{' and positive' if n in ('fx', 'fy') else ''}, got {v}"
            )
        out[n] = v
    ext = calib.get("extrinsic")
    if ext is not None and (calib.get("xyz") is not None or calib.get("quaternion_xyzw") is not None):
        raise ValueError(f"camera '{key}': give extrinsic or xyz + quaternion_xyzw, not both")
    if ext is None and (calib.get("xyz") is not None or calib.get("quaternion_xyzw") is not None):
        if calib.get("xyz") is None or calib.get("quaternion_xyzw") is None:
            raise ValueError(f"camera '{key}': xyz and quaternion_xyzw go together")
        xyz = np.asarray(calib["xyz"], dtype=np.float64)
        if xyz.shape != (3,) or not np.isfinite(xyz).all():
            raise ValueError(f"camera '{key}': xyz must be 3 finite numbers (metres), got {calib['xyz']}")
        T = np.eye(4)
        T[:3, :3] = quaternion_xyzw_to_matrix(calib["quaternion_xyzw"])
        T[:3, 3] = xyz
        ext = T
    if ext is not None:
        ext = np.asarray(ext, dtype=np.float64)
        if ext.shape == (16,):
            ext = ext.reshape(4, 4)
        if ext.shape != (4, 4) or not np.isfinite(ext).all():
            raise ValueError(f"camera '{key}': extrinsic must be a finite 4x4 matrix, got shape {ext.shape}")
        if not np.allclose(ext[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
            raise ValueError(
                f"camera '{key}': the extrinsic's last row must be [0, 0, 0, 1], got {ext[3].tolist()}"
            )
        rot = ext[:3, :3]
        if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-2) or np.linalg.det(rot) <= 0:
            raise ValueError(
                f"camera '{key}': the extrinsic's rotation block {np.round(rot, 4).tolist()} is not a rotation "
                "(orthonormal, determinant +1)"
            )
        if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-9):  # a rotation rounded to a few decimals
            u, _, vt = np.linalg.svd(rot)
            ext = ext.copy()
            ext[:3, :3] = u @ vt
        if np.abs(ext[:3, 3]).max() > 20.0:
            raise ValueError(
                f"camera '{key}': extrinsic translation {ext[:3, 3].tolist()} is over 20 m: it must be in metres"
            )
        ext = ext.tolist()
    out["extrinsic"] = ext
    for n in ("crop_min", "crop_max"):
        box = calib.get(n)
        if box is not None:
            box = [float(v) for v in box]
            if len(box) != 3 or not all(math.isfinite(v) for v in box):
                raise ValueError(f"camera '{key}': {n} must be 3 finite numbers (metres), got {calib[n]}")
        out[n] = box
    if out["crop_min"] is not None and out["crop_max"] is not None:
        if any(lo >= hi for lo, hi in zip(out["crop_min"], out["crop_max"])):
            raise ValueError(
                f"camera '{key}': crop_min {out['crop_min']} must be below crop_max {out['crop_max']}"
            )
    out["plane_z"] = None if calib.get("plane_z") is None else float(calib["plane_z"])
    unit = calib.get("depth_unit", "mm")
    if unit not in DEPTH_UNITS:
        raise ValueError(f"camera '{key}': depth_unit must be one of {sorted(DEPTH_UNITS)}, got {unit!r}")
    out["depth_unit"] = unit
    stride = calib.get("stride", 1)
    if isinstance(stride, bool) or int(stride) != stride or int(stride) < 1:
        raise ValueError(f"camera '{key}': stride must be an integer >= 1, got {stride!r}")
    out["stride"] = int(stride)
    n_pts = calib.get("num_points")
    if n_pts is not None and (isinstance(n_pts, bool) or int(n_pts) != n_pts or int(n_pts) < 1):
        raise ValueError(f"camera '{key}': num_points must be an integer >= 1, got {n_pts!r}")
    out["num_points"] = None if n_pts is None else int(n_pts)
    if calib.get("self_filter") is not None:  # stored only where given: older calibrations stay as they were
        from .self_filter import SelfFilter

        try:
            out["self_filter"] = SelfFilter.from_config(calib["self_filter"]).to_config()
        except ValueError as e:
            raise ValueError(f"camera '{key}': {e}") from None
    for n in ("min_depth", "max_depth"):
        v = calib.get(n)
        if v is not None and not (math.isfinite(float(v)) and float(v) >= 0):
            raise ValueError(f"camera '{key}': {n} must be a finite number of metres >= 0, got {v}")
        out[n] = None if v is None else float(v)
    return out


def load_calibration(path: str | Path) -> dict[str, Any]:
    """A calibration file: JSON of one calibration, or of {camera key: calibration}."""
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not a JSON calibration file ({e})") from None


def _info_path(root: str | Path) -> Path:
    path = Path(root) / "meta" / "info.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: is {root} a LeRobot dataset root?")
    return path


# This package's robots that write their camera on connect (robots/kinova_gen3: ``KinovaGen3.camera_file``),
# into LeRobot's calibration folder of the robot, as ``<robot id>`` + this suffix.
CAMERA_FILE_ROBOTS = ("kinova_gen3",)
CAMERA_FILE_SUFFIX = ".curveflow_camera.json"


def robot_camera_hint(root: str | Path) -> str:
    """For a dataset recorded on one of this package's robots (``robot_type`` in ``meta/info.json``), the
    ``curveflow-camera --calibration`` command with the camera file(s) the robot wrote in LeRobot's default
    calibration folder; "" for any other dataset, or one whose info cannot be read (it only adds to an
    error message, so it never raises)."""
    try:
        robot_type = json.loads(_info_path(root).read_text()).get("robot_type")
    except Exception:  # noqa: BLE001  (a hint for an error being raised: never a new error)
        return ""
    if robot_type not in CAMERA_FILE_ROBOTS:
        return ""
    from lerobot.utils import constants

    folder = constants.HF_LEROBOT_CALIBRATION / constants.ROBOTS / robot_type
    files = sorted(folder.glob(f"*{CAMERA_FILE_SUFFIX}"))
    found = (
        ", ".join(map(str, files))
        if files
        else f"none in {folder} here: it is on the machine that recorded, or under its --robot.calibration_dir"
    )
    example = files[0] if len(files) == 1 else f"{folder}/<robot id>{CAMERA_FILE_SUFFIX}"
    return (
        f". It was recorded on the {robot_type}, which writes its camera file when it connects ({found}): "
        f"`curveflow-camera --root {root} --calibration {example}`, then train again"
    )


def depth_keys(info: dict[str, Any]) -> list[str]:
    """The dataset's depth features (``info.is_depth_map``, as LeRobot flags one-channel cameras)."""
    return [
        k
        for k, f in info["features"].items()
        if (f.get("info") or {}).get("is_depth_map") or (f.get("info") or {}).get("video.is_depth_map")
    ]


def write_dataset_camera(*, root: str | Path, key: str, calibration: dict[str, Any]) -> dict[str, Any]:
    """Store a calibration in ``meta/info.json`` (``features[key].info["curveflow.camera"]``); returns it as stored.

    ``key`` must be a depth feature of the dataset. The file is replaced atomically.
    """
    path = _info_path(root)
    info = json.loads(path.read_text())
    keys = depth_keys(info)
    if key not in info["features"]:
        raise KeyError(f"{root}: no feature '{key}' (depth features: {keys})")
    if key not in keys:
        raise ValueError(
            f"{root}: '{key}' is not a depth feature (info.is_depth_map); depth features: {keys}"
        )
    stored = normalize_calibration(calibration, key=key)
    from .depth import CameraSpec

    CameraSpec(**camera_spec_from_calibration(key=key, calibration=stored, feature=info["features"][key]))
    feature = info["features"][key]
    feature["info"] = {**(feature.get("info") or {}), INFO_KEY: stored}
    _write_info(path, info)
    return stored


def write_dataset_layouts(*, root: str | Path, layouts: dict[str, list[str]]) -> None:
    """Store state / action layouts (``{"observation.state": [...], "action": [...]}``) in those features'
    ``info["curveflow.layout"]``; each must describe the feature's size (an error names the mismatch)."""
    from lerobot_curveflow.geometry.layout import parse_layout

    path = _info_path(root)
    info = json.loads(path.read_text())
    for key, layout in layouts.items():
        if key not in ("observation.state", "action"):
            raise ValueError(f"layouts: '{key}' is neither observation.state nor action")
        if key not in info["features"]:
            raise KeyError(f"{root}: no feature '{key}' for its layout {layout}")
        size = int(np.prod(info["features"][key]["shape"]))
        parse_layout([str(e) for e in layout], size=size, name=f"{key} layout")
        feature = info["features"][key]
        feature["info"] = {**(feature.get("info") or {}), LAYOUT_INFO_KEY: [str(e) for e in layout]}
    _write_info(path, info)


def write_collector_info(
    *, root: str | Path, step: Any, state_layout: list[str], action_layout: list[str]
) -> None:
    """What a collector of this package stores in ``meta/info.json`` besides its own file: each depth camera
    of ``step`` (a ``DepthToPointsStep``) as a calibration, and the layouts (module docstring)."""
    path = _info_path(root)
    info = json.loads(path.read_text())
    for cam in step.cameras if step is not None else []:
        if cam["key"] not in info["features"]:
            continue
        unit = {1e-3: "mm", 1.0: "m"}.get(float(cam["depth_scale"]))
        if unit is None:
            raise ValueError(f"camera '{cam['key']}': depth_scale {cam['depth_scale']} is neither mm nor m")
        calib = {
            **{n: cam[n] for n in _INTRINSIC_NAMES},
            "extrinsic": cam["extrinsic"],
            "crop_min": step.crop_min,
            "crop_max": step.crop_max,
            "plane_z": step.plane_z,
            "depth_unit": unit,
            "stride": cam.get("stride", 1),
            "min_depth": cam["min_depth"],
            "max_depth": cam["max_depth"],
            "num_points": step.num_points,
            **({} if step.self_filter is None else {"self_filter": dict(step.self_filter)}),
        }
        feature = info["features"][cam["key"]]
        feature["info"] = {
            **(feature.get("info") or {}),
            INFO_KEY: normalize_calibration(calib, key=cam["key"]),
        }
    for key, layout in (("observation.state", state_layout), ("action", action_layout)):
        feature = info["features"][key]
        feature["info"] = {**(feature.get("info") or {}), LAYOUT_INFO_KEY: [str(e) for e in layout]}
    _write_info(path, info)


def _write_info(path: Path, info: dict[str, Any]) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".info.", suffix=".json")
    with os.fdopen(fd, "w") as f:
        json.dump(info, f, indent=4)
    os.replace(tmp, path)


def clamp_depth_range(feature_info: dict[str, Any]) -> tuple[float, float]:
    """(min_depth, max_depth) in metres that make a depth video's clamps holes.

    LeRobot's decoder clamps to [video.depth_min, video.depth_max]; the bounds sit half a quantisation step
    inside them, so the clamped values are invalid and the next codes are not. A depth image (no video)
    is not clamped: (1 mm, 10 m), the camera spec's defaults.
    """
    if "video.depth_min" not in feature_info and "video.pix_fmt" not in feature_info:
        return 1e-3, 10.0
    from lerobot.configs.video import DEFAULT_DEPTH_MAX, DEFAULT_DEPTH_MIN, DEFAULT_DEPTH_SHIFT

    lo = float(feature_info.get("video.depth_min", DEFAULT_DEPTH_MIN))
    hi = float(feature_info.get("video.depth_max", DEFAULT_DEPTH_MAX))
    shift = float(feature_info.get("video.shift", DEFAULT_DEPTH_SHIFT))
    if feature_info.get("video.use_log", True):
        a, b = math.log(lo + shift), math.log(hi + shift)

        def value(q: float) -> float:
            return math.exp(a + (b - a) * q / _QMAX) - shift
    else:

        def value(q: float) -> float:
            return lo + (hi - lo) * q / _QMAX

    return lo + 0.5 * (value(1) - value(0)), hi - 0.5 * (value(_QMAX) - value(_QMAX - 1))


def _first_frame_intrinsics(root: Path, key: str) -> np.ndarray:
    """The (3, 3) intrinsics of a per-frame ``observation.intrinsics.<cam>`` feature (equal in every frame)."""
    import pyarrow.parquet as pq

    files = sorted((root / "data").rglob("*.parquet"))
    if not files:
        raise FileNotFoundError(f"{root}: no data files to read '{key}' from")
    first = None
    for path in files:
        values = np.asarray(pq.read_table(path, columns=[key]).column(key).to_pylist(), dtype=np.float64)
        if not values.size:
            continue
        values = values.reshape(len(values), 3, 3)
        first = values[0] if first is None else first
        if not np.allclose(values, first, rtol=0, atol=1e-6):
            raise ValueError(
                f"{root}: '{key}' changes between frames; per-frame intrinsics are not supported"
            )
    if first is None:
        raise ValueError(f"{root}: '{key}' is empty")
    return first


def _per_frame_intrinsics(root: Path, info: dict[str, Any], key: str) -> np.ndarray | None:
    """K (3, 3) of depth feature ``key`` from ``observation.intrinsics.<cam>`` (``<cam>`` the key's last part,
    with or without its ``_depth`` suffix), or None without such a feature."""
    cam = key.rsplit(".", 1)[-1]
    for name in (INTRINSICS_PREFIX + cam, INTRINSICS_PREFIX + cam.removesuffix("_depth")):
        if name in info["features"]:
            return _first_frame_intrinsics(root, name)
    return None


def dataset_calibrations(root: str | Path) -> dict[str, dict[str, Any]]:
    """{depth key: stored calibration} of a dataset, from ``meta/info.json`` (module docstring).

    Depth keys without a ``"curveflow.camera"`` entry take the intrinsics of a per-frame feature
    ``observation.intrinsics.<cam>`` when there is one (``<cam>`` the key's last part, with or without its
    ``_depth`` suffix); keys with neither are left out.
    """
    root = Path(root)
    info = json.loads(_info_path(root).read_text())
    found: dict[str, dict[str, Any]] = {}
    for key in depth_keys(info):
        feature_info = info["features"][key].get("info") or {}
        if INFO_KEY in feature_info:
            found[key] = normalize_calibration(feature_info[INFO_KEY], key=key)
            continue
        K = _per_frame_intrinsics(root, info, key)
        if K is not None:
            found[key] = normalize_calibration({"K": K.tolist()}, key=key)
    return found


def camera_spec_from_calibration(
    *, key: str, calibration: dict[str, Any], feature: dict[str, Any]
) -> dict[str, Any]:
    """A ``CameraSpec`` dict of depth feature ``feature`` (from info.json) and its stored calibration."""
    height, width = (int(v) for v in feature["shape"][:2])
    feature_info = feature.get("info") or {}
    min_depth, max_depth = clamp_depth_range(feature_info)
    if calibration.get("min_depth") is not None:
        min_depth = max(min_depth, calibration["min_depth"])
    if calibration.get("max_depth") is not None:
        max_depth = min(max_depth, calibration["max_depth"])
    return {
        "key": key,
        "height": height,
        "width": width,
        "fx": calibration["fx"],
        "fy": calibration["fy"],
        "cx": calibration["cx"],
        "cy": calibration["cy"],
        "extrinsic": calibration["extrinsic"] if calibration["extrinsic"] is not None else np.eye(4).tolist(),
        "depth_scale": DEPTH_UNITS[calibration["depth_unit"]],
        "min_depth": min_depth,
        "max_depth": max_depth,
        "stride": calibration["stride"],
    }


def points_step_config_from_info(root: str | Path, *, num_points: int | None = None) -> dict[str, Any] | None:
    """The ``curveflow_depth_to_points`` config of a dataset recorded with LeRobot's tools, or None when
    none of its depth features has camera parameters. Every depth feature must have them (else an error
    naming the ones without and the command to give them); the cameras' workspaces must agree."""
    root = Path(root)
    info = json.loads(_info_path(root).read_text())
    calibs = dataset_calibrations(root)
    if not calibs:
        return None
    missing = [k for k in depth_keys(info) if k not in calibs]
    if missing:
        raise ValueError(
            f"{root}: depth features {missing} have no camera parameters (the others do: {sorted(calibs)}); "
            f"give them with `curveflow-camera --root {root} --key {missing[0]} ...`"
        )
    workspaces = {
        tuple(json.dumps(c.get(n)) for n in (*_WORKSPACE_NAMES, "num_points")) for c in calibs.values()
    }
    if len(workspaces) > 1:
        raise ValueError(
            f"{root}: the cameras' crop_min / crop_max / plane_z / self_filter / num_points differ; give all "
            "cameras the same"
        )
    first = next(iter(calibs.values()))
    no_extrinsic = [k for k, c in calibs.items() if c["extrinsic"] is None]
    if no_extrinsic:
        logger.warning(
            "curveflow: %s have no extrinsic, so their points stay in the camera's optical frame (z forward, "
            "y down): the so2 frame turns about the optical axis, not gravity. Give the camera-to-base pose "
            "(curveflow-camera --extrinsic or --xyz/--quaternion-xyzw), or train with --policy.use_canonical=false.",
            no_extrinsic,
        )
    return {
        "cameras": [
            camera_spec_from_calibration(key=k, calibration=c, feature=info["features"][k])
            for k, c in calibs.items()
        ],
        "crop_min": first["crop_min"],
        "crop_max": first["crop_max"],
        "plane_z": first["plane_z"],
        "num_points": int(num_points or first.get("num_points") or DEFAULT_NUM_POINTS),
        "self_filter": first.get("self_filter"),
    }


def _summary(root: Path, *, num_points: int = 512) -> str:
    """What the policy will use, and the cloud of the dataset's first frame (a sanity check)."""
    from .processor import depth_to_points_step_from_dataset_meta

    step = depth_to_points_step_from_dataset_meta(root, num_points=num_points)
    if step is None:
        return f"{root}: no camera parameters"
    lines = [f"{root}: the policy's depth -> points step"]
    for c in step.cameras:
        frame = "camera (no extrinsic)" if np.allclose(c["extrinsic"], np.eye(4)) else "base"
        lines.append(
            f"  {c['key']}: {c['width']}x{c['height']}, fx {c['fx']:.2f} fy {c['fy']:.2f} cx {c['cx']:.2f} "
            f"cy {c['cy']:.2f}, stride {c.get('stride', 1)}, depth unit {c['depth_scale']} m, valid "
            f"({c['min_depth'] * 1e3:.2f}, {c['max_depth'] * 1e3:.0f}) mm, points in the {frame} frame"
        )
    lines.append(f"  crop {step.crop_min} .. {step.crop_max}, plane_z {step.plane_z}")
    if step.self_filter is not None:
        lines.append(
            f"  the robot's own points dropped: {step.self_filter['robot']}, margin {step.self_filter['margin']} m"
        )
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        from lerobot_curveflow.data import video_backend

        video_backend.install()
        item = LeRobotDataset(repo_id=f"local/{root.name}", root=root, episodes=[0])[0]
        depths = {k: item[k] for k in step.camera_keys}
        pts, empty = step.points_and_empty(depths, state=item.get(step.state_key) if step.state_key else None)
        pts = pts.reshape(-1, 3)
        lo, hi = pts.min(0).values.tolist(), pts.max(0).values.tolist()
        lines.append(
            "  first frame: "
            + (
                "no point in the crop box"
                if bool(empty.all())
                else f"points span {np.round(lo, 3).tolist()} .. {np.round(hi, 3).tolist()} m"
            )
        )
    except Exception as e:  # the summary is a courtesy: the parameters are stored whatever it finds
        lines.append(f"  first frame: not read ({type(e).__name__}: {e})")
    return "\n".join(lines)


def _check_self_filter_state(config: dict[str, Any], *, info: dict[str, Any], root: Path) -> None:
    """A self filter's robot must be the dataset's: its state names have that robot's joints (SystemExit)."""
    from .self_filter import SelfFilter

    try:
        robot = SelfFilter.from_config(config)
        names = (info["features"].get(robot.state_key) or {}).get("names")
        if isinstance(names, dict):  # LeRobot's {"motors": [...]} form
            names = next((v for v in names.values() if isinstance(v, list)), None)
        robot.check_state_names(names, where=str(root))
    except ValueError as e:
        raise SystemExit(f"curveflow-camera: {e}") from None


def main(argv: list[str] | None = None) -> None:
    """``curveflow-camera``: give a LeRobot dataset's depth camera its parameters (module docstring)."""
    import argparse

    from .self_filter import ROBOTS

    p = argparse.ArgumentParser(
        prog="curveflow-camera",
        description="Store a depth camera's intrinsics, camera-to-base pose and workspace in a LeRobot dataset "
        "(meta/info.json, kept by LeRobot's dataset tools), for --policy.type=curveflow.",
    )
    p.add_argument("--root", required=True, type=Path, help="the dataset root (the folder holding meta/)")
    p.add_argument("--key", help="the depth feature (default: the dataset's only one)")
    p.add_argument(
        "--calibration",
        type=Path,
        help="JSON file: one calibration, {depth key: calibration}, or a robot file "
        '({"cameras": {depth key: calibration}, "layouts": {...}}, as the kinova_gen3 robot writes one)',
    )
    p.add_argument("--fx", type=float)
    p.add_argument("--fy", type=float)
    p.add_argument("--cx", type=float)
    p.add_argument("--cy", type=float)
    p.add_argument("--K", type=float, nargs=9, metavar="K", help="the 3x3 intrinsics, row-major")
    p.add_argument(
        "--extrinsic", type=float, nargs=16, metavar="T", help="camera-to-base 4x4, row-major, metres"
    )
    p.add_argument(
        "--xyz", type=float, nargs=3, metavar="M", help="camera position in the base frame (metres)"
    )
    p.add_argument("--quaternion-xyzw", type=float, nargs=4, metavar="Q", help="camera-to-base rotation")
    p.add_argument("--crop-min", type=float, nargs=3, metavar="M", help="workspace box corner (metres)")
    p.add_argument("--crop-max", type=float, nargs=3, metavar="M")
    p.add_argument("--plane-z", type=float, help="remove points at or below this height (the table)")
    p.add_argument(
        "--self-filter",
        metavar="ROBOT",
        help="drop the robot's own points, placed by each frame's joint angles in observation.state "
        f"(robots: {', '.join(ROBOTS)})",
    )
    p.add_argument(
        "--self-filter-margin",
        type=float,
        help="metres around the links, with --self-filter (default: the stored one, else 0.01)",
    )
    p.add_argument(
        "--depth-unit", choices=sorted(DEPTH_UNITS), help="unit of the depth given to the policy (mm)"
    )
    p.add_argument("--stride", type=int, help="back-project every stride-th pixel and row (default 1)")
    p.add_argument("--min-depth", type=float, help="nearest valid depth, metres (default: the video's clamp)")
    p.add_argument("--max-depth", type=float, help="farthest valid depth, metres")
    p.add_argument(
        "--num-points", type=int, help="points per cloud the dataset's clouds are sampled to (512)"
    )
    p.add_argument("--show", action="store_true", help="print what is stored and exit")
    args = p.parse_args(argv)
    root = args.root
    if args.show:
        print(_summary(root))
        return
    info = json.loads(_info_path(root).read_text())
    keys = depth_keys(info)
    if not keys:
        raise SystemExit(
            f"{root}: the dataset has no depth feature (info.is_depth_map); features: {sorted(info['features'])}"
        )
    from .processor import DATASET_POINTCLOUD_META

    if (root / DATASET_POINTCLOUD_META).is_file():
        raise SystemExit(
            f"curveflow-camera: {root} was written by this package's collectors, whose camera step in "
            f"'{DATASET_POINTCLOUD_META}' is read first; edit or delete that file instead"
        )
    loaded = load_calibration(args.calibration) if args.calibration else {}
    layouts = None
    if isinstance(loaded, dict) and "cameras" in loaded:  # a robot file: {"cameras": ..., "layouts": ...}
        unknown = sorted(set(loaded) - {"cameras", "layouts"})
        if unknown:
            raise SystemExit(
                f"curveflow-camera: {args.calibration}: unknown entries {unknown} of a robot file"
            )
        layouts = loaded.get("layouts")
        loaded = loaded["cameras"]
    per_key = None
    if loaded and all(
        isinstance(v, dict) for v in loaded.values()
    ):  # {depth key or camera name: calibration}
        per_key = {}
        for name, calib in loaded.items():
            full = name if name in info["features"] else f"observation.images.{name}"
            full = full if full in keys else f"{full}_depth"
            if full not in keys:
                raise SystemExit(
                    f"curveflow-camera: '{name}' in {args.calibration} is no depth feature of {root} ({keys})"
                )
            per_key[full] = calib
    if args.key is None:
        if per_key is not None:
            targets = list(per_key)
        elif len(keys) == 1:
            targets = keys
        else:
            raise SystemExit(f"{root}: several depth features {keys}: pass --key")
    else:
        targets = [args.key]
        if per_key is not None and args.key not in per_key:
            raise SystemExit(
                f"curveflow-camera: {args.calibration} has no entry for '{args.key}' ({sorted(per_key)})"
            )
    flags = {
        "fx": args.fx, "fy": args.fy, "cx": args.cx, "cy": args.cy,
        "K": None if args.K is None else np.reshape(args.K, (3, 3)).tolist(),
        "extrinsic": None if args.extrinsic is None else np.reshape(args.extrinsic, (4, 4)).tolist(),
        "xyz": args.xyz, "quaternion_xyzw": args.quaternion_xyzw,
        "crop_min": args.crop_min, "crop_max": args.crop_max, "plane_z": args.plane_z,
        "depth_unit": args.depth_unit, "stride": args.stride, "min_depth": args.min_depth,
        "max_depth": args.max_depth, "num_points": args.num_points,
        "self_filter": None
        if args.self_filter is None
        else {"robot": args.self_filter}
        | ({} if args.self_filter_margin is None else {"margin": args.self_filter_margin}),
    }  # fmt: skip
    given = {k: v for k, v in flags.items() if v is not None}
    if args.self_filter_margin is not None and args.self_filter is None:
        raise SystemExit("curveflow-camera: --self-filter-margin goes with --self-filter ROBOT")
    if ("xyz" in given) != ("quaternion_xyzw" in given):
        raise SystemExit("curveflow-camera: --xyz and --quaternion-xyzw go together (or give --extrinsic)")
    if layouts:  # checked before anything is written, so that a bad file changes nothing
        from lerobot_curveflow.geometry.layout import parse_layout

        for fkey, layout in layouts.items():
            feature = info["features"].get(fkey)
            if fkey not in ("observation.state", "action") or feature is None:
                raise SystemExit(f"curveflow-camera: {args.calibration}: no layout for '{fkey}' in {root}")
            try:
                parse_layout(
                    [str(e) for e in layout], size=int(np.prod(feature["shape"])), name=f"{fkey} layout"
                )
            except ValueError as e:
                raise SystemExit(f"curveflow-camera: {args.calibration}: {e}") from None
    for key in targets:
        # What is stored stays unless replaced: the file's entries, then the flags, each replacing its rivals.
        # A dataset with per-frame intrinsics (observation.intrinsics.<cam>) starts from them.
        calib = dict((info["features"].get(key, {}).get("info") or {}).get(INFO_KEY) or {})
        if not calib:
            K = _per_frame_intrinsics(root, info, key)
            calib = {} if K is None else {"K": K.tolist()}
        for layer in (dict(per_key[key]) if per_key is not None else loaded, given):
            if "K" in layer:
                calib = {k: v for k, v in calib.items() if k not in _INTRINSIC_NAMES}
            if any(k in layer for k in _INTRINSIC_NAMES):
                calib.pop("K", None)
            if "extrinsic" in layer:
                calib = {k: v for k, v in calib.items() if k not in ("xyz", "quaternion_xyzw")}
            if "xyz" in layer or "quaternion_xyzw" in layer:
                calib.pop("extrinsic", None)
            new, old = layer.get("self_filter"), calib.get("self_filter") or {}
            if (
                new is not None
                and "margin" not in new
                and "margin" in old
                and old.get("robot") == new["robot"]
            ):
                layer = {
                    **layer,
                    "self_filter": {**new, "margin": old["margin"]},
                }  # the same robot: its margin stays
            calib.update(layer)
        if (
            calib.get("self_filter") is not None
        ):  # from a flag or a file: the dataset's state must be that robot's
            _check_self_filter_state(calib["self_filter"], info=info, root=root)
        try:
            write_dataset_camera(root=root, key=key, calibration=calib)
        except (ValueError, KeyError) as e:
            raise SystemExit(f"curveflow-camera: {e}") from None
    if layouts:
        try:
            write_dataset_layouts(root=root, layouts=layouts)
        except (ValueError, KeyError) as e:
            raise SystemExit(f"curveflow-camera: {args.calibration}: {e}") from None
    print(_summary(root))
