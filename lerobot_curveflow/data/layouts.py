"""Where the policy's state and action layouts come from: the config, else the training dataset.

A layout says how each slice of ``observation.state`` / ``action`` transforms under a rigid motion
(``geometry/layout.py``). A layout of the right size but the wrong kinds is not caught by any shape check
and silently breaks equivariance, so the collectors of this package write the layouts of their robot's
schema (``envs/fetch_schema.py``, ``robots/kinova_gen3/schema.py``) into the dataset's
``meta/curveflow_pointcloud.json``, and ``resolve_layouts`` gives them to the policy:

- the config gives none (``None``): the dataset's;
- the config gives one and the dataset has one: they must be equal (else an error naming both);
- the config gives one and the dataset has none (points or other datasets, or one written by an older
  collector without layouts): the config's;
- neither: with ``joint_space`` (a joint-space arm), scalar layouts from the feature sizes
  (``_joint_space_layout``); otherwise an error naming the flags to pass.

A checkpoint stores the resolved layouts in its ``config.json`` (and the normalizer's in
``policy_preprocessor.json``), so loading one needs no dataset.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from lerobot_curveflow.envs import fetch_schema
from lerobot_curveflow.pointcloud.calibration import robot_camera_hint
from lerobot_curveflow.pointcloud.processor import DATASET_POINTCLOUD_META

LAYOUT_FIELDS = ("state_layout", "action_layout")
_FEATURE = {"state_layout": "observation.state", "action_layout": "action"}


def _dataset_root(meta: Any) -> Path | None:
    """The root of a ``LeRobotDatasetMetadata`` (or of a root path given directly); None without one."""
    if meta is None:
        return None
    if isinstance(meta, (str, Path)):
        return Path(meta)
    root = getattr(meta, "root", None)
    return None if root is None else Path(root)


def dataset_layouts(meta: Any) -> dict[str, list[str] | None]:
    """``{"state_layout": [...] | None, "action_layout": [...] | None}`` from a dataset's
    ``meta/curveflow_pointcloud.json`` (``meta``: a ``LeRobotDatasetMetadata`` or a dataset root).

    None for a layout the file does not list, or for both when there is no such file.
    """
    root = _dataset_root(meta)
    path = None if root is None else root / DATASET_POINTCLOUD_META
    payload = json.loads(path.read_text()) if path is not None and path.is_file() else {}
    info_path = None if root is None else root / "meta" / "info.json"
    if not payload and info_path is not None and info_path.is_file():
        # The collectors' copy in meta/info.json (kept by LeRobot's dataset tools, which drop the file).
        from lerobot_curveflow.pointcloud.calibration import LAYOUT_INFO_KEY

        features = json.loads(info_path.read_text()).get("features", {})
        for name, key in _FEATURE.items():
            value = (features.get(key, {}).get("info") or {}).get(LAYOUT_INFO_KEY)
            if value is not None:
                payload[name] = value
        path = info_path
    found: dict[str, list[str] | None] = {}
    for name in LAYOUT_FIELDS:
        value = payload.get(name)
        if value is not None and (isinstance(value, str) or not isinstance(value, (list, tuple))):
            raise ValueError(f"{path}: '{name}' must be a list of 'kind:size' strings, got {value!r}")
        found[name] = None if value is None else [str(e) for e in value]
    return found


def _flag(layout) -> str:
    return "[" + ",".join(layout) + "]"


def _same(a: list[str], b: list[str]) -> bool:
    def norm(layout):
        return ["".join(str(e).split()) for e in layout]

    return norm(a) == norm(b)


def _joint_space_layout(config: Any, name: str) -> list[str] | None:
    """``--policy.joint_space``'s layout: ``[scalar:A]`` for the action; for the state ``[scalar:A, scalar:S-A]``
    (its first A values are the joints the action sets, as in LeRobot's arms), ``[scalar:S]`` when S <= A.
    None when the feature sizes are not known yet."""
    features = {**(config.input_features or {}), **(config.output_features or {})}
    if _FEATURE["state_layout"] not in features or _FEATURE["action_layout"] not in features:
        return None
    s = int(features[_FEATURE["state_layout"]].shape[-1])
    a = int(features[_FEATURE["action_layout"]].shape[-1])
    if name == "action_layout":
        return [f"scalar:{a}"]
    return [f"scalar:{a}", f"scalar:{s - a}"] if s > a else [f"scalar:{s}"]


def resolve_layouts(config: Any, dataset_meta: Any = None) -> tuple[list[str], list[str]]:
    """Set ``config.state_layout`` / ``config.action_layout`` from the dataset where the config gives none,
    check them against it where both exist, and return them (see the module docstring).

    ``dataset_meta``: a ``LeRobotDatasetMetadata`` or a dataset root; None: the one ``make_policy`` attaches
    to the config (``config._runtime_dataset_meta``), if any. Raises ``ValueError`` naming the config's and
    the dataset's layouts (and the file) when they differ, and naming the flag to pass when neither exists.
    """
    meta = dataset_meta if dataset_meta is not None else getattr(config, "_runtime_dataset_meta", None)
    root = _dataset_root(meta)
    path = None if root is None else root / DATASET_POINTCLOUD_META
    found = dataset_layouts(meta) if meta is not None else dict.fromkeys(LAYOUT_FIELDS)
    for name in LAYOUT_FIELDS:
        given, stored = getattr(config, name, None), found[name]
        if given is not None and isinstance(given, str):
            raise ValueError(f"{name} must be a list of 'kind:size' strings, got the single string {given!r}")
        if given is None and stored is None and getattr(config, "joint_space", False):
            given = _joint_space_layout(config, name)
            setattr(config, name, given)
        if given is None and stored is None:
            if meta is None:
                where = "no dataset was given to take it from"
            elif path is None or not path.is_file():
                where = f"the dataset at {root} has no '{DATASET_POINTCLOUD_META}'"
            else:
                where = f"'{path}' lists no '{name}' (written by an older collector)"
            raise ValueError(
                f"CurveFlow needs `{name}` (how each slice of '{_FEATURE[name]}' moves under a rigid motion) and "
                f"{where}: pass --policy.{name}=[kind:size,...] with kinds position:3, vector:3, rotation6d:6, "
                f"scalar:K (e.g. Fetch: {_flag(fetch_schema.STATE_LAYOUT)} and {_flag(fetch_schema.ACTION_LAYOUT)}), or, "
                "for an arm with joint state and joint actions, --policy.joint_space=true"
                + (robot_camera_hint(root) if root is not None else "")
                + "."
            )
        if given is None:
            setattr(config, name, list(stored))
        elif stored is not None and not _same(list(given), stored):
            raise ValueError(
                f"--policy.{name} {list(given)} differs from the dataset's {name} {stored} ('{path}'). A layout "
                "of the right size but other kinds breaks the policy's equivariance: leave the flag out to use "
                "the dataset's, or give the dataset's."
            )
        else:
            setattr(config, name, list(given) if stored is None else list(stored))  # the dataset's spelling
    return list(config.state_layout), list(config.action_layout)
