"""Conv1D conditional U-Net with one diffusion-step embedding per action (RA-DP, Section III-B).

Diffusion Policy's temporal U-Net (Chi et al., 2023) conditions every residual block on one global vector
(observation features and one diffusion step). RA-DP gives every action its own noise level, so here the
step embedding is a sequence ``(B, E, H)`` that travels through the U-Net beside the feature map: each down
block downsamples it with a strided convolution and each up block upsamples it with a transposed
convolution, so at every resolution each temporal position is FiLM-modulated by the embedding of its own
noise level. Observations enter as a global FiLM condition, as in DP.

Shapes: ``x`` (B, H, D) noisy normalised actions, ``levels`` (B, H) integer noise levels, ``obs`` (B, N, Do)
normalised observation history; the output is (B, H, D). With ``UNetConfig.points`` each observation is first
encoded by DP3's point-cloud encoder (:mod:`radp_core.encoder`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from radp_core.encoder import PointCloudConfig, PointCloudEncoder
from radp_guide._checks import check_fields

__all__ = ["UNetConfig", "ConditionalUnet1D"]


@dataclass
class UNetConfig:
    """Network dimensions.

    Attributes:
        down_dims: channels at each U-Net resolution; the horizon is halved between consecutive entries, so
            H must be divisible by ``2 ** (len(down_dims) - 1)``.
        kernel_size: temporal convolution kernel (odd).
        n_groups: GroupNorm groups; must divide every entry of ``down_dims``.
        step_embed_dim: E, width of the per-action diffusion-step embedding.
        cond_dim: width of the observation feature vector fed to FiLM.
        points: observations with a point cloud, encoded by DP3's encoder (:class:`PointCloudConfig`); None:
            the flat observation vector is the network's input (state observations).
    """

    down_dims: tuple[int, ...] = (64, 128, 256)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 64
    cond_dim: int = 128
    points: PointCloudConfig | None = None

    def __post_init__(self) -> None:
        check_fields(self)
        self.down_dims = tuple(int(d) for d in self.down_dims)
        if not self.down_dims or any(d <= 0 for d in self.down_dims):
            raise ValueError(f"down_dims must be a non-empty tuple of positive ints, got {self.down_dims}")
        if self.kernel_size < 1 or self.kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be a positive odd int, got {self.kernel_size}")
        if self.n_groups < 1 or any(d % self.n_groups for d in self.down_dims):
            raise ValueError(f"n_groups={self.n_groups} must divide every entry of down_dims={self.down_dims}")
        for name in ("step_embed_dim", "cond_dim"):
            v = getattr(self, name)
            if v < 2 or v % 2:
                raise ValueError(f"{name} must be an even int >= 2, got {v}")

    def check_horizon(self, horizon: int) -> None:
        f = 2 ** (len(self.down_dims) - 1)
        if horizon % f:
            raise ValueError(f"horizon H={horizon} must be divisible by 2**(len(down_dims)-1) = {f}")


def sinusoidal_embedding(levels: torch.Tensor, dim: int) -> torch.Tensor:
    """(...,) levels -> (..., dim) sinusoidal features (float32)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=levels.device) / max(half - 1, 1))
    ang = levels.float().unsqueeze(-1) * freqs
    return torch.cat([ang.sin(), ang.cos()], dim=-1)


class _ConvBlock(nn.Sequential):
    def __init__(self, cin: int, cout: int, k: int, groups: int):
        super().__init__(nn.Conv1d(cin, cout, k, padding=k // 2), nn.GroupNorm(groups, cout), nn.Mish())


class _ResBlock(nn.Module):
    """Residual block FiLM-modulated by the global condition and the per-position step embedding."""

    def __init__(self, cin: int, cout: int, cond_dim: int, step_dim: int, k: int, groups: int):
        super().__init__()
        self.block1 = _ConvBlock(cin, cout, k, groups)
        self.block2 = _ConvBlock(cout, cout, k, groups)
        self.film_cond = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout))
        self.film_step = nn.Sequential(nn.Mish(), nn.Conv1d(step_dim, 2 * cout, 1))
        self.residual = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor, step_film: torch.Tensor) -> torch.Tensor:
        """x (B, Cin, T); cond (B, cond_dim); step_film (B, 2 Cout, T) = ``film_step(step)`` (levels only)."""
        h = self.block1(x)
        film = self.film_cond(cond).unsqueeze(-1) + step_film  # (B, 2C, T)
        scale, bias = film.chunk(2, dim=1)
        h = self.block2(h * (1 + scale) + bias)
        return h + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """Temporal U-Net predicting an action sequence from noisy actions, per-action levels and observations.

    Args:
        action_dim: D.
        obs_dim: Do, one observation.
        n_obs_steps: N, observations in the history (flattened into the global condition).
        config: :class:`UNetConfig`.
    """

    def __init__(self, action_dim: int, obs_dim: int, n_obs_steps: int, config: UNetConfig):
        super().__init__()
        self.config = config
        E, C = config.step_embed_dim, config.cond_dim
        k, g = config.kernel_size, config.n_groups
        self.step_mlp = nn.Sequential(nn.Linear(E, 2 * E), nn.Mish(), nn.Linear(2 * E, E))
        if config.points is not None:
            config.points.check_obs_dim(obs_dim)
        self.obs_encoder = None if config.points is None else PointCloudEncoder(config.points)
        per_step = obs_dim if config.points is None else config.points.feature_dim
        self.obs_mlp = nn.Sequential(nn.Linear(per_step * n_obs_steps, 2 * C), nn.Mish(), nn.Linear(2 * C, C))
        self._memo: tuple | None = None  # the last point-cloud encoding: obs, its version, mode, features, cond
        dims = (action_dim, *config.down_dims)
        n = len(config.down_dims)
        self.down = nn.ModuleList()
        self.step_down = nn.ModuleList()
        for i in range(n):
            last = i == n - 1
            self.down.append(
                nn.ModuleList(
                    [
                        _ResBlock(dims[i], dims[i + 1], C, E, k, g),
                        _ResBlock(dims[i + 1], dims[i + 1], C, E, k, g),
                        nn.Conv1d(dims[i + 1], dims[i + 1], 3, 2, 1) if not last else nn.Identity(),
                    ]
                )
            )
            self.step_down.append(nn.Conv1d(E, E, 3, 2, 1) if not last else nn.Identity())
        mid = config.down_dims[-1]
        self.mid = nn.ModuleList([_ResBlock(mid, mid, C, E, k, g), _ResBlock(mid, mid, C, E, k, g)])
        self.up = nn.ModuleList()
        self.step_up = nn.ModuleList()
        rev = list(reversed(config.down_dims))
        for i in range(n - 1):
            cin, cout = rev[i], rev[i + 1]
            self.up.append(
                nn.ModuleList(
                    [
                        _ResBlock(2 * cin, cout, C, E, k, g),
                        _ResBlock(cout, cout, C, E, k, g),
                        nn.ConvTranspose1d(cout, cout, 4, 2, 1),
                    ]
                )
            )
            # the step embedding only needs upsampling if another FiLM-ed block follows (the final conv has none)
            self.step_up.append(nn.ConvTranspose1d(E, E, 4, 2, 1) if i < n - 2 else nn.Identity())
        d0 = config.down_dims[0]
        self.final = nn.Sequential(_ConvBlock(d0, d0, k, g), nn.Conv1d(d0, action_dim, 1))

    def level_features(self, levels: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Everything the network computes from the levels alone: each residual block's step FiLM term
        ``film_step(step)`` (B, 2 C, T) at its resolution, in the order :meth:`forward` uses them.

        RA-DP's queue keeps its levels from one ``reset`` to the next, so its sampler computes these once
        (``forward(..., features=...)``); the result is the same as recomputing them."""
        step = self.step_mlp(sinusoidal_embedding(levels, self.config.step_embed_dim)).transpose(1, 2)
        out = []
        for (res1, res2, _), step_down in zip(self.down, self.step_down, strict=True):
            out += [res1.film_step(step), res2.film_step(step)]
            step = step_down(step)
        out += [block.film_step(step) for block in self.mid]
        for (res1, res2, _), step_up in zip(self.up, self.step_up, strict=True):
            out += [res1.film_step(step), res2.film_step(step)]
            step = step_up(step)
        return tuple(out)

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        """obs (B, N, Do) normalised history -> the global condition (B, cond_dim).

        With a point-cloud encoder, encodings are reused where that cannot change the result (same weights and
        autograd mode, eval mode; never while tracing or compiling):

        - the very same history tensor, unmodified: the condition itself (DP denoises H times on one history;
          DP3 encodes its observation once per plan);
        - a history that is the previous one moved on by one tick (its first N - 1 observations equal, exactly,
          the previous one's last N - 1): only the newest observation is encoded (RA-DP's tick)."""
        if self.obs_encoder is None:
            return self.obs_mlp(obs.flatten(1))
        if self.training or torch.jit.is_tracing() or torch.compiler.is_compiling():
            return self.obs_mlp(self.obs_encoder(obs).flatten(1))
        w0, w1 = self.obs_encoder.point_mlp[0].weight, self.obs_mlp[-1].weight  # a weight update bumps these
        mode = (w0._version, w1._version, torch.is_grad_enabled(), torch.is_inference_mode_enabled())
        m = self._memo
        if m is not None and m[2] == mode and m[0]._version == m[1]:
            last, _, _, feats, cond = m
            if last is obs:
                return cond
            if obs.shape == last.shape and obs.shape[1] > 1 and torch.equal(obs[:, :-1], last[:, 1:]):
                feats = torch.cat([feats[:, 1:], self.obs_encoder(obs[:, -1:])], dim=1)
            else:
                feats = self.obs_encoder(obs)
        else:
            feats = self.obs_encoder(obs)
        cond = self.obs_mlp(feats.flatten(1))
        self._memo = (obs, obs._version, mode, feats, cond)
        return cond

    def forward(self, x: torch.Tensor, levels: torch.Tensor, obs: torch.Tensor,
                features: tuple[torch.Tensor, ...] | None = None) -> torch.Tensor:
        """x: (B, H, D); levels: (B, H) ints; obs: (B, N, Do) -> (B, H, D).

        ``features``: :meth:`level_features` of these levels, computed earlier (None: computed here)."""
        cond = self.encode(obs)
        films = iter(self.level_features(levels) if features is None else features)
        h = x.transpose(1, 2)  # (B, D, H)
        skips = []
        for res1, res2, downsample in self.down:
            h = res1(h, cond, next(films))
            h = res2(h, cond, next(films))
            skips.append(h)
            h = downsample(h)
        for block in self.mid:
            h = block(h, cond, next(films))
        for res1, res2, upsample in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = res1(h, cond, next(films))
            h = res2(h, cond, next(films))
            h = upsample(h)
        return self.final(h).transpose(1, 2)
