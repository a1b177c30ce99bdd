"""CurveFlowPolicy: the LeRobot policy that joins the canonical encoder and the curved flow head.

Data flow for one observation window (paper Fig. 1):

1. ``CurveFlowEncoder`` (``geometry/encoder.py``): points (B, m, N, 3) and state (B, m, S) in the base
   frame -> the window's canonical frame ``T_t`` (a ``CanonicalFrame``, eqs. 11-12) and an invariant
   condition c (B, C) from the point backbone and the canonical state (eq. 13).
2. Actions (B, H, A) are mapped into that frame by ``frame.to_canonical`` (eq. 13; position slices then
   divided by ``position_scale``), where ``CurveFlowHead`` (``flow/head.py``) learns them (eqs. 20-25).
3. At inference the head samples a canonical chunk from noise (t = 1 -> 0) and ``frame.from_canonical``
   maps it back to the base frame, which makes the whole policy equivariant under the frame's group (eq. 5).
"""

from __future__ import annotations

import copy
import logging
from collections import deque
from pathlib import Path

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor, nn

from lerobot_curveflow import hub
from lerobot_curveflow.configuration_curveflow import (
    OBS_HOLD_STATE,
    OBS_HOLD_ZERO,
    STATE_NONFINITE_KEY,
    CurveFlowConfig,
)
from lerobot_curveflow.constants import OBS_POINTS
from lerobot_curveflow.data.layouts import resolve_layouts
from lerobot_curveflow.flow.head import CurveFlowHead
from lerobot_curveflow.geometry.encoder import CurveFlowEncoder
from lerobot_curveflow.geometry.layout import parse_layout, resolve_hold_action
from lerobot_curveflow.pointcloud.processor import POINTS_EMPTY_KEY, EmptyViewError
from lerobot_curveflow.validation import NonFiniteError, check_all_finite, check_finite

logger = logging.getLogger(__name__)


# What each of the preprocessor's marks of an unusable live frame means, and what to check.
_MARKS = {
    POINTS_EMPTY_KEY: (
        "no point inside the crop box",
        "the camera (covered, unplugged, pointed away) and the crop box of the 'curveflow_depth_to_points' "
        "step (policy_preprocessor.json)",
    ),
    STATE_NONFINITE_KEY: (f"a non-finite '{OBS_STATE}'", "the robot's (or the simulator's) state feedback"),
}


def _mark_rows(batch: dict[str, Tensor], key: str) -> Tensor | None:
    """(B,) bool on the CPU: which samples the preprocessor marked under ``key`` (None: no such mark)."""
    mark = batch.get(key)
    if mark is None:
        return None
    mark = torch.as_tensor(mark, dtype=torch.bool).cpu()
    return mark.reshape(mark.shape[0], -1).any(dim=1) if mark.ndim > 1 else mark.reshape(-1)


def _unusable_rows(batch: dict[str, Tensor]) -> tuple[Tensor | None, dict[str, Tensor]]:
    """(B,) bool on the CPU: which live frames the preprocessor marked as unusable (an empty view or a
    non-finite state; None: no marks), and each mark key that marked a row, with its (B,) rows."""
    marks = {key: rows for key in _MARKS if (rows := _mark_rows(batch, key)) is not None}
    if not marks:
        return None, {}
    unusable = torch.stack(list(marks.values())).any(dim=0)
    if POINTS_EMPTY_KEY in marks and STATE_NONFINITE_KEY in marks:
        # A non-finite state also empties the cloud when the self filter cannot place the arm: the state is
        # the cause, not the camera.
        marks[POINTS_EMPTY_KEY] = marks[POINTS_EMPTY_KEY] & ~marks[STATE_NONFINITE_KEY]
    return unusable, {key: rows for key, rows in marks.items() if bool(rows.any())}


def _describe(marked: dict[str, Tensor]) -> str:
    """``marked`` (mark key -> (B,) rows) in words: what marked which rows."""
    return " and ".join(
        f"{_MARKS[key][0]} (row(s) {torch.nonzero(rows).flatten().tolist()})" for key, rows in marked.items()
    )


def _encoder_from_config(config: CurveFlowConfig, *, state_dim: int) -> CurveFlowEncoder:
    """The encoder ``config`` describes, for a state of size ``state_dim``.

    The config's ``state_layout`` must be set (``data/layouts.resolve_layouts`` fills it from a dataset).
    """
    if config.state_layout is None:
        raise ValueError(
            "config.state_layout is None: give --policy.state_layout or build the policy with its dataset "
            "(lerobot_curveflow.data.layouts.resolve_layouts takes it from the dataset's metadata)"
        )
    return CurveFlowEncoder(
        n_obs_steps=config.n_obs_steps,
        state_dim=state_dim,
        state_layout=config.state_layout,
        encoder_type=config.encoder_type,
        use_temporal=config.use_temporal,
        use_canonical=config.use_canonical,
        canonical_group=config.canonical_group,
        canonical_origin=config.canonical_origin,
        canonical_network=config.canonical_network,
        canonical_window=config.canonical_window,
        canonical_num_points=config.canonical_num_points,
        position_scale=config.position_scale,
        scalar_dim=config.encoder_scalar_dim,
        vector_dim=config.encoder_vector_dim,
        num_layers=config.encoder_num_layers,
        num_heads=config.encoder_num_heads,
        k_neighbors=config.encoder_k_neighbors,
        k_temporal=config.encoder_k_temporal,
        num_rbf=config.encoder_num_rbf,
        rbf_cutoff=config.encoder_rbf_cutoff,
        feature_attention=config.encoder_feature_attention,
        temporal_consensus=config.encoder_temporal_consensus,
        point_coords=config.encoder_point_coords,
        canonical_channels=config.canonical_channels,
        canonical_layers=config.canonical_layers,
        dp3_channels=tuple(config.dp3_channels),
        dp3_out_channels=config.dp3_out_channels,
    )


def _head_from_config(config: CurveFlowConfig, *, action_dim: int, cond_dim: int) -> CurveFlowHead:
    """The head ``config`` describes, for actions of size ``action_dim`` and a condition of size
    ``cond_dim`` (the encoder's ``out_dim``)."""
    return CurveFlowHead(
        action_dim=action_dim,
        horizon=config.horizon,
        cond_dim=cond_dim,
        schedule=config.flow_schedule,
        curvature_weight=config.curvature_weight,
        curvature_grid_size=config.curvature_grid_size,
        curvature_method=config.curvature_method,
        time_sampling=config.time_sampling,
        num_inference_steps=config.num_inference_steps,
        solver=config.solver,
        time_grid=config.inference_time_grid,
        down_dims=tuple(config.down_dims),
        kernel_size=config.kernel_size,
        n_groups=config.n_groups,
        time_embed_dim=config.time_embed_dim,
        objective=config.head_objective,
        mean_fraction=config.mean_fraction,
        loss_power=config.loss_power,
        shortcut_levels=config.shortcut_levels,
        inference_dtype=config.inference_dtype,
        inference_graph=config.inference_graph,
        time_scale=config.time_scale,
        degree=config.schedule_degree,
        max_warp=config.schedule_max_warp,
        init_std=config.schedule_init_std,
    )


class CurveFlowModel(nn.Module):
    """Encoder + flow head, operating in the canonical frame. Everything here is differentiable."""

    def __init__(self, config: CurveFlowConfig, *, state_dim: int, action_dim: int):
        super().__init__()
        self.config = config
        self.action_slices = parse_layout(config.action_layout, size=action_dim, name="action_layout")
        self.encoder = _encoder_from_config(config, state_dim=state_dim)
        self.head = _head_from_config(config, action_dim=action_dim, cond_dim=self.encoder.out_dim)

    def compute_loss(
        self,
        points: Tensor,
        state: Tensor,
        actions: Tensor,
        *,
        generator: torch.Generator | None = None,
        reduction: str = "mean",
    ):
        enc = self.encoder(points, state)
        actions_cn = enc.frame.to_canonical(actions, self.action_slices)
        return self.head.compute_loss(actions_cn, enc.cond, generator=generator, reduction=reduction)

    @torch.no_grad()
    def generate_actions(
        self,
        points: Tensor,
        state: Tensor,
        *,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
    ) -> Tensor:
        enc = self.encoder(points, state)
        actions_cn = self.head.sample(enc.cond, generator=generator, noise=noise)
        return enc.frame.from_canonical(actions_cn, self.action_slices)


class CurveFlowPolicy(PreTrainedPolicy):
    """CurveFlow (curvature-guided flow matching on SE(3)-canonical point clouds) for LeRobot."""

    config_class = CurveFlowConfig
    name = "curveflow"

    def __init__(self, config: CurveFlowConfig, **kwargs):
        """``kwargs`` takes what ``make_policy`` passes (``dataset_stats``, ``dataset_meta``); the
        normalisation statistics live in the processors, so they are not needed here. ``dataset_meta``
        (or ``config._runtime_dataset_meta``) gives the layouts the config leaves None (``resolve_layouts``)."""
        super().__init__(config)
        resolve_layouts(config, kwargs.get("dataset_meta"))  # the dataset's where the config gives none
        config.validate_features()
        self.config = config
        state_dim = int(config.input_features[OBS_STATE].shape[-1])
        action_dim = int(config.output_features[ACTION].shape[-1])
        self.model = CurveFlowModel(config, state_dim=state_dim, action_dim=action_dim)
        self._hold_mode = resolve_hold_action(
            config.hold_action,
            state_layout=config.state_layout,
            action_layout=config.action_layout,
            state_dim=state_dim,
            action_dim=action_dim,
        )
        if config.depth_features and self._hold_mode is None:
            logger.warning(
                "curveflow: the layouts (action %s, state %s) do not say how to hold the robot, so a live "
                "frame without a view (or with a NaN or inf state) will stop the run at once; set "
                "--policy.hold_action (zero | pose)",
                list(config.action_layout),
                list(config.state_layout),
            )
        if config.use_ema:
            self.ema_model = copy.deepcopy(self.model).requires_grad_(False)
            self.register_buffer("ema_num_updates", torch.zeros((), dtype=torch.long))
        else:
            self.ema_model = None
        # The training noise and times come from the policy's own generator, whose state is a buffer saved
        # with every checkpoint: `lerobot-train --resume` then draws exactly what an uninterrupted run
        # draws, whatever else consumes the global RNG around the restart (e.g. a new DataLoader iterator).
        seed = int(torch.randint(0, 2**62, (1,)).item())
        self.register_buffer("train_rng_state", torch.Generator().manual_seed(seed).get_state())
        self._dataset_info = _dataset_info(kwargs.get("dataset_meta"))
        self._queues: dict[str, deque] = {}
        self.reset()

    # --- LeRobot API ----------------------------------------------------------------------------
    def get_optim_params(self) -> dict:
        return self.model.parameters()

    def reset(self) -> None:
        """Clear the observation and action queues; call on ``env.reset()``."""
        self._queues = {
            OBS_POINTS: deque(maxlen=self.config.n_obs_steps),
            OBS_STATE: deque(maxlen=self.config.n_obs_steps),
            ACTION: deque(maxlen=self.config.n_action_steps),
        }
        self._empty_streak: Tensor | None = None  # (B,) consecutive unusable live frames
        self._streak_marks: Tensor | None = None  # (B, len(_MARKS)) the marks seen in each row's streak
        self._last_action: Tensor | None = None  # (B, A) the last action returned (hold_action="pose")

    def _inputs(self, batch: dict[str, Tensor], *, check_values: bool = True) -> tuple[Tensor, Tensor]:
        """Points (B, m, N, 3) and state (B, m, S) from a batch; errors name the key.

        ``check_values=False`` skips the finite check, for windows of frames ``select_action`` has checked.
        """
        for key in (OBS_POINTS, OBS_STATE):
            if key not in batch:
                raise KeyError(
                    f"CurveFlow needs '{key}' in the batch; found {sorted(batch)}. Depth inputs are turned into "
                    f"'{OBS_POINTS}' by the policy's preprocessor: run the batch through it first."
                )
        points, state = batch[OBS_POINTS], batch[OBS_STATE]
        m = self.config.n_obs_steps
        if m == 1 and points.ndim == 3:  # (B, N, 3) without a window dim
            points = points.unsqueeze(1)
            state = state.unsqueeze(1) if state.ndim == 2 else state
        if points.ndim != 4 or points.shape[-1] != 3 or points.shape[1] != m:
            raise ValueError(
                f"'{OBS_POINTS}' must have shape (B, {m}, N, 3) (n_obs_steps={m}); got {tuple(points.shape)}."
            )
        if points.shape[2] == 0:
            raise ValueError(f"'{OBS_POINTS}' is an empty point cloud (shape {tuple(points.shape)}).")
        if points.shape[2] != self.config.num_points:
            raise ValueError(
                f"'{OBS_POINTS}' has {points.shape[2]} points but the policy was built for "
                f"num_points={self.config.num_points}: run the batch through the policy's preprocessor "
                f"(it resamples), or set --policy.num_points / --env.num_points to match."
            )
        if state.ndim != 3 or state.shape[:2] != points.shape[:2]:
            raise ValueError(
                f"'{OBS_STATE}' must have shape (B, {m}, S) matching '{OBS_POINTS}' {tuple(points.shape)}; "
                f"got {tuple(state.shape)}."
            )
        if check_values:
            check_finite(points, OBS_POINTS)
            check_finite(state, OBS_STATE)
        # numpy and gym hand out float64: compute in the policy's own dtype (float32 unless converted).
        dtype = self._dtype()
        return points.to(dtype), state.to(dtype)

    def _dtype(self) -> torch.dtype:
        return next(self.model.parameters()).dtype

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """Training loss (eq. 25) and a dict of plain floats (flow loss, curvature loss)."""
        empty = _mark_rows(batch, POINTS_EMPTY_KEY)
        if empty is not None and bool(empty.any()):
            raise ValueError(
                f"'{POINTS_EMPTY_KEY}': sample(s) {torch.nonzero(empty).flatten().tolist()} of the batch have no "
                "valid point after depth range and crop; training data must not hold empty views (the "
                "collectors never write one): check the dataset's depth and the crop box."
            )
        points, state = self._inputs(batch, check_values=False)
        if ACTION not in batch:
            raise KeyError(f"Training needs '{ACTION}' in the batch; found {sorted(batch)}.")
        actions = batch[ACTION]
        if actions.ndim != 3 or actions.shape[1] != self.config.horizon:
            raise ValueError(
                f"'{ACTION}' must have shape (B, horizon={self.config.horizon}, A); got {tuple(actions.shape)}."
            )
        # One host sync for the batch (the preprocessor checked it on the CPU; forward can be called directly).
        check_all_finite({OBS_POINTS: points, OBS_STATE: state, ACTION: actions})
        actions = actions.to(self._dtype())
        generator = torch.Generator()
        generator.set_state(self.train_rng_state.cpu())
        draw = generator
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            # DDP broadcasts buffers from rank 0, so every rank holds the same state: give each rank
            # its own stream derived from it (still exact on resume).
            base = int(torch.randint(0, 2**62, (1,), generator=generator).item())
            draw = torch.Generator().manual_seed(base + torch.distributed.get_rank())
        loss, parts = self.model.compute_loss(points, state, actions, generator=draw, reduction=reduction)
        self.train_rng_state.copy_(generator.get_state())
        info = {k: float(v.detach().mean()) for k, v in parts.items()}
        return loss, info

    def _inference_model(self) -> CurveFlowModel:
        return self.ema_model if self.ema_model is not None else self.model

    @torch.no_grad()
    def predict_action_chunk(
        self,
        batch: dict[str, Tensor],
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """A chunk (B, horizon, A) of (normalised) base-frame actions for a batch of observation windows.

        Uses the queues when ``select_action`` filled them, else the batch itself ((B, m, ...) windows).
        """
        queues_populated = len(self._queues[OBS_POINTS]) > 0
        if queues_populated:
            batch = {k: torch.stack(list(self._queues[k]), dim=1) for k in (OBS_POINTS, OBS_STATE)}
        points, state = self._inputs(batch, check_values=not queues_populated)
        if noise is not None:
            check_finite(noise, "noise")
        return self._inference_model().generate_actions(points, state, generator=generator, noise=noise)

    @torch.no_grad()
    def select_action(
        self,
        batch: dict[str, Tensor],
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """One action (B, A): keeps ``n_obs_steps`` observations and executes ``n_action_steps`` of each chunk.

        As in Diffusion Policy, the chunk starts at the oldest observation of the window, so the executed
        actions are ``chunk[:, m - 1 : m - 1 + n_action_steps]``.
        """
        batch = {k: v for k, v in batch.items() if k != ACTION}
        for key in (OBS_POINTS, OBS_STATE):
            if key not in batch:
                raise KeyError(f"select_action needs '{key}'; found {sorted(batch)}.")
            check_finite(batch[key], key)  # each frame as it arrives (the queued windows are not rechecked)
        empty, marked = _unusable_rows(batch)
        if empty is not None:
            if STATE_NONFINITE_KEY in marked and self._last_action is None:
                raise NonFiniteError(
                    f"'{OBS_STATE}' is not finite in row(s) "
                    f"{torch.nonzero(marked[STATE_NONFINITE_KEY]).flatten().tolist()} of the first frame "
                    "since policy.reset(), so this episode has no finite state yet to hold with; check the "
                    "robot's (or the simulator's) state feedback"
                )
            # a streak ended: the window restarts from this frame
            if self._count_empty_views(empty, marked=marked):
                for key in (OBS_POINTS, OBS_STATE):
                    self._queues[key].clear()
            if bool(empty.any()):
                action = self._hold(batch, empty, noise=noise, generator=generator)
                self._last_action = action.clone()
                return action
        self._queues = populate_queues(self._queues, batch)
        if len(self._queues[ACTION]) == 0:
            chunk = self.predict_action_chunk(batch, noise=noise, generator=generator)
            start = self.config.n_obs_steps - 1
            self._queues[ACTION].extend(chunk[:, start : start + self.config.n_action_steps].transpose(0, 1))
        action = self._queues[ACTION].popleft()
        if empty is not None:  # marked live frames (the preprocessor's): holding needs the last action
            self._last_action = action.clone()
        return action

    def _count_empty_views(self, empty: Tensor, *, marked: dict[str, Tensor]) -> bool:
        """Streaks of (B,) ``empty`` (unusable) frames per row: log when one starts or ends; raise at
        max_empty_frames. ``marked``: which mark keys marked which rows of this frame (``_unusable_rows``).

        Returns whether a streak ended with this frame.
        """
        empty = empty.cpu()
        streak, seen = self._empty_streak, self._streak_marks
        if streak is None or streak.shape != empty.shape:
            streak = torch.zeros(empty.shape, dtype=torch.long)
            seen = torch.zeros(*empty.shape, len(_MARKS), dtype=torch.bool)
        now = torch.stack([marked.get(k, torch.zeros_like(empty)) for k in _MARKS], dim=1)
        self._streak_marks = torch.where(empty[:, None], seen | now, torch.zeros_like(seen))
        ended = (streak > 0) & ~empty
        if bool(ended.any()):
            logger.info("curveflow: usable frames again after %s unusable frame(s)", streak[ended].tolist())
        started = empty & (streak == 0)
        streak = torch.where(empty, streak + 1, torch.zeros_like(streak))
        self._empty_streak = streak
        limit = self.config.max_empty_frames
        if bool(started.any()) and limit > 1 and self._hold_mode is not None:
            logger.warning(
                "curveflow: %s: the policy holds there (hold action '%s') until a usable frame returns, and "
                "stops when %d frames in a row have been unusable (--policy.max_empty_frames)",
                _describe({k: rows & started for k, rows in marked.items() if bool((rows & started).any())}),
                self._hold_mode,
                limit,
            )
        over = streak >= max(limit, 1)
        if bool(over.any()):
            keys = [k for i, k in enumerate(_MARKS) if bool(self._streak_marks[over, i].any())]
            raise EmptyViewError(
                f"{int(streak.max())} consecutive unusable live frame(s) in row(s) "
                f"{torch.nonzero(over).flatten().tolist()} (max_empty_frames={limit}; marked by "
                f"{', '.join(repr(k) for k in keys)}); stopping. Check {' and '.join(_MARKS[k][1] for k in keys)}."
            )
        return bool(ended.any())

    def _hold_actions(self, batch: dict[str, Tensor], empty: Tensor) -> Tensor:
        """The normalised hold action (B, A) of each row (``config.hold_action``, resolved from the layouts).

        "zero": the preprocessor's normalised 0. "pose": the preprocessor's state values (the measured
        pose), with the scalar slices (gripper) taken from the row's last action when there is one.
        """
        rows = torch.nonzero(empty).flatten().tolist()
        if self._hold_mode is None:
            marked = _unusable_rows(batch)[1]
            raise EmptyViewError(
                f"frame(s) {rows} cannot be used ({_describe(marked) or 'marked unusable'}) and the policy "
                f"cannot tell how to hold this robot from its layouts (action {list(self.config.action_layout)}, "
                f"state {list(self.config.state_layout)}); stopping. Set --policy.hold_action=zero (delta "
                "actions) or pose (absolute targets)."
            )
        needed = OBS_HOLD_ZERO if self._hold_mode == "zero" else OBS_HOLD_STATE
        if needed not in batch:
            raise EmptyViewError(
                f"frame(s) {rows} are marked unusable but '{needed}' is missing: run the batch "
                "through the policy's preprocessor."
            )
        hold = batch[needed]
        last = self._last_action
        if self._hold_mode == "pose" and last is not None and last.shape == hold.shape:
            hold = hold.clone()
            for part in self.model.action_slices:
                if part.kind == "scalar":
                    hold[:, part.start : part.stop] = last[:, part.start : part.stop].to(hold)
        return hold

    def _hold(
        self,
        batch: dict[str, Tensor],
        empty: Tensor,
        *,
        noise: Tensor | None,
        generator: torch.Generator | None,
    ) -> Tensor:
        """An action (B, A) for a batch in which the (B,) ``empty`` frames are unusable (no point in the crop,
        or a non-finite state).

        Those rows get their hold action (no motion built from a frame that was not seen). If every row is
        unusable the observation window keeps the last real frames; otherwise the others act on a fresh
        chunk (their window takes this frame, in which the preprocessor filled empty clouds with the row's
        last valid cloud and a non-finite state with its last finite one). The action queue is cleared
        either way, so the next frame replans.
        """
        hold = self._hold_actions(batch, empty)
        self._queues[ACTION].clear()
        if bool(empty.all()):
            return hold
        self._queues = populate_queues(self._queues, batch)
        chunk = self.predict_action_chunk(batch, noise=noise, generator=generator)
        action = chunk[:, self.config.n_obs_steps - 1]
        return torch.where(empty[:, None].to(action.device), hold.to(action), action)

    @torch.no_grad()
    def update(self) -> None:
        """EMA of the weights, called by lerobot-train after every optimiser step.

        decay_n = ema_decay * min(1, n / ema_warmup_steps): the average follows the model at first and reaches
        the configured decay after ``ema_warmup_steps`` updates, whatever the run's length.
        """
        if self.ema_model is None:
            return
        n = int(self.ema_num_updates.item())
        decay = self.config.ema_decay * min(1.0, n / max(1, self.config.ema_warmup_steps))
        for ema_p, p in zip(self.ema_model.parameters(), self.model.parameters(), strict=True):
            ema_p.lerp_(p.detach(), 1.0 - decay)
        for ema_b, b in zip(self.ema_model.buffers(), self.model.buffers(), strict=True):
            ema_b.copy_(b)
        self.ema_num_updates += 1

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.model.parameters())

    # --- checkpoints and the Hub ------------------------------------------------------------------
    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        """Weights and config as LeRobot saves them, plus a local model card (``README.md``, no Hub call)."""
        super()._save_pretrained(save_directory, state_dict=state_dict)
        hub.write_model_card(save_directory, dataset=self._dataset_info)

    def push_model_to_hub(self, cfg, peft_model=None, state_dict=None, dataset_meta=None):
        """lerobot-train's push at the end of training, through ``hub.push_checkpoint``.

        lerobot-train has saved the last checkpoint before it calls this; offline, this raises a clear error
        that names that checkpoint and the command to push it later, and leaves it untouched.
        """
        if peft_model is not None:
            raise NotImplementedError("CurveFlow does not support PEFT adapters.")
        directory = Path(cfg.output_dir) / "checkpoints" / "last" / "pretrained_model"
        if not directory.is_dir():  # trained with --save_checkpoint=false: save the weights locally first
            directory = Path(cfg.output_dir) / "pretrained_model"
            self.save_pretrained(directory, state_dict=state_dict)
        if dataset_meta is not None:
            hub.write_model_card(directory, dataset=_dataset_info(dataset_meta))
        hub.push_checkpoint(directory, self.config.repo_id, private=self.config.private)


def _dataset_info(meta) -> dict | None:
    """What the model card says about the training data, from LeRobot's dataset metadata."""
    if meta is None:
        return None
    return {
        "repo_id": getattr(meta, "repo_id", None),
        "episodes": getattr(meta, "total_episodes", None),
        "frames": getattr(meta, "total_frames", None),
        "fps": getattr(meta, "fps", None),
    }
