"""Noise schedule and deterministic DDIM with one noise level per action.

Notation (code -> paper, Section III):

==================  =======================================================
``K``               number of training diffusion steps, :math:`K`
``H``               prediction horizon (queue length), :math:`H`
``tau``             gap between two queue slots, :math:`\\tau = K / H`
level ``n``         noise level of one action, ``0`` = clean, ``K`` = pure noise;
                    paper level :math:`k` (diffusers timestep ``t = n - 1``)
``alpha_bar[n]``    :math:`\\bar\\alpha^{n}` with ``alpha_bar[0] = 1``
``x0``              predicted clean actions :math:`\\hat A^0`
==================  =======================================================

All functions take levels as integer tensors of shape ``(B, H)`` and broadcast them over the action
dimension, so every action in a sequence can sit at its own noise level. No function branches in Python on
a level value; ``torch.where`` handles the clean level.

DDIM step (eta = 0, sample prediction), per element:

1. ``eps = (x_n - sqrt(abar_n) * x0) / sqrt(1 - abar_n)``   (the implied noise; 0 where ``n == 0``)
2. ``x_prev = sqrt(abar_prev) * x0 + sqrt(1 - abar_prev) * eps``

which is linear in ``(x0, x_n)``: ``x_prev = c0 * x0 + c1 * x_n``. :meth:`NoiseSchedule.ddim_coefficients`
returns ``(c0, c1)`` so a sampler whose levels never change (the RA-DP queue) can compute them once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from radp_guide._checks import check_fields

__all__ = ["ScheduleConfig", "NoiseSchedule"]

_BETA_SCHEDULES = ("squaredcos_cap_v2", "linear", "scaled_linear")


@dataclass
class ScheduleConfig:
    """Diffusion schedule of one policy.

    Attributes:
        num_train_steps: K, the number of training noise levels (1..K; 0 is clean). Must be a multiple of the
            horizon H so that the queue slots sit at tau, 2 tau, ..., H tau = K.
        beta_schedule: ``"squaredcos_cap_v2"`` (cosine, Nichol & Dhariwal; default), ``"linear"`` or
            ``"scaled_linear"``, as in diffusers.
        beta_start: first beta of the linear schedules (unused by the cosine one).
        beta_end: last beta of the linear schedules.
        clip_sample: clamp predicted clean actions to ``[-clip_range, clip_range]`` (normalised units).
        clip_range: see ``clip_sample``.
    """

    num_train_steps: int = 64
    beta_schedule: str = "squaredcos_cap_v2"
    beta_start: float = 1e-4
    beta_end: float = 0.02
    clip_sample: bool = True
    clip_range: float = 1.0

    def __post_init__(self) -> None:
        check_fields(self)
        if not isinstance(self.num_train_steps, int) or self.num_train_steps < 1:
            raise ValueError(f"num_train_steps must be an integer >= 1 (K), got {self.num_train_steps!r}")
        if self.beta_schedule not in _BETA_SCHEDULES:
            raise ValueError(f"beta_schedule must be one of {_BETA_SCHEDULES}, got {self.beta_schedule!r}")
        if not 0.0 < self.beta_start < self.beta_end < 1.0:
            raise ValueError(
                f"need 0 < beta_start < beta_end < 1, got beta_start={self.beta_start}, beta_end={self.beta_end}"
            )
        if not self.clip_range > 0:
            raise ValueError(f"clip_range must be > 0 (normalised action units), got {self.clip_range}")

    def check_horizon(self, horizon: int) -> int:
        """Return tau = K / H, raising ``ValueError`` when H does not divide K."""
        if not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon H must be an integer >= 1, got {horizon!r}")
        if self.num_train_steps % horizon != 0:
            raise ValueError(
                f"num_train_steps K={self.num_train_steps} must be a multiple of the horizon H={horizon}: the "
                f"queue holds actions at levels tau, 2*tau, ..., H*tau = K, so tau = K/H must be an integer"
            )
        return self.num_train_steps // horizon


def _betas(cfg: ScheduleConfig) -> torch.Tensor:
    K = cfg.num_train_steps
    if cfg.beta_schedule == "linear":
        return torch.linspace(cfg.beta_start, cfg.beta_end, K, dtype=torch.float64)
    if cfg.beta_schedule == "scaled_linear":
        return torch.linspace(cfg.beta_start**0.5, cfg.beta_end**0.5, K, dtype=torch.float64) ** 2

    def abar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [min(1 - abar((i + 1) / K) / abar(i / K), 0.999) for i in range(K)]
    return torch.tensor(betas, dtype=torch.float64)


class NoiseSchedule:
    """Per-element forward noising and DDIM steps.

    ``alpha_bar`` has shape ``(K + 1,)`` in float64 with ``alpha_bar[0] = 1`` (clean); computations cast it to
    the dtype and device of their inputs.
    """

    def __init__(self, config: ScheduleConfig):
        self.config = config
        self.K = config.num_train_steps
        alphas = 1.0 - _betas(config)
        self._alpha_bar = torch.cat([torch.ones(1, dtype=torch.float64), torch.cumprod(alphas, 0)])
        self._tables: dict = {}

    @property
    def alpha_bar(self) -> torch.Tensor:
        """(K + 1,) float64, ``alpha_bar[0] = 1``."""
        return self._alpha_bar

    @alpha_bar.setter
    def alpha_bar(self, value: torch.Tensor) -> None:
        self._alpha_bar = value
        self._tables = {}

    # ------------------------------------------------------------------ helpers
    def _check_levels(self, k: torch.Tensor, name: str) -> None:
        if k.dtype not in (torch.int64, torch.int32, torch.int16, torch.uint8, torch.int8):
            raise ValueError(f"{name} must be an integer tensor of noise levels, got dtype {k.dtype}")

    def _table(self, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
        """alpha_bar cast to (device, dtype), once per pair (the sampler's hot path)."""
        table = self._tables.get((device, dtype))
        if table is None:
            table = self.alpha_bar.to(device=device, dtype=dtype)
            if not torch.compiler.is_compiling():  # traced into a graph: a constant there, no state to store
                self._tables[(device, dtype)] = table
        return table

    def _abar(self, k: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """alpha_bar at levels k (..., H) -> (..., H, 1) in like's dtype; levels < 0 count as clean."""
        return self._table(like.device, like.dtype)[k.long().clamp(0, self.K)].unsqueeze(-1)

    def signal_rate(self, levels: torch.Tensor) -> torch.Tensor:
        """``sqrt(alpha_bar[levels])``, the weight of the clean signal in a noisy sample: (B, H) ints -> (B, H).

        As a guidance weight, ``guide * policy.noise.signal_rate`` trusts the cost of an action in proportion to
        how much of it is signal: in RA-DP's queue the executed end counts fully and the nearly pure noise at the
        tail hardly at all. (It is uniform over DP's shared level, so it changes no Polyak step there.)
        """
        self._check_levels(levels, "levels")
        table = self._table(levels.device, torch.get_default_dtype())
        return table[levels.long().clamp(0, self.K)].sqrt()

    # ------------------------------------------------------------------ forward process
    def add_noise(self, x0: torch.Tensor, k: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        """Noise clean actions to per-action levels.

        Args:
            x0: (B, H, D) clean actions (normalised units).
            k: (B, H) integer levels in [0, K]; 0 leaves the action clean.
            eps: (B, H, D) standard normal noise.

        Returns:
            (B, H, D) ``sqrt(abar_k) * x0 + sqrt(1 - abar_k) * eps``.
        """
        self._check_levels(k, "k")
        if x0.shape != eps.shape or x0.shape[:-1] != k.shape:
            raise ValueError(
                f"add_noise needs x0 (B, H, D), k (B, H), eps (B, H, D); got x0 {tuple(x0.shape)}, "
                f"k {tuple(k.shape)}, eps {tuple(eps.shape)}"
            )
        ab = self._abar(k, x0)
        return ab.sqrt() * x0 + (1.0 - ab).sqrt() * eps

    # ------------------------------------------------------------------ reverse process
    def ddim_coefficients(
        self, k: torch.Tensor, k_prev: torch.Tensor, like: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Coefficients of the deterministic DDIM step ``x_prev = c0 * x0 + c1 * x_k``.

        Args:
            k: (B, H) current levels; k_prev: (B, H) target levels (<= 0 means clean).
            like: tensor whose dtype/device the result takes.

        Returns:
            c0, c1: each (B, H, 1). Where ``k == 0`` (already clean) ``c0 = 1, c1 = 0``.
        """
        self._check_levels(k, "k")
        self._check_levels(k_prev, "k_prev")
        ab = self._abar(k, like)
        ab_prev = self._abar(k_prev, like)
        sig = (1.0 - ab).sqrt()
        sig_prev = (1.0 - ab_prev).sqrt()
        clean = sig <= 0
        ratio = torch.where(clean, torch.zeros_like(sig), sig_prev / torch.where(clean, torch.ones_like(sig), sig))
        c1 = ratio
        c0 = ab_prev.sqrt() - ratio * ab.sqrt()
        return c0, c1

    def clip(self, x0: torch.Tensor) -> torch.Tensor:
        """Clamp predicted clean actions when ``clip_sample`` is set (normalised units)."""
        if self.config.clip_sample:
            r = self.config.clip_range
            return x0.clamp(-r, r)
        return x0

    def ddim_step(
        self, x_k: torch.Tensor, x0: torch.Tensor, k: torch.Tensor, k_prev: torch.Tensor
    ) -> torch.Tensor:
        """One deterministic DDIM step per element from level ``k`` to ``k_prev``.

        Args:
            x_k: (B, H, D) noisy actions at levels k.
            x0: (B, H, D) predicted clean actions (clipped here when ``clip_sample`` is set).
            k: (B, H) integer levels; k_prev: (B, H) integer levels, ``k_prev < k``, <= 0 meaning clean.

        Returns:
            (B, H, D) actions at levels k_prev.
        """
        c0, c1 = self.ddim_coefficients(k, k_prev, x_k)
        return self.ddim_apply(x_k, self.clip(x0), c0, c1)

    def implied_x0(self, x_k: torch.Tensor, x0: torch.Tensor, x_prev: torch.Tensor, k: torch.Tensor,
                   k_prev: torch.Tensor) -> torch.Tensor:
        """The clean estimate a (possibly guided) DDIM step implies at its target level, (B, H, D).

        With the step's noise estimate ``eps = (x_k - sqrt(abar_k) x0) / sqrt(1 - abar_k)`` held fixed,
        ``x0' = (x_prev - sqrt(1 - abar_prev) eps) / sqrt(abar_prev)``: equal to ``x0`` for an unguided step, and
        carrying a guidance correction of ``x_prev`` into clean-action space. Where ``k_prev <= 0`` it is ``x_prev``.
        """
        ab, ab_prev = self._abar(k, x_k), self._abar(k_prev, x_k)
        eps = (x_k - ab.sqrt() * x0) / (1.0 - ab).clamp_min(1e-12).sqrt()
        est = (x_prev - (1.0 - ab_prev).sqrt() * eps) / ab_prev.sqrt()
        return torch.where(k_prev.unsqueeze(-1) <= 0, x_prev, est)

    @staticmethod
    def ddim_apply(x_k: torch.Tensor, x0: torch.Tensor, c0: torch.Tensor, c1: torch.Tensor) -> torch.Tensor:
        """The DDIM update with precomputed coefficients: ``c0 * x0 + c1 * x_k``; (B, H, D), c0/c1 (B, H, 1).

        The one implementation of the step: :meth:`ddim_step` and every sampler call it.
        """
        return c0 * x0 + c1 * x_k

    def epsilon_to_sample(self, x_k: torch.Tensor, eps: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """Clean actions implied by a noise prediction: ``(x_k - sqrt(1-abar) eps) / sqrt(abar)``; (B, H, D)."""
        ab = self._abar(k, x_k)
        return (x_k - (1.0 - ab).sqrt() * eps) / ab.sqrt()
