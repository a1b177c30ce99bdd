"""1-D temporal conditional U-Net: the velocity network v_Theta(z_t, t, c) of eq. 24.

The Diffusion Policy / DP3 backbone shape: residual blocks of (Conv1d -> GroupNorm -> Mish) x 2 over the
action chunk's time axis, stride-2 down-sampling between levels, transposed-conv up-sampling with skip
connections, and FiLM (per-channel scale and shift) in every residual block from the flow time t and the
observation condition c.

FiLM is split into a time term and a condition term, W [mish(e(t)); mish(c)] = W_t mish(e(t)) + W_c mish(c)
(the same function as one linear layer on the concatenation). The sampler uses this to compute the
condition terms once per call and the time terms once per solver time (``precompute_film``), so each ODE
step runs only the convolutions.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class SinusoidalTimeEmbedding(nn.Module):
    """Sinusoidal features of t * scale with geometric frequencies; (T,) -> (T, dim)."""

    def __init__(self, *, dim: int, scale: float = 100.0):
        super().__init__()
        if dim < 4 or dim % 2:
            raise ValueError(f"time_embed_dim must be even and >= 4, got {dim}")
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half) / (half - 1))
        self.register_buffer("freqs", freqs, persistent=False)
        self.scale = scale

    def forward(self, t: Tensor) -> Tensor:
        angles = (t * self.scale).unsqueeze(-1).to(self.freqs.dtype) * self.freqs
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    """Conv1d (same padding) -> GroupNorm -> Mish; (B, C_in, H) -> (B, C_out, H)."""

    def __init__(self, *, in_channels: int, out_channels: int, kernel_size: int, n_groups: int):
        super().__init__(
            nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, out_channels),
            nn.Mish(),
        )


class ConditionalResidualBlock1d(nn.Module):
    """Two conv blocks with FiLM between them and a (1x1 if needed) residual path.

    ``film`` (B, 2 C_out) holds (gamma, beta); the block computes (1 + gamma) * h + beta.
    """

    def __init__(
        self,
        *,
        in_channels: int,
        out_channels: int,
        cond_dim: int,
        time_dim: int,
        kernel_size: int,
        n_groups: int,
    ):
        super().__init__()
        self.out_channels = out_channels
        self.conv1 = Conv1dBlock(
            in_channels=in_channels, out_channels=out_channels, kernel_size=kernel_size, n_groups=n_groups
        )
        self.conv2 = Conv1dBlock(
            in_channels=out_channels, out_channels=out_channels, kernel_size=kernel_size, n_groups=n_groups
        )
        self.film_time = nn.Sequential(nn.Mish(), nn.Linear(time_dim, 2 * out_channels))
        self.film_cond = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * out_channels, bias=False))
        self.residual = (
            nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()
        )

    def forward(self, x: Tensor, film: Tensor) -> Tensor:
        h = self.conv1(x)
        gamma, beta = film.unsqueeze(-1).split(self.out_channels, dim=1)
        h = self.conv2((1.0 + gamma) * h + beta)
        return h + self.residual(x)


class ConditionalUnet1d(nn.Module):
    """v(z, t, c): (B, H, A), (B,), (B, C) -> (B, H, A).

    Args:
        input_dim: action dimension A.
        cond_dim: condition dimension C.
        down_dims: channel widths per level; H must be a multiple of 2 ** (len(down_dims) - 1).
        kernel_size: odd temporal kernel size.
        n_groups: GroupNorm groups (must divide every width).
        time_embed_dim: width of the flow-time embedding.
        time_scale: t in [0, 1] is multiplied by this before the sinusoidal features.
        interval_input: also take an interval t - r (the average-velocity head, ``meanflow.py``), embedded
            like t and added to t's embedding.
    """

    def __init__(
        self,
        *,
        input_dim: int,
        cond_dim: int,
        down_dims: tuple[int, ...] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
        time_embed_dim: int = 128,
        time_scale: float = 100.0,
        interval_input: bool = False,
    ):
        super().__init__()
        down_dims = tuple(int(d) for d in down_dims)
        if len(down_dims) < 1:
            raise ValueError("down_dims must name at least one level")
        bad = [d for d in down_dims if d % n_groups]
        if bad:
            raise ValueError(
                f"n_groups={n_groups} must divide every width in down_dims={down_dims}; bad: {bad}"
            )
        if kernel_size < 1 or kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be a positive odd int, got {kernel_size}")
        if input_dim < 1 or cond_dim < 1:
            raise ValueError(f"input_dim and cond_dim must be >= 1, got {input_dim} and {cond_dim}")
        self.input_dim = input_dim
        self.cond_dim = cond_dim
        self.down_dims = down_dims
        self.horizon_multiple = 2 ** (len(down_dims) - 1)

        self.time_embedding = nn.Sequential(
            SinusoidalTimeEmbedding(dim=time_embed_dim, scale=time_scale),
            nn.Linear(time_embed_dim, 4 * time_embed_dim),
            nn.Mish(),
            nn.Linear(4 * time_embed_dim, time_embed_dim),
        )
        self.interval_embedding = (
            nn.Sequential(
                SinusoidalTimeEmbedding(dim=time_embed_dim, scale=time_scale),
                nn.Linear(time_embed_dim, 4 * time_embed_dim),
                nn.Mish(),
                nn.Linear(4 * time_embed_dim, time_embed_dim),
            )
            if interval_input
            else None
        )

        def block(c_in: int, c_out: int) -> ConditionalResidualBlock1d:
            return ConditionalResidualBlock1d(
                in_channels=c_in,
                out_channels=c_out,
                cond_dim=cond_dim,
                time_dim=time_embed_dim,
                kernel_size=kernel_size,
                n_groups=n_groups,
            )

        self.down = nn.ModuleList()
        self.downsample = nn.ModuleList()
        c_in = input_dim
        for i, c in enumerate(down_dims):
            self.down.append(nn.ModuleList([block(c_in, c), block(c, c)]))
            if i < len(down_dims) - 1:
                self.downsample.append(nn.Conv1d(c, c, 3, stride=2, padding=1))
            c_in = c
        self.mid = nn.ModuleList([block(down_dims[-1], down_dims[-1]), block(down_dims[-1], down_dims[-1])])
        self.upsample = nn.ModuleList()
        self.up = nn.ModuleList()
        for i in reversed(range(len(down_dims) - 1)):
            c_deep, c_skip = down_dims[i + 1], down_dims[i]
            self.upsample.append(nn.ConvTranspose1d(c_deep, c_deep, 4, stride=2, padding=1))
            self.up.append(nn.ModuleList([block(c_deep + c_skip, c_skip), block(c_skip, c_skip)]))
        self.final = nn.Sequential(
            Conv1dBlock(
                in_channels=down_dims[0],
                out_channels=down_dims[0],
                kernel_size=kernel_size,
                n_groups=n_groups,
            ),
            nn.Conv1d(down_dims[0], input_dim, 1),
        )
        self._blocks = (
            [b for level in self.down for b in level]
            + list(self.mid)
            + [b for level in self.up for b in level]
        )

    # ---- FiLM terms ---------------------------------------------------------------------------------
    def film_cond_terms(self, cond: Tensor) -> list[Tensor]:
        """Condition part of every block's FiLM; cond (B, C) -> list of (B, 2 C_i)."""
        return [b.film_cond(cond) for b in self._blocks]

    def _check_interval(self, interval: Tensor | None) -> None:
        if (interval is None) != (self.interval_embedding is None):
            raise ValueError(
                "this U-Net takes an interval t - r" if interval is None else "this U-Net takes no interval"
            )

    def film_time_terms(self, t: Tensor, interval: Tensor | None = None) -> list[Tensor]:
        """Time part of every block's FiLM (bias included); t (T,) [, interval (T,)] -> list of (T, 2 C_i)."""
        self._check_interval(interval)
        emb = self.time_embedding(t)
        if interval is not None:
            emb = emb + self.interval_embedding(interval)
        return [b.film_time(emb) for b in self._blocks]

    def film(self, t: Tensor, cond: Tensor, interval: Tensor | None = None) -> list[Tensor]:
        """Per-sample FiLM parameters; t (B,), cond (B, C) [, interval (B,)] -> list of (B, 2 C_i)."""
        time_terms = self.film_time_terms(t, interval)
        return [c + s for c, s in zip(self.film_cond_terms(cond), time_terms, strict=True)]

    def precompute_film(
        self, cond: Tensor, times: Tensor, intervals: Tensor | None = None
    ) -> list[list[Tensor]]:
        """FiLM parameters for each of T solver times shared by the batch; -> [T][block] (B, 2 C_i)."""
        cond_terms = self.film_cond_terms(cond)
        time_terms = self.film_time_terms(times, intervals)
        return [
            [c + s[k] for c, s in zip(cond_terms, time_terms, strict=True)] for k in range(times.shape[0])
        ]

    # ---- network ------------------------------------------------------------------------------------
    def check_horizon(self, horizon: int) -> None:
        if horizon < 1 or horizon % self.horizon_multiple:
            raise ValueError(
                f"horizon {horizon} must be a positive multiple of 2**(len(down_dims)-1) = "
                f"{self.horizon_multiple} for down_dims={self.down_dims}"
            )

    def forward_with_film(self, x: Tensor, film: list[Tensor]) -> Tensor:
        """x (B, H, A) with precomputed FiLM parameters (see ``film``) -> (B, H, A)."""
        self.check_horizon(x.shape[1])
        h = x.transpose(1, 2)
        films = iter(film)
        skips = []
        for i, (b1, b2) in enumerate(self.down):
            h = b2(b1(h, next(films)), next(films))
            if i < len(self.down) - 1:
                skips.append(h)
                h = self.downsample[i](h)
        for b in self.mid:
            h = b(h, next(films))
        for up, (b1, b2) in zip(self.upsample, self.up, strict=True):
            h = torch.cat([up(h), skips.pop()], dim=1)
            h = b2(b1(h, next(films)), next(films))
        return self.final(h).transpose(1, 2)

    def forward(self, x: Tensor, t: Tensor, cond: Tensor, interval: Tensor | None = None) -> Tensor:
        """x (B, H, A), t (B,) or scalar, cond (B, C) [, interval t - r (B,)] -> velocity (B, H, A)."""
        if x.ndim != 3 or x.shape[-1] != self.input_dim:
            raise ValueError(f"x must be (B, H, {self.input_dim}), got {tuple(x.shape)}")
        if cond.ndim != 2 or cond.shape != (x.shape[0], self.cond_dim):
            raise ValueError(
                f"cond must be (B, C) = ({x.shape[0]}, {self.cond_dim}), got {tuple(cond.shape)}"
            )
        t = torch.as_tensor(t, dtype=x.dtype, device=x.device)
        if t.ndim == 0:
            t = t.expand(x.shape[0])
        if interval is not None:
            interval = torch.as_tensor(interval, dtype=x.dtype, device=x.device)
            interval = interval.expand(x.shape[0]) if interval.ndim == 0 else interval
        return self.forward_with_film(x, self.film(t, cond, interval))
