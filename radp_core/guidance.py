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
from radp_guide.step import SKIP_REASONS, GuidanceStepConfig, StepResult, guidance_step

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
        offset: leading actions of the sequence that lie in the past (a LeRobot policy's, ``action_offset``): the
            guide sees ``traj[:, offset:]``, the actions from the current tick on.
    """

    def __init__(self, guide: Guide, step: GuidanceStepConfig | None, gradient: GradientMode, actions: AffineMap,
                 stats: SamplerStats, offset: int = 0):
        self.guide, self.gradient, self.actions, self.stats = guide, check_gradient_mode(gradient), actions, stats
        self.offset = offset
        self.step_config = step or GuidanceStepConfig()
        # (B,) caps per row for the next calls, queue units, instead of step_config.max_norm (None: the config's);
        # set by the queue sampler for stalled rows (radp_core.queue.StallConfig); such calls take the eager path
        self.max_norm: torch.Tensor | None = None
        self._takes_levels = _takes_levels(guide)
        # the compiled correction (fusable()): f(x, levels, hist, features) -> (x0, cost, StepResult) for
        # gradient="network", f(x0, levels) -> (cost, StepResult) for "x0"
        self.fused: Callable | None = None
        # the first call takes the eager path, so lazy caches (the guide's, the schedule's) fill outside the graph
        self._fused_warm = False
        self.fused_calls = 0  # corrections the compiled function made

    def cost(self, traj: torch.Tensor, levels: torch.Tensor) -> torch.Tensor:
        """traj (B, H, D) environment units -> (B,) cost of ``traj[:, offset:]``, shape-checked."""
        if self.offset:
            traj, levels = traj[:, self.offset :], levels[:, self.offset :]
        cost = self.guide(traj, levels=levels) if self._takes_levels else self.guide(traj)
        cost = torch.as_tensor(cost)
        if cost.shape != (traj.shape[0],):
            raise ValueError(f"guide must return a cost of shape (B,)={(traj.shape[0],)}, got {tuple(cost.shape)}")
        return cost

    def correction(self, denoiser: Denoiser, x: torch.Tensor, levels: torch.Tensor, hist: torch.Tensor,
                   c0: torch.Tensor, features: tuple[torch.Tensor, ...] | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """One network call with the guidance gradient (``step.iters`` guidance steps).

        Args:
            x: (B, H, D) noisy normalised actions; levels: (B, H); hist: (B, N, Do); c0: (B, H, 1) DDIM coefficient;
            features: the network's precomputed ``level_features(levels)`` (None: computed in the call).

        Returns:
            x0: (B, H, D) predicted clean normalised actions at ``x`` (detached);
            delta: (B, H, D) correction to subtract from the DDIM update, or None if nothing was applied.

        With ``iters`` > 1 the cost and gradient are taken again after each step, where the steps so far moved
        the sequence (``"x0"``: the predicted clean actions, no further network call; ``"network"``: the noisy
        sequence, one more forward and backward pass per step), and the steps are summed. ``stats`` count the
        first step; ``stats.last_cost`` is the cost of the unguided prediction.
        """
        if (self.fused is not None and features is not None and self.step_config.iters == 1 and self._fused_warm
                and self.max_norm is None):
            out = self._correction_fused(denoiser, x, levels, hist, features, c0)
            if out is not None:
                return out
        self._fused_warm = True
        x0 = None
        if self.gradient == "x0":
            x0 = denoiser.predict(x, levels, hist, features)
        total = None
        for i in range(self.step_config.iters):
            shift = 0.0 if total is None else total
            if self.gradient == "network":
                xg = (x - shift).detach().requires_grad_(True)
                pred = denoiser.predict_with_graph(xg, levels, hist, features)
                if i == 0:
                    x0 = pred.detach()
            else:
                # the cost's graph starts at x0
                pred = xg = (x0 - shift).clone().requires_grad_(True)
            res = self._step(pred, xg, levels, first=i == 0)
            if res is None:
                break
            total = res if total is None else total + res
        if total is None:
            return x0.detach(), None
        return x0.detach(), (total if self.gradient == "network" else c0 * total)

    def _step(self, x0: torch.Tensor, xg: torch.Tensor, levels: torch.Tensor, first: bool) -> torch.Tensor | None:
        """One guidance step: the cost of x0 (B, H, D), its gradient w.r.t. xg -> the step (B, H, D) or None."""
        with torch.enable_grad():
            try:
                cost = self.cost(self.actions.unnormalize(x0), levels)
                (grad,) = torch.autograd.grad(cost.sum(), xg, allow_unused=True)
                if grad is None:
                    grad = torch.zeros_like(xg)
            except Exception as e:  # noqa: BLE001 - the control loop must never crash on a bad guide
                self._skip_all(f"guide raised {type(e).__name__}: {e}", x0.shape[0])
                return None
        cost = cost.detach()
        return self._record(cost, guidance_step(cost, grad, self.step_config, self.max_norm), first)

    def _skip_all(self, reason: str, n: int) -> None:
        if not self.stats.skipped[reason]:
            warnings.warn(f"guidance skipped this tick: {reason}", RuntimeWarning, stacklevel=6)
        self.stats.skipped[reason] += n

    def _record(self, cost: torch.Tensor, res: StepResult, first: bool) -> torch.Tensor | None:
        """Count a step's outcome in ``stats`` (the first step of a call) -> its delta, or None if none applied."""
        n_applied = int(res.applied.sum())
        if first:
            self.stats.last_cost = cost
            self.stats.guided += n_applied
            if n_applied < cost.shape[0]:
                for code in res.reason[~res.applied].tolist():
                    self.stats.skipped[SKIP_REASONS[code]] += 1
        return res.delta if n_applied else None

    # ------------------------------------------------------------------ the fused, compiled correction
    def fusable(self, policy, network) -> Callable:
        """The correction as one function of tensors, for :func:`radp_core.fast.compile_tick`; the same numbers
        as :meth:`correction`.

        ``gradient="network"``: ``f(x, levels, hist, features) -> (x0, cost, StepResult)``, the network
        (``network``, a stand-in for ``policy.model`` called with the features), the guide's cost, its gradient
        w.r.t. x (``torch.func.grad``, no autograd tape) and the guidance step. ``"x0"``: ``f(x0, levels) ->
        (cost, StepResult)``, the guide's cost of the predicted clean actions x0 (B, H, D) normalised, its
        gradient w.r.t. x0 and the step (the network runs before it, compiled on its own)."""
        if self.gradient == "x0":

            def correction_x0(x0, levels):
                def objective(xx):
                    cost = self.cost(self.actions.unnormalize(xx), levels)
                    return cost.sum(), cost

                grad, cost = torch.func.grad(objective, has_aux=True)(x0)
                return cost, guidance_step(cost, grad, self.step_config)

            return correction_x0

        def correction(x, levels, hist, features):
            def objective(xx):
                x0 = policy.predict_x0(xx, levels, hist, features, network)
                cost = self.cost(self.actions.unnormalize(x0), levels)
                return cost.sum(), (x0, cost)

            grad, (x0, cost) = torch.func.grad(objective, has_aux=True)(x)
            return x0, cost, guidance_step(cost, grad, self.step_config)

        return correction

    def _correction_fused(self, denoiser: Denoiser, x, levels, hist, features, c0):
        x0 = denoiser.predict(x, levels, hist, features) if self.gradient == "x0" else None
        try:
            with torch.no_grad():
                if x0 is None:
                    x0, cost, res = self.fused(x, levels, hist, features)
                else:
                    cost, res = self.fused(x0, levels)
        except Exception as e:  # noqa: BLE001 - a guide the compiler cannot take (or one that raises): eager path
            warnings.warn(f"the compiled guided tick failed ({type(e).__name__}: {e}); using the eager path from "
                          "now on", RuntimeWarning, stacklevel=5)
            self.fused = None
            return None
        if self.gradient == "network":
            denoiser.stats.network_calls += 1
        self.fused_calls += 1
        delta = self._record(cost, res, first=True)
        return x0, (delta if delta is None or self.gradient == "network" else c0 * delta)


def _takes_levels(fn: Callable) -> bool:
    try:
        return "levels" in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False
