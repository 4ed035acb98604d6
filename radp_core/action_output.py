"""The action output: normalised actions -> environment units, always finite and inside the action bounds."""

from __future__ import annotations

import torch

from radp_core.normalizer import AffineMap
from radp_core.stats import SamplerStats

__all__ = ["ActionOutput"]


class ActionOutput:
    """Unnormalise, repair and clamp executed actions.

    A non-finite entry (never expected) is replaced by the previous action's entry (or the centre of the bounds
    on the first tick) and counted in ``stats.repaired_actions``; then every action is clamped to ``[lo, hi]``.

    Args:
        actions: the action normaliser's :class:`AffineMap`; lo, hi: (D,) bounds in environment units.
    """

    def __init__(self, actions: AffineMap, lo: torch.Tensor, hi: torch.Tensor, stats: SamplerStats):
        self.actions, self.lo, self.hi, self.stats = actions, lo, hi, stats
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
        a = torch.clamp(a, self.lo, self.hi)
        self.last = a
        self.stats.ticks += 1
        return a
