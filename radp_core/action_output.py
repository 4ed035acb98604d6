"""The action output: normalised actions -> environment units, always finite and inside the action bounds."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from radp_core.normalizer import AffineMap
from radp_core.stats import SamplerStats

__all__ = ["ActionOutput"]


class ActionOutput:
    """Unnormalise, repair and clamp executed actions.

    A non-finite entry (never expected) is replaced by the previous action's entry (or the centre of the bounds
    on the first tick) and counted in ``stats.repaired_actions``; with ``max_change`` the change from the
    previous action is limited to that Euclidean norm (a slew-rate limit on the command: a guided plan that
    swings does not make the executed motion jerk; counted in ``stats.limited_actions``); with ``max_accel`` the
    change of that change, ``||(a_t - a_{t-1}) - (a_{t-1} - a_{t-2})||``, is limited first (a second-order
    limit: the command cannot reverse its direction from one tick to the next; the first action of an episode
    counts as at rest; counted there too); with ``action_filter`` (e.g. :class:`radp_guide.shield.SafetyFilter`)
    the limited action is then passed through that function, (B, D) -> (B, D) environment units (a safety filter
    wins over the slew limits; a non-finite result is an error); then every action is clamped to ``[lo, hi]``
    (which wins over all).

    Args:
        actions: the action normaliser's :class:`AffineMap`; lo, hi: (D,) bounds in environment units;
        max_change: None, or the largest change of the action per tick (environment units, > 0);
        max_accel: None, or the largest change of that change per tick (environment units per tick^2, > 0);
        action_filter: None, or a function (B, D) -> (B, D) of environment-unit actions.
    """

    def __init__(self, actions: AffineMap, lo: torch.Tensor, hi: torch.Tensor, stats: SamplerStats,
                 max_change: float | None = None, max_accel: float | None = None,
                 action_filter: Callable[[torch.Tensor], torch.Tensor] | None = None):
        if max_change is not None and not (math.isfinite(max_change) and max_change > 0):
            raise ValueError(f"max_action_change must be None or a finite number > 0 (environment units per tick), "
                             f"got {max_change}")
        if max_accel is not None and not (math.isfinite(max_accel) and max_accel > 0):
            raise ValueError(f"max_action_accel must be None or a finite number > 0 (environment units per "
                             f"tick^2), got {max_accel}")
        if action_filter is not None and not callable(action_filter):
            raise ValueError(f"action_filter must be None or a function (B, D) -> (B, D) of actions in environment "
                             f"units, got {type(action_filter).__name__}")
        self.actions, self.lo, self.hi, self.stats = actions, lo, hi, stats
        self.action_filter = action_filter
        self.max_change, self.max_accel = max_change, max_accel
        self.last: torch.Tensor | None = None
        self.before_last: torch.Tensor | None = None

    def reset(self) -> None:
        """A new episode: forget the previous actions (and the action filter's state, if it has a ``reset``)."""
        self.last = self.before_last = None
        if callable(getattr(self.action_filter, "reset", None)):
            self.action_filter.reset()

    def emit(self, a_norm: torch.Tensor) -> torch.Tensor:
        """(B, D) normalised -> (B, D) environment units, finite and inside the action bounds."""
        a = self.actions.unnormalize_out(a_norm)
        if not bool(torch.isfinite(a).all()):  # never expected; repaired, counted, never emitted
            bad = ~torch.isfinite(a)
            self.stats.repaired_actions += int(bad.sum())
            fallback = self.last if self.last is not None else (self.lo + self.hi) / 2
            a = torch.where(bad, fallback.expand_as(a), a)
        if self.max_accel is not None and self.before_last is not None and self.before_last.shape == a.shape:
            a = self._limit(a, 2 * self.last - self.before_last, self.max_accel)  # from the constant-velocity one
        if self.max_change is not None and self.last is not None:
            a = self._limit(a, self.last, self.max_change)
        if self.action_filter is not None:
            filtered = self.action_filter(a)
            if filtered.shape != a.shape or not bool(torch.isfinite(filtered).all()):
                raise ValueError(f"action_filter must return finite actions of shape {tuple(a.shape)} (environment "
                                 f"units), got shape {tuple(filtered.shape)}")
            a = filtered.to(a.dtype)
        a = torch.clamp(a, self.lo, self.hi)
        # the first action of an episode starts at rest: the second may differ from it by max_accel only
        self.before_last, self.last = (self.last if self.last is not None else a), a
        self.stats.ticks += 1
        return a

    def _limit(self, a: torch.Tensor, origin: torch.Tensor, cap: float) -> torch.Tensor:
        """(B, D) ``a``, moved to within ``cap`` of ``origin`` where it is farther (counted in ``limited_actions``)."""
        step = a - origin
        norm = step.norm(dim=-1, keepdim=True)
        over = norm > cap
        if not bool(over.any()):
            return a
        self.stats.limited_actions += int(over.sum())
        return torch.where(over, origin + step * (cap / norm.clamp_min(1e-12)), a)
