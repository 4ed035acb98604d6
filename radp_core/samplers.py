"""Build any sampler by name: ``"radp"`` (the queue), ``"dp"``, ``"guided-dp"``."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Literal

from radp_core.baselines import DiffusionPolicySampler
from radp_core.guidance import GradientMode, Guide, check_gradient_mode
from radp_core.history import ObservationLimits
from radp_core.policy import Policy
from radp_core.queue import QueueSampler, StallConfig, check_candidates
from radp_core.sampling import SamplerBase
from radp_guide._checks import check_fields
from radp_guide.step import GuidanceStepConfig

__all__ = ["SamplerName", "SAMPLERS", "SamplerConfig", "CandidatesConfig", "StallConfig", "make_sampler"]


class SamplerName(StrEnum):
    """The samplers :func:`make_sampler` builds."""

    RADP = "radp"
    DP = "dp"
    GUIDED_DP = "guided-dp"


SAMPLERS = tuple(s.value for s in SamplerName)


@dataclass(frozen=True)
class CandidatesConfig:
    """Several RA-DP queues per environment, executing the one the guide charges least (:class:`QueueSampler`).

    Attributes:
        n: queues per environment (>= 2).
        switch_margin: in [0, 1): keep executing a queue until another's cost is below ``(1 - m)`` times its own.
        resample: None, or a cost ratio >= 1: a queue charged this many times the executed one's cost is replaced by
            a renoised copy of the executed plan.
    """

    n: int = 4
    switch_margin: float = 0.0
    resample: float | None = None

    def __post_init__(self) -> None:
        check_fields(self)
        if isinstance(self.n, bool) or not isinstance(self.n, int) or self.n < 2:
            raise ValueError(f"CandidatesConfig.n must be an int >= 2 (queues per environment; None: one), "
                             f"got {self.n!r}")
        try:
            check_candidates(self.n, self.switch_margin, self.resample)
        except ValueError as e:
            raise ValueError(f"CandidatesConfig: {e}") from None


@dataclass(frozen=True)
class SamplerConfig:
    """How a sampler acts, whichever sampler it is: :func:`make_sampler` takes it whole.

    Attributes:
        step: the guidance step (:class:`~radp_guide.step.GuidanceStepConfig`: ``eta``, ``max_norm``, ``iters``).
        gradient: the guidance gradient through the network (``"network"``, the paper) or w.r.t. the predicted
            clean actions (``"x0"``).
        max_action_change: slew-rate limit of the executed action, action units (m for tcp targets) per tick
            (None: off).
        max_action_accel: its second-order limit, action units per tick^2 (None: off).
        candidates: several RA-DP queues per environment (None: one, the paper's sampler; RA-DP only).
        stall: a larger guidance step where an environment's commands have stalled while its guide still charges
            (:class:`~radp_core.queue.StallConfig`; None: off; RA-DP only).
        compile: run the RA-DP tick through compiled graphs (:class:`QueueSampler`'s ``compile``; RA-DP only):
            True, False, or ``"auto"`` (compiled at a batch of one queue where a C++ compiler exists: a robot's
            tick; eager at the evaluation's batch of 50, where compiling does not pay).
        seed: the noise generator's seed.
    """

    step: GuidanceStepConfig = field(default_factory=GuidanceStepConfig)
    gradient: GradientMode = "network"
    max_action_change: float | None = None
    max_action_accel: float | None = None
    candidates: CandidatesConfig | None = None
    stall: StallConfig | None = None
    compile: bool | Literal["auto"] = False
    seed: int = 0

    def __post_init__(self) -> None:
        check_fields(self)
        if not isinstance(self.step, GuidanceStepConfig):
            raise ValueError(f"SamplerConfig.step must be a GuidanceStepConfig, got {self.step!r}")
        check_gradient_mode(self.gradient)
        for name, units in (("max_action_change", "action units per tick"),
                            ("max_action_accel", "action units per tick^2")):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v)
                                  or v <= 0):
                raise ValueError(f"SamplerConfig.{name} must be None (off) or a finite number > 0 ({units}), "
                                 f"got {v!r}")
        if self.candidates is not None and not isinstance(self.candidates, CandidatesConfig):
            raise ValueError(f"SamplerConfig.candidates must be a CandidatesConfig or None, got {self.candidates!r}")
        if self.stall is not None and not isinstance(self.stall, StallConfig):
            raise ValueError(f"SamplerConfig.stall must be a StallConfig or None, got {self.stall!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ValueError(f"SamplerConfig.seed must be an int, got {self.seed!r}")


def make_sampler(name: SamplerName | str, policy: Policy, guide: Guide | None = None,
                 config: SamplerConfig | None = None, *, action_filter=None,
                 obs_limits: ObservationLimits | None = None, action_horizon: int = 8) -> SamplerBase:
    """Build a sampler by name: ``"radp"`` (queue, guided when ``guide`` is given), ``"dp"`` (unguided
    baseline, ``guide`` ignored) or ``"guided-dp"`` (DP with guidance at every DDIM step), acting as ``config``
    says (a :class:`SamplerConfig`; None: the defaults). ``config.candidates``, ``config.stall`` and
    ``config.compile`` are options of the RA-DP sampler only. ``action_filter``: applied to every executed
    action (all three samplers); ``action_horizon``: actions per DP plan."""
    try:
        name = SamplerName(name)
    except ValueError:
        raise ValueError(f"unknown sampler {name!r}; choose one of {SAMPLERS}") from None
    c = SamplerConfig() if config is None else config
    if not isinstance(c, SamplerConfig):
        raise ValueError(f"config must be a SamplerConfig, got {type(c).__name__}")
    if name is not SamplerName.RADP and (c.candidates is not None or c.stall is not None or c.compile):
        raise ValueError(f"SamplerConfig.candidates, stall and compile are options of the RA-DP queue sampler, not "
                         f"of {name.value!r}")
    common = dict(seed=c.seed, obs_limits=obs_limits, max_action_change=c.max_action_change,
                  max_action_accel=c.max_action_accel, action_filter=action_filter)
    if name is SamplerName.RADP:
        k = c.candidates
        n, margin, resample = (1, 0.0, None) if k is None else (k.n, k.switch_margin, k.resample)
        return QueueSampler(policy, guide=guide, step=c.step, gradient=c.gradient, candidates=n, switch_margin=margin,
                            resample=resample, compile=c.compile, stall=c.stall, **common)
    if name is SamplerName.DP:
        return DiffusionPolicySampler(policy, guide=None, action_horizon=action_horizon, **common)
    if guide is None:
        raise ValueError("sampler 'guided-dp' needs a guide")
    return DiffusionPolicySampler(policy, guide=guide, step=c.step, action_horizon=action_horizon,
                                  gradient=c.gradient, **common)
