"""Diffusion Policy (DP) and Guided-DP behind the sampler interface (the paper's baselines).

DP (Chi et al., 2023) predicts a whole sequence with H DDIM steps from pure noise, all actions sharing one
level (K, K - tau, ..., tau -> clean; ``floor(m K / H)`` for m = H .. 1 when H does not divide K, as a LeRobot
policy's K = 100 and H = 16), executes the first ``action_horizon`` actions open-loop and then replans.
Guided-DP applies the same guidance as RA-DP at every one of those H DDIM steps.

A policy whose sequence starts ``policy.action_offset`` steps in the past (LeRobot's DiffusionPolicy: its horizon
begins at the oldest of its ``n_obs_steps`` observations, :mod:`radp_core.lerobot`) is denoised whole, and only
its actions from the offset on are executed, planned and charged by the guide.
"""

from __future__ import annotations

import torch

from radp_core.guidance import GradientMode, Guide
from radp_core.history import ObservationLimits
from radp_core.policy import Policy
from radp_core.sampling import SamplerBase
from radp_guide.step import GuidanceStepConfig

__all__ = ["DiffusionPolicySampler"]


class DiffusionPolicySampler(SamplerBase):
    """DP / Guided-DP: replan every ``action_horizon`` ticks with H (guided) DDIM steps.

    Args:
        policy: a policy (normally trained with ``noise_levels="shared"``).
        guide: None for DP, a cost callable for Guided-DP.
        step: guidance step configuration.
        action_horizon: Ha, actions executed per plan, 1 <= Ha <= H.
        seed: noise generator seed.
    """

    def __init__(self, policy: Policy, guide: Guide | None = None, step: GuidanceStepConfig | None = None,
                 action_horizon: int = 8, seed: int = 0, gradient: GradientMode = "network",
                 obs_limits: ObservationLimits | None = None, max_action_change: float | None = None,
                 max_action_accel: float | None = None, action_filter=None):
        super().__init__(policy, guide=guide, step=step, seed=seed, gradient=gradient, obs_limits=obs_limits,
                         max_action_change=max_action_change, max_action_accel=max_action_accel,
                         action_filter=action_filter)
        if not isinstance(action_horizon, int) or not 1 <= action_horizon <= self.H - self.offset:
            raise ValueError(f"action_horizon must be an int in [1, H - action_offset = {self.H - self.offset}], got "
                             f"{action_horizon!r}")
        self.action_horizon = action_horizon
        self._plan: torch.Tensor | None = None  # (B, Ha, D) normalised
        self._next = 0
        self._coef: list[tuple[torch.Tensor, ...]] = []

    def reset(self, obs: torch.Tensor) -> None:
        """Start an episode: obs (B, Do) environment units. Planning happens at the first ``step``."""
        obs = self._start(obs)
        B, H, K = obs.shape[0], self.H, self.K
        like = torch.empty(0)
        self._coef = []
        for m in range(H, 0, -1):  # levels floor(m K / H): m * tau when H divides K
            k = torch.full((B, H), m * K // H, dtype=torch.long)
            c0, c1 = self.policy.noise.ddim_coefficients(k, torch.full_like(k, (m - 1) * K // H), like)
            self._coef.append((k, c0, c1))
        self._plan = None
        self._next = 0

    def plan(self) -> torch.Tensor:
        """H (guided) DDIM steps from pure noise on the current history -> (B, H - action_offset, D) normalised
        actions, from the current tick on."""
        x = self._noise(self.batch_size, self.H, self.D)
        for k, c0, c1 in self._coef:
            x = self._denoise(x, k, c0, c1)
        return x[:, self.offset :]

    def plan_chunk(self, obs: torch.Tensor | None) -> torch.Tensor:
        """One replan on the latest observation: obs (B, Do) -> its H' = H - action_offset actions (B, H', D),
        environment units, each
        through the action output in order (finite, inside the bounds, slew-limited when set). The latency-aware
        protocol (:mod:`radp_core.realtime`) decides which of them execute. ``obs=None``: condition on
        :attr:`history` as it is (set by the caller)."""
        if not self._coef:
            raise RuntimeError("call reset(obs) before plan_chunk(obs)")
        if obs is not None:
            self.history.push(obs)
        x = self.plan()
        return torch.stack([self.output.emit(x[:, h]) for h in range(x.shape[1])], dim=1)

    def step(self, obs: torch.Tensor) -> torch.Tensor:
        """One control tick: obs (B, Do) -> action (B, D) environment units; replans every Ha ticks."""
        if not self._coef:
            raise RuntimeError("call reset(obs) before step(obs)")
        self.history.push(obs)
        if self._plan is None or self._next >= self.action_horizon:
            self._plan = self.plan()[:, : self.action_horizon]
            self._next = 0
        a = self._plan[:, self._next]
        self._next += 1
        return self.output.emit(a)
