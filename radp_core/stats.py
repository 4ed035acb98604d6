"""Counters every sampler keeps (shared by its components)."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import torch

__all__ = ["SamplerStats"]


@dataclass
class SamplerStats:
    """Counters of one sampler since construction (``reset`` does not clear them).

    Attributes:
        ticks: calls of ``step``; network_calls: forward passes of the network.
        guided: guidance corrections applied (per batch element); skipped: per-reason counts of guidance that
            was requested but not applied (``"zero cost"``, ``"guide raised: ..."``, ...).
        repaired_actions: action entries that were non-finite and replaced (should stay 0).
        limited_actions: actions whose change was limited by ``max_action_change``.
        obs_out_of_range: observation entries beyond the warning limit of the training range
            (:class:`~radp_core.history.ObservationLimits`).
        last_cost: (B,) guidance cost of the latest guided network call, or None.
        stalled: calls of an environment made with :class:`~radp_core.queue.StallConfig`'s larger step cap.
    """

    ticks: int = 0
    network_calls: int = 0
    guided: int = 0
    skipped: Counter = field(default_factory=Counter)
    repaired_actions: int = 0
    obs_out_of_range: int = 0
    limited_actions: int = 0
    last_cost: torch.Tensor | None = None
    stalled: int = 0
