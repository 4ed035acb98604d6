"""What the RA-DP queue sampler and the DP baselines share: the sampler interface and its parts.

Every sampler has the same interface (:class:`Sampler`)::

    sampler.reset(obs)          # obs: (B, Do) environment units; starts a new episode in every environment
    action = sampler.step(obs)  # obs: (B, Do) latest observation -> action (B, D) environment units

and is a composition of four parts, each in its own module:

==========================================  ===========================================================
:class:`~radp_core.history.ObservationHistory`  the last N observations, validated and normalised
:class:`~radp_core.denoiser.Denoiser`           network + prediction-type conversion + the DDIM step
:class:`~radp_core.guidance.Guidance`           guide + step rule + gradient mode -> correction, stats
:class:`~radp_core.action_output.ActionOutput`  unnormalise, repair, clamp the executed action
==========================================  ===========================================================

:class:`SamplerBase` builds the parts from a policy; a sampler only says which levels to denoise when
(:mod:`radp_core.queue`, :mod:`radp_core.baselines`). :func:`radp_core.samplers.make_sampler` builds any of them
by name.
"""

from __future__ import annotations

from typing import Protocol

import torch

from radp_core.action_output import ActionOutput
from radp_core.denoiser import Denoiser
from radp_core.guidance import GradientMode, Guidance, Guide, check_gradient_mode
from radp_core.history import ObservationHistory, ObservationLimits
from radp_core.policy import Policy
from radp_core.stats import SamplerStats
from radp_guide.step import GuidanceStepConfig

__all__ = ["Sampler", "SamplerBase", "SamplerStats", "Guide"]


class Sampler(Protocol):
    """Anything that acts on a batch of environments: ``reset(obs (B, Do))``, ``step(obs (B, Do)) -> (B, D)``."""

    def reset(self, obs: torch.Tensor) -> None: ...

    def step(self, obs: torch.Tensor) -> torch.Tensor: ...


class SamplerBase:
    """The parts every sampler is made of, built from one policy.

    Args:
        policy: a trained :class:`~radp_core.policy.Policy` (put in eval mode; its weights are frozen).
        guide: optional cost callable, see :mod:`radp_core.guidance`.
        step: :class:`~radp_guide.step.GuidanceStepConfig` (eta, rule, cap).
        seed: seed of the sampler's own noise generator (same seed + same observations = same actions).
        gradient: ``"network"`` (the paper) or ``"x0"``, see :class:`~radp_core.guidance.Guidance`.
        obs_limits: :class:`~radp_core.history.ObservationLimits` (warning / error beyond the training range).
        max_action_change: optional slew-rate limit of the executed action (environment units per tick), see
            :class:`~radp_core.action_output.ActionOutput`; max_action_accel: its second-order limit (environment
            units per tick^2); action_filter: a function applied to each executed action after those limits
            (environment units, (B, D) -> (B, D)), e.g. :class:`radp_guide.shield.SafetyFilter`.

    Attributes:
        history, denoiser, guidance (None without a guide), output: the parts; stats: their shared counters.
    """

    def __init__(self, policy: Policy, guide: Guide | None = None, step: GuidanceStepConfig | None = None,
                 seed: int = 0, gradient: GradientMode = "network", obs_limits: ObservationLimits | None = None,
                 max_action_change: float | None = None, max_action_accel: float | None = None,
                 action_filter=None):
        check_gradient_mode(gradient)  # also without a guide: a typo is an error, not a silent default
        self.policy = policy.eval()
        self.policy.requires_grad_(False)
        self.stats = SamplerStats()
        cfg = policy.config
        self.H, self.D, self.K, self.tau = cfg.horizon, cfg.action_dim, policy.K, policy.tau
        #: leading actions of the sequence that lie in the past (0 for radp policies; radp_core.lerobot)
        self.offset = int(getattr(policy, "action_offset", 0))
        actions = policy.action_normalizer.frozen()
        self.history = ObservationHistory(policy, self.stats, obs_limits)
        self.denoiser = Denoiser(policy, self.stats)
        self.guidance = None if guide is None else Guidance(guide, step, gradient, actions, self.stats,
                                                            offset=self.offset)
        self.output = ActionOutput(actions, *policy.action_bounds(), self.stats, max_change=max_action_change,
                                   max_accel=max_action_accel, action_filter=action_filter)
        self.generator = torch.Generator().manual_seed(seed)

    @property
    def guide(self) -> Guide | None:
        return None if self.guidance is None else self.guidance.guide

    @property
    def batch_size(self) -> int:
        return self.history.batch_size

    def _noise(self, *shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=self.generator)

    def _start(self, obs: torch.Tensor) -> torch.Tensor:
        """A new episode: history filled with obs (B, Do), output reset; returns obs as float32."""
        obs = self.history.start(obs)
        self.output.reset()
        return obs

    def _denoise(self, x: torch.Tensor, levels: torch.Tensor, c0: torch.Tensor, c1: torch.Tensor) -> torch.Tensor:
        """One (guided) DDIM step of the whole sequence: (B, H, D) -> (B, H, D)."""
        return self.denoiser.step(x, levels, self.history.value, c0, c1, self.guidance).x_prev
