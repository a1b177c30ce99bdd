"""Configuration of the CurveFlow policy (``--policy.type=curveflow``).

Every ablation of the paper is a field of this one config, so it is a flag of the same command:
``--policy.flow_schedule=linear`` (rectified flow instead of the curved path), ``--policy.curvature_weight=0``
(curved path without the regulariser of eq. 23), ``--policy.use_temporal=false`` (the transformer's per-frame
layers only; with the DP3-style encoder one frame is ``--policy.n_obs_steps=1 --policy.drop_n_last_frames=8``),
``--policy.use_canonical=false`` (no rotation: a translation to the frame's origin),
``--policy.canonical_group=se3`` / ``--policy.canonical_origin=centroid`` (the paper's frame),
``--policy.encoder_type=equivariant|dp3`` (the paper's transformer or a DP3-style per-point MLP + max-pool).

Where the defaults depart from the paper, and why: README, "Where this departs from the paper".
"""

import logging
from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.configs.types import FeatureType
from lerobot.optim.schedulers import CosineAnnealingWithWarmupSchedulerConfig

from lerobot_curveflow.constants import ACTION, OBS_POINTS, OBS_STATE
from lerobot_curveflow.flow.curvature import CURVATURE_METHODS
from lerobot_curveflow.flow.head import OBJECTIVES
from lerobot_curveflow.flow.lowp import INFERENCE_DTYPES, INFERENCE_GRAPHS
from lerobot_curveflow.flow.path import TIME_SAMPLINGS
from lerobot_curveflow.flow.schedule import SCHEDULES
from lerobot_curveflow.flow.shortcut import MAX_LEVELS
from lerobot_curveflow.flow.solver import EVALUATIONS_PER_STEP
from lerobot_curveflow.geometry.canonical import CANONICAL_GROUPS
from lerobot_curveflow.geometry.encoder import (
    CANONICAL_ORIGINS,
    ENCODER_TYPES,
    FRAME_NETWORKS,
    TEMPORAL_NEEDS_TRANSFORMER,
)
from lerobot_curveflow.geometry.layout import HOLD_ACTIONS, resolve_hold_action
from lerobot_curveflow.optim import FusedAdamWConfig
from lerobot_curveflow.validation import is_int

logger = logging.getLogger(__name__)

__all__ = [
    "ACTION",
    "OBS_HOLD_STATE",
    "OBS_HOLD_ZERO",
    "OBS_POINTS",
    "OBS_STATE",
    "STATE_NONFINITE_KEY",
    "CurveFlowConfig",
]

# (B, A): normalised candidate hold actions, added by the preprocessor to batches with an unusable live frame
# (no point in the crop box, or a non-finite state).
OBS_HOLD_ZERO = "observation.hold_zero"
OBS_HOLD_STATE = "observation.hold_state"
# (B,) bool: which live frames had a NaN or inf state (the preprocessor put the row's last finite state in).
STATE_NONFINITE_KEY = "observation.state_nonfinite"


@PreTrainedConfig.register_subclass("curveflow")
@dataclass
class CurveFlowConfig(PreTrainedConfig):
    """CurveFlow: curvature-guided flow matching on SE(3)-canonical point clouds.

    Inputs: ``observation.points`` (N, 3) in the robot base frame, or depth images that the
    ``curveflow_depth_to_points`` preprocessor step turns into it, and ``observation.state``.
    Output: ``action``.

    Args:
        n_obs_steps: observation window m (paper: 2).
        drop_n_last_frames: frames at the end of each episode that training does not start a sample at
            (7 = horizon - 8 - n_obs_steps + 1 at n_obs_steps 2, Diffusion Policy's rule for 8 executed
            actions; it only decides which samples training sees, so it stays at 7 with n_action_steps 4).
        normalization_mapping: LeRobot's normalizer modes; all IDENTITY, because the rotation-commuting
            ``curveflow_normalizer`` step does the normalisation (``processor_curveflow.py``).
        num_points: N, points per cloud (the preprocessor resamples clouds of another size to it).
        horizon: length of the predicted action chunk (paper and DP3: 16).
        n_action_steps: actions executed per chunk before the policy replans (4; Diffusion Policy and DP3
            use 8). An evaluation-time setting: the same checkpoints of Push, evaluated with 4 instead of 8,
            went from 82-88% to 94-98% (results/README.md, "Actions executed per chunk"); the price is one chunk
            every 4 control steps instead of 8. A checkpoint keeps the value it was saved with: those trained
            before this default replan every 8 unless given ``--policy.n_action_steps=4``.
        state_layout / action_layout: how each slice of the state / action transforms under SE(3):
            "position:3", "vector:3", "rotation6d:6" or "scalar:K" (see ``geometry/layout.py``). Default
            None: the training dataset's (``meta/curveflow_pointcloud.json``, written by this package's
            collectors from the robot's schema, ``envs/fetch_schema.py``, ``robots/kinova_gen3/schema.py``).
            A layout given that differs from the dataset's is an error naming both; a dataset without
            layouts (other sources, older collectors) needs them given. Resolved by
            ``data.layouts.resolve_layouts`` and saved with the checkpoint.
        joint_space: the preset for arms whose state and actions are joint positions (SO-100/101, Koch, OMX):
            scalar layouts where neither the flag nor the dataset gives one (``data.layouts``), no rotation
            (``use_canonical=False``), the frame's origin at the points' own origin (``canonical_origin=
            "base"``: the robot base, or the camera without an extrinsic) and, for ``hold_action="auto"``,
            ``"pose"`` (a frame without a view repeats the last joint targets). Nothing in a joint action turns with
            the scene, so a frame that turned the points would hide from the policy where the object is, which
            its joint targets depend on; a frame that moved with the gripper would need the gripper's position,
            which a joint state does not give.
        position_scale: metres per unit once canonical (points and position slices are divided by it
            after centring; a scalar, so it commutes with rotations).
        use_canonical: map everything into the canonical frame (False: identity rotation at the same
            origin, translation-equivariant only).
        canonical_group: "so2" (default: yaw about gravity, the symmetry of a fixed-base arm on a table;
            up stays up, which Push and PickAndPlace need) or "se3" (the paper's full rotation).
        canonical_origin: "state" (default: the first position slice of the latest state, the gripper on
            Fetch and Kinova: exact and equivariant) or "centroid" (the paper's eq. 12; on Fetch the centroid
            is dominated by the arm and drifts 13-16 cm per episode).
        canonical_network / canonical_window / canonical_num_points: the frame network ("pointnet": per-point
            VN layers, cheap; "dgcnn": VN edge convolutions; "state": no network, the yaw of the direction
            from the state's first to its second position slice, Fetch: gripper -> goal, or with one position
            slice the yaw of the state's first rotation6d slice, Kinova: the tool's; so2 only), whether every
            frame of the window defines the
            frame (default: the latest frame, steadier on Fetch: README), and how many points of each cloud
            it sees (every (N // k)-th by distance from the origin: an equivariant, order-free subsample;
            default None: all).
        encoder_type: "dp3" (default: per-point MLP + max-pool per frame on the canonical points) or
            "equivariant" (the paper's spatio-temporal transformer, eqs. 14-19). Both are exactly equivariant
            through the frame. The default is the one that learned more per minute of CPU training in the
            side-by-side measurement of results/README.md (its step is several times cheaper).
        encoder_point_coords: the transformer's scalar channel also gets the canonical coordinates, so that
            where the block is relative to gripper and goal survives pooling.
        use_temporal: the transformer's temporal layers across the window (False: per-frame layers only).
            Only ``encoder_type="equivariant"`` has them: the DP3-style encoder sees the window by concatenating
            its frames' features, so False with it is an error (its one-frame counterpart is n_obs_steps=1).
        encoder_scalar_dim / encoder_vector_dim: scalar and vector (VN) channels of the transformer.
        encoder_num_layers / encoder_num_heads: its depth and attention heads.
        encoder_k_neighbors / encoder_k_temporal: kNN graph sizes within a frame and across frames (the
            first is also the ``"dgcnn"`` canonicaliser's k).
        encoder_num_rbf / encoder_rbf_cutoff: radial basis of the edge lengths (cutoff in canonical units,
            metres / position_scale).
        encoder_feature_attention: the transformer's attention logits also get a query-key term on the
            invariant scalars (False: the distance kernel and, across frames, the frame offset only).
        encoder_temporal_consensus: the temporal branch aggregates the neighbours' raw features and moves
            each point towards them (A (aggregate - own)) instead of attending over projected values
            (``geometry/transformer.py``).
        canonical_channels / canonical_layers: width and depth of the canonicaliser's VN network.
        dp3_channels / dp3_out_channels: the DP3-style encoder's per-point MLP widths and output size.
        flow_schedule: "curved" (learnable a(t), b(t), eq. 20-21) or "linear" (rectified flow, eq. 6).
        schedule_degree / schedule_max_warp / schedule_init_std: the curved schedule's Bernstein degree K
            (>= 2), the bound s_max in (0, 0.5) on its warp |g(t) - t|, and the std of a random start of its
            logits (0: start at the linear path); see ``flow/schedule.py``.
        curvature_weight: lambda of eq. 23/25.
        curvature_grid_size / curvature_method: eq. 23 on the grid t_i = i / G; a', a'', b', b'' by
            "finite_difference" (the paper) or "analytic" (the schedule's exact derivatives); see
            ``flow/curvature.py``.
        time_sampling: training times t: "uniform", "stratified" or "logit_normal" (``flow/path.py``).
        num_inference_steps / solver: the ODE sampler (NFE and method).
        inference_time_grid: the sampler's step boundaries 1 = t_0 > t_1 > ... > t_K = 0, K =
            num_inference_steps (velocity head, Euler), e.g. fitted to that NFE by ``curveflow-fit-grid``
            (``sampler_grid.py``, ``flow/time_grid.py``); None (default): the uniform grid. Sampling with another
            NFE needs ``--policy.inference_time_grid=null``.
        head_objective: "velocity" (eq. 24, the paper) or "mean_velocity" (the network learns the average
            velocity over [r, t], MeanFlow, ``flow/meanflow.py``: sample with num_inference_steps 1 or 2;
            the schedule and eq. 23 compose with it) or "shortcut" (the same average-velocity network trained
            by the self-consistency of jumps of length 2^-k, Frans et al. 2024, ``flow/shortcut.py``: two
            forward passes instead of a JVP; sample with num_inference_steps 1, 2, 4, ...).
        mean_fraction: share of each batch with r < t (head_objective="mean_velocity" or "shortcut").
        shortcut_levels: the shortcut head's jump lengths 1, 1/2, ..., 2^-(shortcut_levels - 1); the shortest
            learns from two Euler steps of the instantaneous velocity.
        loss_power: adaptive loss weight p (MeanFlow): each sample's squared error is divided by
            sg(error + 1e-3) ** p; p = 0.5 behaves like the error's norm, p = 1 like its log (robust to the
            noisy JVP target); 0 (default) is the plain squared error of eq. 24 (``flow/meanflow.py``). The
            logged flow_loss is always the unweighted eq. 24.
        time_scale: t in [0, 1] is multiplied by this before the U-Net's sinusoidal features (100: DP's
            integer-like timesteps; a smaller value makes the network smoother in t, which the mean-velocity
            head differentiates).
        inference_dtype: "float32" (default) or "bfloat16": the sampler's solver steps run a cached bfloat16
            copy of the U-Net with its convolutions as matrix products (``flow/lowp.py``; on CPUs with
            bfloat16 GEMMs it cut the full-size chunk 1.5-1.9x in most cells measured, and is mostly slower
            at the main job's widths: results/README.md). FiLM terms are computed in float32 and rounded to
            bfloat16; the ODE state stays float32; training is unaffected.
        inference_graph: "eager" (default) or "traced": on CPU the sampler's solver steps run a TorchScript
            graph of a copy of the U-Net with its convolutions as matrix products, traced at the first chunk
            of each batch size (``flow/lowp.py``; the same numbers to float rounding in fewer interpreter
            calls: results/README.md, chunk latency; the copy is a second set of the U-Net's weights); on
            other devices, and in training mode, the modules as they are.
        down_dims / kernel_size / n_groups / time_embed_dim: the conditional 1-D U-Net of the head
            (``flow/unet.py``; horizon must be a multiple of 2 ** (len(down_dims) - 1)).
        scalar_norm_eps: smallest half-range of a scalar slice's min-max map (a scalar that barely moves
            stays nearly constant instead of being stretched to [-1, 1]).
        optimizer_lr / optimizer_betas / optimizer_eps / optimizer_weight_decay / optimizer_grad_clip_norm:
            the AdamW preset (Diffusion Policy / DP3 values).
        optimizer_fused: on CPU, AdamW's fused kernel (``optim.py``): the same update in one pass instead of a
            Python loop over the parameters (~10 ms of the main job's step on 2 cores); false, or another
            device: PyTorch's default. The switch for the preset (``--optimizer.type`` is replaced by the
            preset unless ``--use_policy_training_preset=false``); fixed for a run, ``--resume`` keeps it.
        use_ema: keep an EMA of the weights and sample with it.
        scheduler_warmup_steps: linear warmup (as given, whatever --steps is), then cosine to 0.
        ema_decay / ema_warmup_steps: EMA of the weights; its decay ramps linearly to ema_decay over
            ema_warmup_steps updates.
        max_empty_frames: a live frame with no point in the crop box (depth inputs) or with a NaN or inf
            state (both marked by the preprocessor) makes ``select_action`` return ``hold_action``; this
            many in a row raise ``EmptyViewError``, which ends a rollout (0 or 1: the first one does). In
            training a marked sample is an error, and a non-finite state raises.
        hold_action: the action that holds the robot: "zero" (delta actions), "pose" (absolute targets:
            the measured pose, the gripper as last commanded) or "auto" (from the layouts;
            ``geometry.layout.resolve_hold_action``). Read at inference, so it can be set when a checkpoint
            is loaded (``--policy.hold_action``).
        input_features / output_features / device / use_amp / use_peft: LeRobot's ``PreTrainedConfig``.
        push_to_hub / repo_id / private / tags / license / pretrained_path / pretrained_revision: the same.
    """

    # Observation window and action chunk (paper Section III-A; DP3 / Canonical Policy defaults).
    n_obs_steps: int = 2
    horizon: int = 16
    n_action_steps: int = 4  # replan every 4 steps (measured; Diffusion Policy: 8)
    drop_n_last_frames: int = (
        7  # horizon - 8 - n_obs_steps + 1 at n_obs_steps 2 (Diffusion Policy, 8 executed)
    )

    # All normalisation is done by the rotation-commuting ``curveflow_normalizer`` step; LeRobot's own
    # normalizer stays in the pipeline as identity so that lerobot-train/eval overrides find it.
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )

    # Geometry (eqs. 8-13).
    num_points: int = 512
    state_layout: list[str] | None = None  # None: the training dataset's (data/layouts.py)
    action_layout: list[str] | None = None
    joint_space: bool = False  # preset: joint state and joint actions (see Args)
    use_canonical: bool = True
    canonical_group: str = "so2"  # "so2" (yaw about gravity: a fixed-base arm on a table) | "se3"
    canonical_origin: str = "state"  # "state" (first position slice of the latest state) | "centroid"
    canonical_network: str = (
        "pointnet"  # "pointnet" (per-point VN layers) | "dgcnn" (VN edge convs) | "state"
    )
    canonical_window: bool = False  # every frame of the window defines the rotation (False: the latest)
    canonical_num_points: int | None = None  # points per cloud the frame network sees (None: all)
    position_scale: float = 0.1
    max_empty_frames: int = 10
    hold_action: str = "auto"  # "auto" | "zero" | "pose"

    # Spatio-temporal encoder (eqs. 14-19) and the canonicaliser (eqs. 8-13); see geometry/encoder.py.
    encoder_type: str = "dp3"  # "dp3" | "equivariant" (see Args)
    use_temporal: bool = True
    encoder_scalar_dim: int = 32
    encoder_vector_dim: int = 8
    encoder_num_layers: int = 2
    encoder_num_heads: int = 2
    encoder_k_neighbors: int = 16
    encoder_k_temporal: int = 4
    encoder_num_rbf: int = 8
    encoder_rbf_cutoff: float = 1.0  # in canonical units (metres / position_scale)
    encoder_feature_attention: bool = True
    encoder_temporal_consensus: bool = True
    encoder_point_coords: bool = True  # canonical coordinates also enter the transformer's scalars
    canonical_channels: int = 8
    canonical_layers: int = 2
    dp3_channels: tuple[int, ...] = (64, 128, 256)
    dp3_out_channels: int = 64

    # Curvature-guided flow matching head (eqs. 20-25).
    flow_schedule: str = "curved"  # "curved" | "linear"
    schedule_degree: int = 6
    schedule_max_warp: float = 0.3
    schedule_init_std: float = 0.0
    curvature_weight: float = 0.1
    curvature_grid_size: int = 64
    curvature_method: str = "finite_difference"
    time_sampling: str = "uniform"
    num_inference_steps: int = 10
    solver: str = "euler"
    inference_time_grid: tuple[float, ...] | None = None
    head_objective: str = "velocity"  # "velocity" (eq. 24) | "mean_velocity" (MeanFlow) | "shortcut"
    mean_fraction: float = 0.25
    shortcut_levels: int = 7
    inference_dtype: str = "float32"  # "float32" | "bfloat16" (the sampler's U-Net steps; flow/lowp.py)
    inference_graph: str = "eager"  # "eager" | "traced" (the sampler's U-Net steps on CPU; flow/lowp.py)
    loss_power: float = 0.0
    time_scale: float = 100.0
    down_dims: tuple[int, ...] = (256, 512, 1024)
    kernel_size: int = 5
    n_groups: int = 8
    time_embed_dim: int = 128

    # Normalisation statistics (used only by the processor factory).
    # Smallest half-range of a scalar slice's min-max map. A scalar that moves less (Fetch Push's blocked
    # fingers jitter by < 1.2 mm) is then treated as nearly constant instead of stretched to [-1, 1].
    scalar_norm_eps: float = 1e-2

    # Training presets: AdamW + warmup/cosine (Diffusion Policy / DP3 values), EMA of the weights.
    optimizer_lr: float = 1e-4
    optimizer_betas: tuple[float, float] = (0.95, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-6
    optimizer_grad_clip_norm: float = 10.0
    optimizer_fused: bool = True
    scheduler_warmup_steps: int = 500
    use_ema: bool = True
    ema_decay: float = 0.995
    ema_warmup_steps: int = 500  # the decay ramps linearly from 0 to ema_decay over these steps

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.joint_space:
            if self.canonical_origin == "centroid":
                raise ValueError(
                    "`joint_space` puts the frame's origin at the robot base; it does not combine with "
                    "canonical_origin='centroid' (leave one of the two out)."
                )
            self.use_canonical = False
            self.canonical_origin = "base"
            if self.hold_action == "auto":
                self.hold_action = (
                    "pose"  # absolute joint targets: a frame without a view repeats the last one
                )
        choices = {
            "canonical_group": CANONICAL_GROUPS,
            "canonical_origin": CANONICAL_ORIGINS,
            "canonical_network": FRAME_NETWORKS,
            "encoder_type": ENCODER_TYPES,
            "flow_schedule": SCHEDULES,
            "curvature_method": CURVATURE_METHODS,
            "time_sampling": TIME_SAMPLINGS,
            "hold_action": HOLD_ACTIONS,
            "head_objective": OBJECTIVES,
            "inference_dtype": tuple(INFERENCE_DTYPES),
            "inference_graph": INFERENCE_GRAPHS,
            "solver": tuple(EVALUATIONS_PER_STEP),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"`{name}` must be one of {allowed}, got {getattr(self, name)!r}.")
        if self.inference_time_grid is not None:
            self._check_time_grid()
        if self.schedule_degree < 2:
            raise ValueError(f"`schedule_degree` must be >= 2, got {self.schedule_degree}.")
        levels = self.shortcut_levels
        if not is_int(levels) or (self.head_objective == "shortcut" and not 1 <= levels <= MAX_LEVELS):
            raise ValueError(f"`shortcut_levels` must be an int in [1, {MAX_LEVELS}], got {levels!r}.")
        k = self.num_inference_steps
        if not is_int(k) or k < 1:
            raise ValueError(f"`num_inference_steps` must be an int >= 1, got {k!r}.")
        if self.head_objective == "shortcut" and (k & (k - 1) or k > 2 ** (levels - 1)):
            logger.warning(
                "head_objective='shortcut' is trained on jumps 1, 1/2, ..., 2^-%d; num_inference_steps=%d "
                "samples jumps between or below those (set 1, 2, 4, ... <= %d).",
                levels - 1,
                k,
                2 ** (levels - 1),
            )
        if not self.loss_power >= 0.0:
            raise ValueError(f"`loss_power` must be >= 0, got {self.loss_power}.")
        if not self.time_scale > 0.0:
            raise ValueError(f"`time_scale` must be > 0, got {self.time_scale}.")
        if not 0.0 < self.schedule_max_warp < 0.5:
            raise ValueError(f"`schedule_max_warp` must be in (0, 0.5), got {self.schedule_max_warp}.")
        if self.schedule_init_std < 0:
            raise ValueError(f"`schedule_init_std` must be >= 0, got {self.schedule_init_std}.")
        if self.n_obs_steps < 1:
            raise ValueError(f"`n_obs_steps` must be >= 1, got {self.n_obs_steps}.")
        if not self.use_temporal and self.encoder_type != "equivariant":
            raise ValueError(TEMPORAL_NEEDS_TRANSFORMER.format(encoder_type=self.encoder_type))
        if not 1 <= self.n_action_steps <= self.horizon - self.n_obs_steps + 1:
            raise ValueError(
                "`n_action_steps` must satisfy 1 <= n_action_steps <= horizon - n_obs_steps + 1; got "
                f"n_action_steps={self.n_action_steps}, horizon={self.horizon}, n_obs_steps={self.n_obs_steps}."
            )
        factor = 2 ** (len(self.down_dims) - 1)
        if self.horizon % factor != 0:
            raise ValueError(
                f"`horizon` ({self.horizon}) must be a multiple of 2**(len(down_dims) - 1) = {factor} "
                f"(down_dims={tuple(self.down_dims)})."
            )
        if self.max_empty_frames < 0:
            raise ValueError(f"`max_empty_frames` must be >= 0, got {self.max_empty_frames}.")
        if self.position_scale <= 0:
            raise ValueError(f"`position_scale` must be > 0, got {self.position_scale}.")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"`ema_decay` must be in [0, 1), got {self.ema_decay}.")

    def _check_time_grid(self) -> None:
        grid = [float(t) for t in self.inference_time_grid]
        k = self.num_inference_steps
        if self.head_objective != "velocity" or self.solver != "euler":
            raise ValueError(
                "`inference_time_grid` is fitted for Euler steps of the velocity head; got head_objective="
                f"{self.head_objective!r}, solver={self.solver!r} (set --policy.inference_time_grid=null)."
            )
        if len(grid) != k + 1 or grid[0] != 1.0 or grid[-1] != 0.0:
            raise ValueError(
                f"`inference_time_grid` must hold num_inference_steps + 1 = {k + 1} times from 1.0 to 0.0, got "
                f"{grid}; sampling with another NFE than the grid was fitted for needs "
                "--policy.inference_time_grid=null (the uniform grid) or a grid fitted to it (curveflow-fit-grid)."
            )
        if any(not b < a for a, b in zip(grid[:-1], grid[1:], strict=True)):
            raise ValueError(f"`inference_time_grid` must be strictly decreasing, got {grid}.")
        self.inference_time_grid = tuple(grid)

    # --- LeRobot hooks -------------------------------------------------------------------------
    @property
    def observation_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1))

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1 - self.n_obs_steps + self.horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> FusedAdamWConfig:
        return FusedAdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
            fused=True if self.optimizer_fused and str(self.device).startswith("cpu") else None,
        )

    def get_scheduler_preset(self) -> CosineAnnealingWithWarmupSchedulerConfig:
        """Linear warmup over ``scheduler_warmup_steps`` steps (as given, whatever ``--steps`` is), then
        cosine annealing to 0 over the rest of the run (LeRobot's ``cosine_annealing_with_warmup``).

        Not LeRobot's ``cosine_decay_with_warmup``: it rescales warmup by ``steps / num_decay_steps``, so a
        run shorter than its decay horizon gets a fraction of the warmup asked for (none for 800 of 100k).
        """
        return CosineAnnealingWithWarmupSchedulerConfig(num_warmup_steps=self.scheduler_warmup_steps)

    @property
    def depth_features(self) -> dict:
        """Depth image inputs (``observation.images.*depth*``), turned into points by the preprocessor."""
        return {
            k: v
            for k, v in (self.input_features or {}).items()
            if v.type is FeatureType.VISUAL and "depth" in k
        }

    def validate_features(self) -> None:
        """Check that the inputs hold a point cloud (or depth), the state, and the action."""
        inputs = dict(self.input_features or {})
        outputs = dict(self.output_features or {})
        found = sorted(inputs) + sorted(outputs)
        missing = []
        if OBS_POINTS not in inputs and not self.depth_features:
            missing.append(f"'{OBS_POINTS}' (or a depth image 'observation.images.<camera>_depth')")
        if OBS_STATE not in inputs:
            missing.append(f"'{OBS_STATE}'")
        if ACTION not in outputs:
            missing.append(f"'{ACTION}'")
        if missing:
            raise ValueError(f"CurveFlow needs {', '.join(missing)}; the features found are {found}.")
        if OBS_POINTS in inputs and tuple(inputs[OBS_POINTS].shape)[-1:] != (3,):
            raise ValueError(
                f"'{OBS_POINTS}' must have shape (N, 3); the feature has shape {tuple(inputs[OBS_POINTS].shape)}."
            )
        # Layouts: the dataset's where none are given, equal to it where both are (data/layouts.py).
        from lerobot_curveflow.data.layouts import resolve_layouts

        resolve_layouts(self)
        if self.canonical_origin == "state" and not any(
            str(e).replace(" ", "").startswith("position:") for e in self.state_layout
        ):
            raise ValueError(
                f"canonical_origin='state' (the default) needs a 'position:3' slice in state_layout "
                f"{list(self.state_layout)}: a joint-space arm (joint state and joint actions) trains with "
                "--policy.joint_space=true; otherwise set --policy.canonical_origin=centroid or base."
            )
        # Layouts must add up to the feature sizes (raises naming both numbers).
        resolve_hold_action(
            self.hold_action,
            state_layout=self.state_layout,
            action_layout=self.action_layout,
            state_dim=int(inputs[OBS_STATE].shape[-1]),
            action_dim=int(outputs[ACTION].shape[-1]),
        )
