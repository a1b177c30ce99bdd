"""Pre- and post-processors of the CurveFlow policy.

Normalisation must not break the SE(3) symmetry (a per-axis affine map in the base frame would). The
``curveflow_normalizer`` step therefore uses only maps that commute with rotations, slice by slice of the
geometric layout:

- ``position`` and ``rotation6d`` slices (and the point cloud): untouched here. The model centres them on
  the canonical origin and divides positions by the scalar ``position_scale`` in the canonical frame.
- ``vector`` slices: divided by one scalar, the root-mean-square component ``sqrt(E|v|^2 / 3)`` of the
  dataset (``E|v|^2 = sum_i std_i^2 + mean_i^2`` is rotation invariant).
- ``scalar`` slices: min-max to [-1, 1] per dimension (scalars do not move under SE(3)).

LeRobot's own normalizer and unnormalizer stay in the pipelines with IDENTITY modes: lerobot-train and
lerobot-eval address them by name when they reload a checkpoint (``--resume``, ``--policy.path``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from lerobot.configs.types import PipelineFeatureType, PolicyFeature
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.processor import (
    AddBatchDimensionProcessorStep,
    DeviceProcessorStep,
    NormalizerProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    RenameObservationsProcessorStep,
    UnnormalizerProcessorStep,
)
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.utils.constants import (
    ACTION,
    OBS_STATE,
    POLICY_POSTPROCESSOR_DEFAULT_NAME,
    POLICY_PREPROCESSOR_DEFAULT_NAME,
)

from lerobot_curveflow.configuration_curveflow import (
    OBS_HOLD_STATE,
    OBS_HOLD_ZERO,
    STATE_NONFINITE_KEY,
    CurveFlowConfig,
)
from lerobot_curveflow.constants import OBS_POINTS
from lerobot_curveflow.data.layouts import resolve_layouts
from lerobot_curveflow.geometry.layout import parse_layout, state_starts_with_action
from lerobot_curveflow.pointcloud.processor import POINTS_EMPTY_KEY
from lerobot_curveflow.validation import check_finite


def _to_tensor(value: Any) -> torch.Tensor:
    return torch.as_tensor(value, dtype=torch.float32).reshape(-1)


def layout_scales(
    layout: list[str], stats: dict[str, Any] | None, *, name: str, size: int, eps: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-dimension ``(offset, scale)`` such that ``x_norm = (x - offset) / scale`` commutes with SE(3).

    Returns two (D,) tensors. Without statistics the map is the identity.
    """
    offset = torch.zeros(size)
    scale = torch.ones(size)
    if not stats:
        return offset, scale
    for key in ("mean", "std", "min", "max"):
        if key not in stats:
            raise KeyError(f"Statistics of '{name}' lack '{key}'; found {sorted(stats)}.")
    mean, std, lo, hi = (_to_tensor(stats[k]) for k in ("mean", "std", "min", "max"))
    for key, value in (("mean", mean), ("std", std), ("min", lo), ("max", hi)):
        if value.numel() != size:
            raise ValueError(f"Statistics '{key}' of '{name}' have {value.numel()} values, expected {size}.")
    for part in parse_layout(layout, size=size, name=name):
        sl = slice(part.start, part.start + part.size)
        if part.kind == "vector":
            rms = torch.sqrt(((std[sl] ** 2 + mean[sl] ** 2).sum() / part.size).clamp_min(eps**2))
            scale[sl] = rms
        elif part.kind == "scalar":
            offset[sl] = (hi[sl] + lo[sl]) / 2
            scale[sl] = ((hi[sl] - lo[sl]) / 2).clamp_min(eps)
    return offset, scale


def _check_last_dim(x: torch.Tensor, size: int, key: str) -> None:
    if x.shape[-1] != size:
        raise ValueError(
            f"'{key}' has last dimension {x.shape[-1]}, expected {size} (shape {tuple(x.shape)})."
        )


@ProcessorStepRegistry.register("curveflow_normalizer")
@dataclass
class CurveFlowNormalizerStep(ProcessorStep):
    """Rotation-commuting normalisation of ``observation.state`` and ``action`` (see module docstring).

    The forward step is where data enters the policy: it also checks that the points, the state and the
    action are finite (``validation.check_finite``), on the CPU before the device step. A dataset sample
    (one with an action) that is not finite raises. A live frame whose state is not finite (a robot's
    feedback glitch) does not end the rollout: its rows get their last finite state and the mark
    ``STATE_NONFINITE_KEY`` (every live frame carries the mark, mostly all False), so the policy holds as
    on an empty view (``max_empty_frames`` in a row stop it). A live frame with no finite state before it
    since ``reset()`` raises here; ``lerobot-eval`` resets only the policy between episodes, and the policy
    raises on a marked first frame of its own.
    """

    state_layout: list[str] = field(default_factory=list)
    action_layout: list[str] = field(default_factory=list)
    state_dim: int = 0
    action_dim: int = 0
    stats: dict[str, dict[str, Any]] | None = None
    eps: float = 1e-4
    inverse: bool = False  # True: the unnormalizer of the postprocessor (acts on the action only)

    def __post_init__(self) -> None:
        self._state_starts_with_action = bool(self.state_layout and self.action_layout) and (
            state_starts_with_action(
                parse_layout(self.state_layout, size=self.state_dim, name="state_layout"),
                parse_layout(self.action_layout, size=self.action_dim, name="action_layout"),
            )
        )
        stats = self.stats or {}
        self._state = dict(
            zip(
                ("state_offset", "state_scale"),
                layout_scales(
                    self.state_layout,
                    stats.get(OBS_STATE),
                    name="state_layout",
                    size=self.state_dim,
                    eps=self.eps,
                ),
                strict=True,
            )
        )
        self._state.update(
            zip(
                ("action_offset", "action_scale"),
                layout_scales(
                    self.action_layout,
                    stats.get(ACTION),
                    name="action_layout",
                    size=self.action_dim,
                    eps=self.eps,
                ),
                strict=True,
            )
        )
        self.stats = None  # the tensors above are the state; the raw stats are not serialised twice
        self.reset()

    def reset(self) -> None:
        """Forget the last finite live state (a new episode or rollout)."""
        self._last_state: torch.Tensor | None = None  # (B, [m,] S) the last live state, all finite

    # -- serialisation ----------------------------------------------------------------------------
    def get_config(self) -> dict[str, Any]:
        return {
            "state_layout": list(self.state_layout),
            "action_layout": list(self.action_layout),
            "state_dim": self.state_dim,
            "action_dim": self.action_dim,
            "eps": self.eps,
            "inverse": self.inverse,
        }

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {k: v.clone() for k, v in self._state.items()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        missing = set(self._state) - set(state)
        if missing:
            raise KeyError(f"curveflow_normalizer state lacks {sorted(missing)}.")
        self._state = {k: state[k].detach().clone().float().cpu() for k in self._state}

    # -- maths ---------------------------------------------------------------------------------------
    def _apply(self, x: torch.Tensor, name: str, *, inverse: bool) -> torch.Tensor:
        offset = self._state[f"{name}_offset"].to(device=x.device, dtype=x.dtype)
        scale = self._state[f"{name}_scale"].to(device=x.device, dtype=x.dtype)
        return x * scale + offset if inverse else (x - offset) / scale

    def normalize_state(self, state: torch.Tensor) -> torch.Tensor:
        _check_last_dim(state, self.state_dim, OBS_STATE)
        return self._apply(state, "state", inverse=False)

    def normalize_action(self, action: torch.Tensor) -> torch.Tensor:
        _check_last_dim(action, self.action_dim, ACTION)
        return self._apply(action, "action", inverse=False)

    def unnormalize_action(self, action: torch.Tensor) -> torch.Tensor:
        _check_last_dim(action, self.action_dim, ACTION)
        return self._apply(action, "action", inverse=True)

    def _live_state(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A live state (B, [m,] S) or (S,) with each non-finite row replaced by that row's last finite
        state, and the (B,) (or (1,)) mark of the replaced rows. Raises ``NonFiniteError`` when there is no
        earlier finite state of the same shape since ``reset()``."""
        rows = state.reshape(state.shape[0], -1) if state.ndim > 1 else state.reshape(1, -1)
        bad = ~torch.isfinite(rows).all(dim=1)
        if not bool(bad.any()):
            self._last_state = state.detach().clone()
            return state, bad
        last = self._last_state
        if last is None or last.shape != state.shape:
            check_finite(
                state,
                OBS_STATE,
                context="a live frame with no finite state of this shape before it since the processor's "
                "reset(), so there is no pose to hold at; check the robot's (or the simulator's) state feedback",
            )
        fill = bad.reshape(-1, *([1] * (state.ndim - 1))) if state.ndim > 1 else bad.expand_as(state)
        state = torch.where(fill.to(state.device), last.to(state), state)
        self._last_state = state.detach().clone()  # the policy logs the hold, with its cause
        return state, bad

    def holds(self, state: torch.Tensor) -> dict[str, torch.Tensor]:
        """Normalised candidate hold actions (B, A) from the raw state (B, [m,] S), for the policy to pick.

        ``observation.hold_zero``: the action 0 (deltas). ``observation.hold_state``: the latest state's
        first A values, when the state starts with the action's quantities (absolute targets).
        """
        _check_last_dim(state, self.state_dim, OBS_STATE)
        latest = state if state.ndim <= 2 else state[:, -1]
        zero = torch.zeros(*latest.shape[:-1], self.action_dim, dtype=latest.dtype, device=latest.device)
        out = {OBS_HOLD_ZERO: self.normalize_action(zero)}
        if self._state_starts_with_action:
            out[OBS_HOLD_STATE] = self.normalize_action(latest[..., : self.action_dim])
        return out

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        transition = transition.copy()
        action = transition.get(TransitionKey.ACTION)
        if self.inverse:
            if isinstance(action, torch.Tensor):
                transition[TransitionKey.ACTION] = self.unnormalize_action(action)
            return transition
        observation = transition.get(TransitionKey.OBSERVATION)
        if observation is not None and OBS_POINTS in observation:
            check_finite(observation[OBS_POINTS], OBS_POINTS)
        if observation is not None and OBS_STATE in observation:
            observation = dict(observation)
            state = torch.as_tensor(observation[OBS_STATE])
            hold = False
            if action is None:  # a live frame
                state, bad = self._live_state(state)
                observation[STATE_NONFINITE_KEY] = bad
                hold = bool(bad.any())
            else:
                check_finite(state, OBS_STATE)
            empty = observation.get(POINTS_EMPTY_KEY)
            if hold or (empty is not None and bool(torch.as_tensor(empty).any())):
                observation.update(self.holds(state))
            observation[OBS_STATE] = self.normalize_state(state)
            transition[TransitionKey.OBSERVATION] = observation
        if isinstance(action, torch.Tensor):
            check_finite(action, ACTION)
            transition[TransitionKey.ACTION] = self.normalize_action(action)
        return transition

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def make_curveflow_pre_post_processors(
    config: CurveFlowConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Build the CurveFlow pipelines.

    Preprocessor: rename -> batch dim -> depth to points (when the inputs are depth images) -> LeRobot
    normalizer (identity) -> CurveFlow normalizer -> device. Postprocessor: CurveFlow unnormalizer ->
    LeRobot unnormalizer (identity) -> CPU. Layouts the config leaves None come from the dataset that
    ``make_policy`` attached to it (``resolve_layouts``).
    """
    resolve_layouts(config)
    state_dim = int(config.input_features[OBS_STATE].shape[-1])
    action_dim = int(config.output_features[ACTION].shape[-1])
    common = dict(
        state_layout=list(config.state_layout),
        action_layout=list(config.action_layout),
        state_dim=state_dim,
        action_dim=action_dim,
        stats=dataset_stats,
        eps=config.scalar_norm_eps,
    )
    features = {**config.input_features, **config.output_features}
    input_steps: list[ProcessorStep] = [
        RenameObservationsProcessorStep(rename_map={}),
        AddBatchDimensionProcessorStep(),
    ]
    input_steps += _depth_steps(config)
    input_steps += [
        NormalizerProcessorStep(
            features=features, norm_map=config.normalization_mapping, stats=dataset_stats
        ),
        CurveFlowNormalizerStep(**common),
        DeviceProcessorStep(device=config.device),
    ]
    output_steps: list[ProcessorStep] = [
        CurveFlowNormalizerStep(**common, inverse=True),
        UnnormalizerProcessorStep(
            features=config.output_features, norm_map=config.normalization_mapping, stats=dataset_stats
        ),
        DeviceProcessorStep(device="cpu"),
    ]
    return (
        PolicyProcessorPipeline[dict[str, Any], dict[str, Any]](
            steps=input_steps, name=POLICY_PREPROCESSOR_DEFAULT_NAME
        ),
        PolicyProcessorPipeline[PolicyAction, PolicyAction](
            steps=output_steps,
            name=POLICY_POSTPROCESSOR_DEFAULT_NAME,
            to_transition=policy_action_to_transition,
            to_output=transition_to_policy_action,
        ),
    )


def _depth_steps(config: CurveFlowConfig) -> list[ProcessorStep]:
    """The ``curveflow_depth_to_points`` step, when the policy's inputs are depth images.

    Its camera parameters come from the training dataset (``meta/curveflow_pointcloud.json``, written by the
    collectors, or ``meta/info.json``'s depth features, written by ``curveflow-camera``), found through the dataset metadata that ``make_policy`` attaches to the config. Once saved,
    the step's config lives in ``policy_preprocessor.json`` and loading a checkpoint needs no dataset.
    """
    if not config.depth_features:
        return []
    from lerobot_curveflow.pointcloud.calibration import robot_camera_hint
    from lerobot_curveflow.pointcloud.processor import (
        DATASET_POINTCLOUD_META,
        depth_to_points_step_from_dataset_meta,
    )

    meta = getattr(config, "_runtime_dataset_meta", None)
    step = (
        depth_to_points_step_from_dataset_meta(meta, num_points=config.num_points)
        if meta is not None
        else None
    )
    if step is None:
        root = getattr(meta, "root", meta)
        raise ValueError(
            f"The inputs {sorted(config.depth_features)} are depth images, but no camera parameters were found"
            + (f" in the dataset at {root}" if meta is not None else " (no dataset was given)")
            + ": give the camera's intrinsics, its camera-to-base pose and the workspace once with "
            f"`curveflow-camera --root {root if meta is not None else '<dataset root>'} --fx .. --fy .. --cx .. "
            "--cy .. [--xyz x y z --quaternion-xyzw qx qy qz qw] [--crop-min ..  --crop-max ..]` (README, "
            f"'Your own robot'); this package's collectors write them ('{DATASET_POINTCLOUD_META}')"
            + (robot_camera_hint(root) if meta is not None else "")
            + "."
        )
    missing = sorted(set(config.depth_features) - set(step.camera_keys))
    if missing:
        raise ValueError(
            f"Depth inputs {missing} have no camera in '{DATASET_POINTCLOUD_META}' ({step.camera_keys})."
        )
    return [step]
