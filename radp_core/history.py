"""The observation history a sampler conditions on: the last N observations, validated and normalised."""

from __future__ import annotations

import torch

from radp_core.policy import Policy

__all__ = ["ObservationHistory"]


class ObservationHistory:
    """The last ``N = policy.config.n_obs_steps`` observations of B environments, normalised.

    ``start(obs)`` fills all N slots with the first observation; ``push(obs)`` drops the oldest. Observations are
    validated by :meth:`Policy.check_obs` ((B, Do) finite, environment units).

    Attributes:
        value: (B, N, Do) normalised observations, oldest first (None before ``start``).
    """

    def __init__(self, policy: Policy):
        self.policy = policy
        self.N = policy.config.n_obs_steps
        self.normalizer = policy.obs_normalizer.frozen()  # fixed while sampling: computed once (hot path)
        self.value: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return 0 if self.value is None else self.value.shape[0]

    def start(self, obs: torch.Tensor) -> torch.Tensor:
        """obs (B, Do) environment units: a new episode in every environment; returns obs as float32."""
        obs = self.policy.check_obs(obs)
        self.value = self.normalizer.normalize(obs).unsqueeze(1).expand(-1, self.N, -1).contiguous()
        return obs

    def push(self, obs: torch.Tensor) -> None:
        """Append obs (B, Do) environment units (same B as ``start``)."""
        if self.value is None:
            raise RuntimeError("call reset(obs) before step(obs)")
        obs = self.policy.check_obs(obs)
        if obs.shape[0] != self.value.shape[0]:
            raise ValueError(f"obs has batch size {obs.shape[0]} but reset() was called with {self.value.shape[0]}")
        self.value = torch.cat([self.value[:, 1:], self.normalizer.normalize(obs).unsqueeze(1)], dim=1)
