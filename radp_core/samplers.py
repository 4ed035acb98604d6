"""Build any sampler by name: ``"radp"`` (the queue), ``"dp"``, ``"guided-dp"``."""

from __future__ import annotations

from enum import StrEnum

from radp_core.baselines import DiffusionPolicySampler
from radp_core.guidance import GradientMode, Guide
from radp_core.history import ObservationLimits
from radp_core.policy import Policy
from radp_core.queue import QueueSampler
from radp_core.sampling import SamplerBase
from radp_guide.step import GuidanceStepConfig

__all__ = ["SamplerName", "SAMPLERS", "make_sampler"]


class SamplerName(StrEnum):
    """The samplers :func:`make_sampler` builds."""

    RADP = "radp"
    DP = "dp"
    GUIDED_DP = "guided-dp"


SAMPLERS = tuple(s.value for s in SamplerName)


def make_sampler(name: SamplerName | str, policy: Policy, guide: Guide | None = None,
                 step: GuidanceStepConfig | None = None, action_horizon: int = 8, seed: int = 0,
                 gradient: GradientMode = "network", obs_limits: ObservationLimits | None = None,
                 max_action_change: float | None = None, candidates: int = 1, switch_margin: float = 0.0,
                 resample: float | None = None, max_action_accel: float | None = None,
                 action_filter=None) -> SamplerBase:
    """Build a sampler by name: ``"radp"`` (queue, guided when ``guide`` is given), ``"dp"`` (unguided
    baseline, ``guide`` ignored) or ``"guided-dp"`` (DP with guidance at every DDIM step). ``candidates``: queues
    per environment of the RA-DP sampler (:class:`QueueSampler`, with its ``switch_margin`` and ``resample``); the
    DP samplers take 1 only. ``action_filter``: applied to every executed action (all three samplers)."""
    try:
        name = SamplerName(name)
    except ValueError:
        raise ValueError(f"unknown sampler {name!r}; choose one of {SAMPLERS}") from None
    if (candidates != 1 or switch_margin or resample is not None) and name is not SamplerName.RADP:
        raise ValueError(f"candidates > 1 is an option of the RA-DP queue sampler, not of {name.value!r}")
    if name is SamplerName.RADP:
        return QueueSampler(policy, guide=guide, step=step, seed=seed, gradient=gradient, obs_limits=obs_limits,
                            max_action_change=max_action_change, max_action_accel=max_action_accel,
                            action_filter=action_filter, candidates=candidates,
                            switch_margin=switch_margin, resample=resample)
    if name is SamplerName.DP:
        return DiffusionPolicySampler(policy, guide=None, action_horizon=action_horizon, seed=seed,
                                      obs_limits=obs_limits, max_action_change=max_action_change,
                                      max_action_accel=max_action_accel, action_filter=action_filter)
    if guide is None:
        raise ValueError("sampler 'guided-dp' needs a guide")
    return DiffusionPolicySampler(policy, guide=guide, step=step, action_horizon=action_horizon, seed=seed,
                                  gradient=gradient, obs_limits=obs_limits, max_action_change=max_action_change,
                                  max_action_accel=max_action_accel, action_filter=action_filter)
