"""The action output: normalised actions -> environment units, always finite and inside the action bounds."""

from __future__ import annotations

import math

import torch

from radp_core.normalizer import AffineMap
from radp_core.stats import SamplerStats

__all__ = ["ActionOutput"]


class ActionOutput:
    """Unnormalise, repair and clamp executed actions.

    A non-finite entry (never expected) is replaced by the previous action's entry (or the centre of the bounds
    on the first tick) and counted in ``stats.repaired_actions``; with ``max_change`` the change from the
    previous action is limited to that Euclidean norm (a slew-rate limit on the command: a guided plan that
    swings does not make the executed motion jerk; counted in ``stats.limited_actions``); then every action is
    clamped to ``[lo, hi]``.

    Args:
        actions: the action normaliser's :class:`AffineMap`; lo, hi: (D,) bounds in environment units;
        max_change: None, or the largest change of the action per tick (environment units, > 0).
    """

    def __init__(self, actions: AffineMap, lo: torch.Tensor, hi: torch.Tensor, stats: SamplerStats,
                 max_change: float | None = None):
        if max_change is not None and not (math.isfinite(max_change) and max_change > 0):
            raise ValueError(f"max_action_change must be None or a finite number > 0 (environment units per tick), "
                             f"got {max_change}")
        self.actions, self.lo, self.hi, self.stats = actions, lo, hi, stats
        self.max_change = max_change
        self.last: torch.Tensor | None = None

    def reset(self) -> None:
        self.last = None

    def emit(self, a_norm: torch.Tensor) -> torch.Tensor:
        """(B, D) normalised -> (B, D) environment units, finite and inside the action bounds."""
        a = self.actions.unnormalize_out(a_norm)
        if not bool(torch.isfinite(a).all()):  # never expected; repaired, counted, never emitted
            bad = ~torch.isfinite(a)
            self.stats.repaired_actions += int(bad.sum())
            fallback = self.last if self.last is not None else (self.lo + self.hi) / 2
            a = torch.where(bad, fallback.expand_as(a), a)
        if self.max_change is not None and self.last is not None:
            step = a - self.last
            norm = step.norm(dim=-1, keepdim=True)
            over = norm > self.max_change
            if bool(over.any()):
                self.stats.limited_actions += int(over.sum())
                a = torch.where(over, self.last + step * (self.max_change / norm.clamp_min(1e-12)), a)
        a = torch.clamp(a, self.lo, self.hi)
        self.last = a
        self.stats.ticks += 1
        return a
