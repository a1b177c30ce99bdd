"""CurveFlowHead: curvature-guided flow matching over action chunks (paper Sec. IV-C, eqs. 20-25).

Training (``compute_loss``): t ~ time sampling, eps ~ N(0, I), z_t = a(t) x0 + b(t) eps (eq. 20), loss
||v(z_t, t, c) - (a'(t) x0 + b'(t) eps)||^2 (eq. 24) plus lambda * int (a' b'' - b' a'')^2 dt (eqs. 23, 25).
Sampling (``sample``): integrate dz/dt = v(z, t, c) from eps at t = 1 to t = 0 with a fixed-step solver.
``schedule="linear"`` is the same code with the schedule frozen at a = 1 - t, b = t (rectified flow).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from lerobot_curveflow.flow.curvature import CURVATURE_METHODS, curvature_regulariser
from lerobot_curveflow.flow.lowp import (
    INFERENCE_DTYPES,
    INFERENCE_GRAPHS,
    TracedSolverStep,
    low_precision_copy,
)
from lerobot_curveflow.flow.meanflow import adaptive_weighted, mean_velocity_target, sample_interval
from lerobot_curveflow.flow.path import TIME_SAMPLINGS, interpolate, sample_time, target_velocity
from lerobot_curveflow.flow.schedule import SCHEDULES, CurvedSchedule, make_schedule
from lerobot_curveflow.flow.shortcut import MAX_LEVELS, sample_jump, shortcut_target
from lerobot_curveflow.flow.solver import EVALUATIONS_PER_STEP, evaluation_times, integrate, step_bounds
from lerobot_curveflow.flow.unet import ConditionalUnet1d
from lerobot_curveflow.validation import is_int

OBJECTIVES = ("velocity", "mean_velocity", "shortcut")
JUMP_OBJECTIVES = ("mean_velocity", "shortcut")  # the network is an average velocity u(z, r, t)


def _drop_inference_copy(head: CurveFlowHead, _incompatible_keys) -> None:
    """A load_state_dict post hook of the head (module level, so that the head still pickles): the load is
    counted on the U-Net, so the next ``sample`` refreshes the inference copy."""
    _count_load(head.unet, _incompatible_keys)


def _count_load(unet: nn.Module, _incompatible_keys) -> None:
    """A load_state_dict post hook of the U-Net: a load with ``assign=True``, or into inference tensors
    (which have no version), changes no version the key below sees."""
    unet._state_loads = getattr(unet, "_state_loads", 0) + 1


def _weights_key(tensors: tuple[Tensor, ...], unet: nn.Module, options: tuple) -> tuple:
    """What an inference copy of ``tensors`` (the U-Net's, listed when it was made) depends on: each one's
    storage, device, dtype and version, the U-Net's loads and the copy's options."""
    versions = tuple(
        (p.data_ptr(), p.device, p.dtype, -1 if p.is_inference() else p._version) for p in tensors
    )
    return (*versions, getattr(unet, "_state_loads", 0), options)


def _draw_device(generator: torch.Generator | None, device: torch.device) -> torch.device:
    """Draw on the generator's device (so a CPU generator reproduces the same numbers anywhere)."""
    return generator.device if generator is not None else device


class CurveFlowHead(nn.Module):
    """Action head: (action chunk (B, H, A), condition (B, C)) -> loss; (condition, generator) -> chunk.

    Args:
        action_dim, horizon, cond_dim: A, H, C.
        schedule: "curved" (learnable a, b; see ``schedule.py``) or "linear" (exact rectified flow).
        curvature_weight: lambda of eqs. 23/25 (0: curved path without the regulariser).
        curvature_grid_size: G of the finite-difference grid t_i = i / G (see ``curvature.py``).
        curvature_method: "finite_difference" (paper) or "analytic" derivatives on the same grid.
        time_sampling: "uniform" | "stratified" | "logit_normal" training times.
        num_inference_steps, solver: default solver steps and method for ``sample``.
        time_grid: the default steps' boundaries from 1 to 0 (num_inference_steps + 1 times, e.g. fitted to the
            NFE, ``time_grid.py``); None: uniform.
        objective: "velocity" (eq. 24: the network is v(z, t)) or "mean_velocity" (MeanFlow: the network is
            the average velocity u(z, r, t), see ``meanflow.py``; one or two steps sample well) or "shortcut"
            (the same network trained by the self-consistency of jumps, ``shortcut.py``).
        mean_fraction: share of each batch trained on r < t with the mean-velocity or shortcut objective (the
            rest has r = t, which is eq. 24).
        shortcut_levels: jump lengths 2^-k, k = 0 .. shortcut_levels - 1, of the shortcut objective.
        inference_dtype: "float32" or "bfloat16": the sampler's solver steps run a cached bfloat16 copy of the
            U-Net (``lowp.py``; FiLM terms are computed in float32 and rounded, the ODE state stays float32).
            Training is unaffected.
        inference_graph: "eager" or "traced": on CPU the solver steps run a TorchScript graph of the U-Net's
            matrix-product copy, traced once per input shape (``lowp.TracedSolverStep``); elsewhere the
            modules as they are. Training is unaffected (only ``sample`` uses it).
        loss_power: adaptive loss weight p (``meanflow.adaptive_weighted``; 0: plain squared error).
        down_dims, kernel_size, n_groups, time_embed_dim, time_scale: U-Net options (``unet.py``).
        **schedule_options: passed to ``CurvedSchedule`` (``degree``, ``max_warp``, ``init_std``).
    """

    def __init__(
        self,
        *,
        action_dim: int,
        horizon: int,
        cond_dim: int,
        schedule: str = "curved",
        curvature_weight: float = 0.1,
        curvature_grid_size: int = 64,
        curvature_method: str = "finite_difference",
        time_sampling: str = "uniform",
        num_inference_steps: int = 10,
        solver: str = "euler",
        time_grid: Sequence[float] | None = None,
        down_dims: tuple[int, ...] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
        time_embed_dim: int = 128,
        time_scale: float = 100.0,
        objective: str = "velocity",
        mean_fraction: float = 0.25,
        loss_power: float = 0.0,
        shortcut_levels: int = 7,
        inference_dtype: str = "float32",
        inference_graph: str = "eager",
        **schedule_options,
    ):
        super().__init__()
        if curvature_weight < 0:
            raise ValueError(f"curvature_weight (lambda) must be >= 0, got {curvature_weight}")
        if time_sampling not in TIME_SAMPLINGS:
            raise ValueError(f"unknown time_sampling {time_sampling!r}; expected one of {TIME_SAMPLINGS}")
        if solver not in EVALUATIONS_PER_STEP:
            raise ValueError(f"unknown solver {solver!r}; expected one of {tuple(EVALUATIONS_PER_STEP)}")
        if schedule not in SCHEDULES:
            raise ValueError(f"unknown schedule {schedule!r}; expected one of {SCHEDULES}")
        if curvature_method not in CURVATURE_METHODS:
            raise ValueError(
                f"unknown curvature_method {curvature_method!r}; expected one of {CURVATURE_METHODS}"
            )
        if objective not in OBJECTIVES:
            raise ValueError(f"unknown objective {objective!r}; expected one of {OBJECTIVES}")
        if not 0.0 <= mean_fraction <= 1.0:
            raise ValueError(f"mean_fraction must be in [0, 1], got {mean_fraction}")
        if not is_int(shortcut_levels) or (
            objective == "shortcut" and not 1 <= shortcut_levels <= MAX_LEVELS
        ):
            raise ValueError(f"shortcut_levels must be an int in [1, {MAX_LEVELS}], got {shortcut_levels!r}")
        if inference_dtype not in INFERENCE_DTYPES:
            raise ValueError(
                f"unknown inference_dtype {inference_dtype!r}; expected one of {tuple(INFERENCE_DTYPES)}"
            )
        if inference_graph not in INFERENCE_GRAPHS:
            raise ValueError(
                f"unknown inference_graph {inference_graph!r}; expected one of {INFERENCE_GRAPHS}"
            )
        self.inference_dtype = inference_dtype
        self.inference_graph = inference_graph
        # (key, copy, the U-Net's tensors and the U-Net it was made from)
        self._lowp_cache: tuple[tuple, nn.Module, tuple[Tensor, ...], nn.Module] | None = None
        # load_state_dict under torch.inference_mode bumps no version (inference tensors have none)
        self.register_load_state_dict_post_hook(_drop_inference_copy)
        self.objective = objective
        self.mean_fraction = float(mean_fraction)
        self.shortcut_levels = shortcut_levels
        if not loss_power >= 0.0:
            raise ValueError(f"loss_power must be >= 0, got {loss_power}")
        self.loss_power = float(loss_power)
        self.action_dim = action_dim
        self.horizon = horizon
        self.cond_dim = cond_dim
        self.schedule_name = schedule
        self.curvature_weight = float(curvature_weight)
        self.curvature_grid_size = curvature_grid_size
        self.curvature_method = curvature_method
        self.time_sampling = time_sampling
        self.num_inference_steps = num_inference_steps
        self.solver = solver
        if time_grid is not None:  # validated as the solver will use it
            if objective != "velocity" or solver != "euler":
                raise ValueError(
                    f"time_grid is for Euler steps of the velocity head; got objective={objective!r}, "
                    f"solver={solver!r}"
                )
            step_bounds(num_inference_steps, 1.0, 0.0, time_grid)
        self.time_grid = None if time_grid is None else [float(t) for t in time_grid]
        self.schedule: CurvedSchedule = make_schedule(schedule, **schedule_options)
        self.unet = ConditionalUnet1d(
            input_dim=action_dim,
            cond_dim=cond_dim,
            down_dims=down_dims,
            kernel_size=kernel_size,
            n_groups=n_groups,
            time_embed_dim=time_embed_dim,
            time_scale=time_scale,
            interval_input=objective in JUMP_OBJECTIVES,
        )
        self.unet.check_horizon(horizon)
        self.unet.register_load_state_dict_post_hook(_count_load)

    # ---- checks (shapes only: values are checked once where data enters, ``validation.py``) -----------
    def _check_cond(self, cond: Tensor) -> None:
        if cond.ndim != 2 or cond.shape[1] != self.cond_dim:
            raise ValueError(f"cond must be (B, {self.cond_dim}), got {tuple(cond.shape)}")

    def _check_actions(self, actions: Tensor, cond: Tensor) -> None:
        expected = (cond.shape[0], self.horizon, self.action_dim)
        if actions.ndim != 3 or tuple(actions.shape) != expected:
            raise ValueError(f"actions must be (B, H, A) = {expected}, got {tuple(actions.shape)}")

    # ---- training -----------------------------------------------------------------------------------
    def curvature_loss(self) -> Tensor:
        """lambda * eq. (23) on the configured grid; exactly 0 for the linear schedule or lambda = 0."""
        p = next(self.unet.parameters())
        if self.curvature_weight == 0 or not self.schedule.learnable:
            return torch.zeros((), dtype=p.dtype, device=p.device)
        reg = curvature_regulariser(
            self.schedule,
            grid_size=self.curvature_grid_size,
            method=self.curvature_method,
            dtype=p.dtype,
            device=p.device,
        )
        return self.curvature_weight * reg

    def compute_loss(
        self,
        actions: Tensor,
        cond: Tensor,
        *,
        generator: torch.Generator | None = None,
        reduction: str = "mean",
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """Eq. (25) = eq. (24) + lambda eq. (23); actions (B, H, A), cond (B, C).

        With ``loss_power`` p > 0 the total uses eq. 24's per-sample errors reweighted by
        ``meanflow.adaptive_weighted``; ``flow_loss`` stays the unweighted eq. 24.

        ``reduction="mean"``: scalar total. ``"none"``: per-sample total (B,) (flow loss per sample plus the
        scalar curvature term). The dict holds ``flow_loss`` ((,) or (B,)) and ``curvature_loss`` (scalar).
        """
        if reduction not in ("mean", "none"):
            raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
        self._check_cond(cond)
        self._check_actions(actions, cond)
        batch = actions.shape[0]
        draw = _draw_device(generator, actions.device)
        t = sample_time(
            batch, method=self.time_sampling, generator=generator, device=draw, dtype=actions.dtype
        ).to(actions.device)
        eps = torch.randn(actions.shape, generator=generator, device=draw, dtype=actions.dtype)
        eps = eps.to(actions.device)
        if self.objective == "mean_velocity":
            other = sample_time(
                batch, method=self.time_sampling, generator=generator, device=draw, dtype=actions.dtype
            ).to(actions.device)
            coin = torch.rand(batch, generator=generator, device=draw, dtype=actions.dtype).to(actions.device)
            t, r = sample_interval(t, other, coin, mean_fraction=self.mean_fraction)
        elif self.objective == "shortcut":
            level = torch.randint(self.shortcut_levels, (batch,), generator=generator, device=draw)
            start = torch.rand(batch, generator=generator, device=draw, dtype=actions.dtype)
            coin = torch.rand(batch, generator=generator, device=draw, dtype=actions.dtype)
            jump_t, jump = sample_jump(
                level.to(actions.device), start.to(actions.device), levels=self.shortcut_levels
            )
            use = coin.to(actions.device) < self.mean_fraction  # these rows jump; the rest keep eq. 24
            t, gap = torch.where(use, jump_t, t), torch.where(use, jump, torch.zeros_like(jump))
        s = self.schedule.derivatives(t)
        z_t = interpolate(actions, eps, s.a, s.b)
        target = target_velocity(actions, eps, s.a_dot, s.b_dot)
        if self.objective == "velocity":
            pred = self.unet(z_t, t, cond)
        elif self.objective == "mean_velocity":
            pred = self.unet(z_t, t, cond, t - r)
            rows = torch.nonzero(r < t).flatten()  # rows with r = t keep eq. 24's target (correction 0)
            if rows.numel():
                cond_r, r_r = cond.detach()[rows], r[rows]

                def u_fn(z: Tensor, time: Tensor) -> Tensor:
                    return self.unet(z, time, cond_r, time - r_r)

                target = target.clone()
                target[rows] = mean_velocity_target(u_fn, z_t.detach()[rows], t[rows], r_r, target[rows])
        else:  # shortcut: the same network and interval input, the self-consistency target on r < t
            pred = self.unet(z_t, t, cond, gap)
            rows = torch.nonzero(gap > 0).flatten()
            if rows.numel():
                cond_r = cond.detach()[rows]

                def jump_fn(z: Tensor, time: Tensor, length: Tensor) -> Tensor:
                    return self.unet(z, time, cond_r, length)

                target = target.clone()
                target[rows] = shortcut_target(
                    jump_fn,
                    z_t.detach()[rows],
                    t[rows],
                    gap[rows],
                    min_jump=2.0 ** -(self.shortcut_levels - 1),
                )
        flow = (pred - target).square().mean(dim=(1, 2))  # eq. 24 per sample (what is logged)
        weighted = adaptive_weighted(flow, power=self.loss_power)  # what is optimised (= flow when p = 0)
        curv = self.curvature_loss()
        if reduction == "mean":
            flow, weighted = flow.mean(), weighted.mean()
        return weighted + curv, {"flow_loss": flow, "curvature_loss": curv}

    # ---- the inference copy's lifetime ----------------------------------------------------------
    def clear_inference_cache(self) -> None:
        """Drop the U-Net's inference copy (bfloat16 or traced); the next ``sample`` rebuilds it from the
        current weights."""
        self._lowp_cache = None

    def _apply(self, fn, recurse: bool = True):  # .to(), .cuda(), .double(), ...
        self.clear_inference_cache()
        return super()._apply(fn, recurse)

    def __getstate__(self) -> dict:  # deepcopy / pickle carry the weights, not the derived copy
        state = super().__getstate__()
        state["_lowp_cache"] = None
        return state

    # ---- sampling -----------------------------------------------------------------------------------
    def _solver_network(self) -> tuple[nn.Module, torch.dtype]:
        """The module whose ``forward_with_film`` the solver steps call, and its dtype: the U-Net itself in
        its own dtype ("float32": whatever the weights are, float64 after ``.double()``), its bfloat16 copy,
        or (``inference_graph="traced"``, CPU) the traced graphs of a matrix-product copy.

        The copy is rebuilt (a traced one refreshed in place, not traced again) when a weight or buffer
        changed: an in-place update (an optimiser step, the EMA's ``lerp_``) bumps its version, a
        ``load_state_dict`` of the head or of the U-Net is counted, a new ``self.unet`` is seen; a device or
        dtype move (``_apply``) drops the copy. A write through ``p.data``, an in-place update of inference
        tensors outside a load (they have no version), or a weight replaced by a new tensor
        (``module.weight = nn.Parameter(...)``) does neither: call ``clear_inference_cache()`` after one.
        """
        weight = next(self.unet.parameters())
        dtype = INFERENCE_DTYPES[self.inference_dtype]
        if dtype == torch.float32:
            dtype = weight.dtype  # float64 after .double()
        traced = self.inference_graph == "traced" and weight.device.type == "cpu"
        if dtype == weight.dtype and not traced:
            self._lowp_cache = None
            return self.unet, dtype
        options = (traced, dtype)
        # the tensors the copy was made from are listed once per copy: walking the module tree on every
        # chunk cost ~0.5 ms at the benchmarks' widths (0.08 ms with the list)
        cached = self._lowp_cache
        if (
            cached is None
            or cached[3] is not self.unet
            or cached[0] != _weights_key(cached[2], self.unet, options)
        ):
            tensors = (*self.unet.parameters(), *self.unet.buffers())
            net = low_precision_copy(self.unet, dtype)
            if traced:
                step = cached[1] if cached is not None and cached[3] is self.unet else None
                if isinstance(step, TracedSolverStep) and step.can_refresh(net):
                    step.refresh(net)  # the new weights into the graphs' tensors: nothing is traced again
                    net = step
                else:
                    net = TracedSolverStep(net)
            self._lowp_cache = (_weights_key(tensors, self.unet, options), net, tensors, self.unet)
        return self._lowp_cache[1], dtype

    @torch.no_grad()
    def sample(
        self,
        cond: Tensor,
        *,
        generator: torch.Generator | None = None,
        num_steps: int | None = None,
        method: str | None = None,
        noise: Tensor | None = None,
        return_trajectory: bool = False,
        grid: list[float] | None = None,
    ) -> Tensor | tuple[Tensor, Tensor]:
        """Action chunks (B, H, A) from cond (B, C), integrating from eps (t = 1) to t = 0.

        ``grid``: num_steps + 1 step boundaries from 1 to 0 (e.g. fitted to the NFE, ``time_grid.py``);
        default the head's ``time_grid`` for its own step count with Euler, else uniform.

        ``num_steps`` solver steps (NFE = steps x evaluations per step of ``method``). ``noise`` (B, H, A)
        replaces the draw from ``generator``. With ``return_trajectory`` also the states at the step
        boundaries, (num_steps + 1, B, H, A).
        """
        self._check_cond(cond)
        num_steps = self.num_inference_steps if num_steps is None else num_steps
        method = self.solver if method is None else method
        if (
            grid is None
            and self.time_grid is not None
            and (num_steps, method) == (self.num_inference_steps, "euler")
        ):
            grid = self.time_grid
        shape = (cond.shape[0], self.horizon, self.action_dim)
        if noise is None:
            draw = _draw_device(generator, cond.device)
            noise = torch.randn(shape, generator=generator, device=draw, dtype=cond.dtype).to(cond.device)
        elif tuple(noise.shape) != shape:
            raise ValueError(f"noise must be (B, H, A) = {shape}, got {tuple(noise.shape)}")
        if self.objective in JUMP_OBJECTIVES:
            return self._sample_jumps(cond, noise, num_steps, return_trajectory, grid)
        times = evaluation_times(num_steps, method, grid=grid)
        net, dtype = self._solver_network()
        film = self.unet.precompute_film(cond, torch.tensor(times, dtype=cond.dtype, device=cond.device))
        lookup = {t: [f.to(dtype) for f in fs] for t, fs in zip(times, film, strict=True)}

        def velocity(z: Tensor, t: float) -> Tensor:
            return net.forward_with_film(z.to(dtype), lookup[t]).to(z.dtype)

        return integrate(
            velocity,
            noise,
            num_steps=num_steps,
            method=method,
            return_trajectory=return_trajectory,
            grid=grid,
        )

    def _sample_jumps(
        self, cond: Tensor, noise: Tensor, num_steps: int, return_trajectory: bool, grid: list[float] | None
    ) -> Tensor | tuple[Tensor, Tensor]:
        """num_steps jumps z_r = z_t - (t - r) u(z_t, r, t) on the grid from t = 1 to 0 (NFE = steps); the
        mean-velocity and shortcut heads alike."""
        if not isinstance(num_steps, int) or num_steps < 1:
            raise ValueError(f"num_steps must be a positive int, got {num_steps!r}")
        bounds = step_bounds(num_steps, 1.0, 0.0, grid)
        grid = torch.tensor([b[0] for b in bounds] + [0.0], dtype=cond.dtype, device=cond.device)
        net, dtype = self._solver_network()
        film = self.unet.precompute_film(cond, grid[:-1], grid[:-1] - grid[1:])
        film = [[f.to(dtype) for f in fs] for fs in film]
        z = noise
        states = [z]
        for k in range(num_steps):
            u = net.forward_with_film(z.to(dtype), film[k]).to(z.dtype)
            z = z - (grid[k] - grid[k + 1]) * u
            states.append(z)
        return (z, torch.stack(states)) if return_trajectory else z
