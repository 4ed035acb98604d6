"""Guidance as a sampler component: guide + step configuration + gradient mode -> a correction of the queue.

A guide is any callable mapping the predicted clean trajectory ``traj`` (B, H, D) in environment units to a
cost (B,) (a ``radp_guide`` expression, or a plain function). If its signature has a ``levels`` parameter it
also receives the (B, H) noise levels of the sequence. Its gradient is taken (``gradient="network"``, the
paper) through the network with respect to the noisy actions, or (``"x0"``) with respect to the predicted clean
actions, and turned into a correction by :func:`radp_guide.step.guidance_step`, the only place where a cost
becomes a step. A guide that raises, returns NaN, or has a zero/tiny/non-finite gradient never produces a bad
action: that call falls back to the unguided update and ``stats`` says why.
"""

from __future__ import annotations

import inspect
import warnings
from collections.abc import Callable
from typing import TYPE_CHECKING, Literal

import torch

from radp_core.normalizer import AffineMap
from radp_core.stats import SamplerStats
from radp_guide.step import SKIP_REASONS, GuidanceStepConfig, guidance_step

if TYPE_CHECKING:
    from radp_core.denoiser import Denoiser

__all__ = ["Guide", "Guidance", "GradientMode", "GRADIENT_MODES", "check_gradient_mode"]

Guide = Callable[..., torch.Tensor]
GradientMode = Literal["network", "x0"]
GRADIENT_MODES = ("network", "x0")


def check_gradient_mode(gradient: str) -> GradientMode:
    """``gradient`` if it is one of :data:`GRADIENT_MODES`, else ``ValueError`` naming the choices."""
    if gradient not in GRADIENT_MODES:
        raise ValueError(f"gradient must be 'network' (through the network, the paper) or 'x0', got {gradient!r}")
    return gradient


class Guidance:
    """Turns a guide's cost on the predicted clean actions into a correction of the DDIM update.

    Args:
        guide: cost callable, see the module docstring.
        step: :class:`~radp_guide.step.GuidanceStepConfig` (eta, rule, cap).
        gradient: ``"network"`` (the cost's gradient w.r.t. the noisy sequence, back-propagated through the
            network) or ``"x0"`` (w.r.t. the predicted clean actions, no backward pass through the network; the
            correction on x0 is carried into the DDIM update with its coefficient ``c0``).
        actions: the action normaliser's :class:`AffineMap` (normalised -> environment units).
        stats: the sampler's counters.
    """

    def __init__(self, guide: Guide, step: GuidanceStepConfig | None, gradient: GradientMode, actions: AffineMap,
                 stats: SamplerStats):
        self.guide, self.gradient, self.actions, self.stats = guide, check_gradient_mode(gradient), actions, stats
        self.step_config = step or GuidanceStepConfig()
        self._takes_levels = _takes_levels(guide)

    def cost(self, traj: torch.Tensor, levels: torch.Tensor) -> torch.Tensor:
        """traj (B, H, D) environment units -> (B,) cost, shape-checked."""
        cost = self.guide(traj, levels=levels) if self._takes_levels else self.guide(traj)
        cost = torch.as_tensor(cost)
        if cost.shape != (traj.shape[0],):
            raise ValueError(f"guide must return a cost of shape (B,)={(traj.shape[0],)}, got {tuple(cost.shape)}")
        return cost

    def correction(self, denoiser: Denoiser, x: torch.Tensor, levels: torch.Tensor, hist: torch.Tensor,
                   c0: torch.Tensor, features: tuple[torch.Tensor, ...] | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """One network call with the guidance gradient.

        Args:
            x: (B, H, D) noisy normalised actions; levels: (B, H); hist: (B, N, Do); c0: (B, H, 1) DDIM coefficient;
            features: the network's precomputed ``level_features(levels)`` (None: computed in the call).

        Returns:
            x0: (B, H, D) predicted clean normalised actions (detached);
            delta: (B, H, D) correction to subtract from the DDIM update, or None if nothing was applied.
        """
        if self.gradient == "network":
            xg = x.detach().requires_grad_(True)
            x0 = denoiser.predict_with_graph(xg, levels, hist, features)
        else:
            # the cost's graph starts at x0
            x0 = denoiser.predict(x, levels, hist, features).clone().requires_grad_(True)
            xg = x0
        with torch.enable_grad():
            try:
                cost = self.cost(self.actions.unnormalize(x0), levels)
                (grad,) = torch.autograd.grad(cost.sum(), xg, allow_unused=True)
                if grad is None:
                    grad = torch.zeros_like(xg)
            except Exception as e:  # noqa: BLE001 - the control loop must never crash on a bad guide
                reason = f"guide raised {type(e).__name__}: {e}"
                if not self.stats.skipped[reason]:
                    warnings.warn(f"guidance skipped this tick: {reason}", RuntimeWarning, stacklevel=4)
                self.stats.skipped[reason] += x.shape[0]
                return x0.detach(), None
        cost = cost.detach()
        self.stats.last_cost = cost
        res = guidance_step(cost, grad, self.step_config)
        n_applied = int(res.applied.sum())
        self.stats.guided += n_applied
        if n_applied < x.shape[0]:
            for code in res.reason[~res.applied].tolist():
                self.stats.skipped[SKIP_REASONS[code]] += 1
        if not n_applied:
            return x0.detach(), None
        return x0.detach(), (res.delta if self.gradient == "network" else c0 * res.delta)


def _takes_levels(fn: Callable) -> bool:
    try:
        return "levels" in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False
