"""The guidance step: the one place where a cost and its gradient become a correction.

Given, per batch element b, the guidance cost ``f_b`` (a scalar >= 0) and its gradient ``g_b`` with respect to
the noisy action queue, the correction subtracted from the queue after the DDIM step is

- ``rule="polyak"`` (Shen et al., 2024): ``delta_b = eta * f_b / ||g_b||^2 * g_b``. For a locally linear cost
  this is the step that would bring ``f_b`` to zero; its norm is ``eta * f_b / ||g_b||``.
- ``rule="literal"`` (RA-DP's Algorithm 1, line 5): ``delta_b = eta * g_b / ||g_b||^2``, norm ``eta / ||g_b||``.

Properties worth knowing (tested in ``tests/test_guidance_step.py``):

- The literal step grows without bound as ``||g|| -> 0``: far from every obstacle the gradient of a smooth cost
  vanishes and the literal step explodes. It must not be used without ``max_norm``.
- With a cost whose tail never reaches zero, e.g. the paper's sigmoid repulsion ``omega * sigmoid(-lambda *
  (d^2 - r^2))``, far away ``||g|| ~ 2 lambda d f``, so the Polyak step has norm ``~ eta / (2 lambda d)``: it
  does *not* vanish with distance and pushes the trajectory on every tick. Costs with compact support (zero
  beyond a margin, such as ``Repel(form="metric")``) give ``f = 0`` and therefore no step at all away from
  obstacles, so they are the default. For tail costs set ``min_cost`` (the cost below which no step is made).

Safeguards of both rules, each per batch element (one environment's gradient never scales another's):
no step when ``f <= min_cost``, when ``f`` or ``g`` is non-finite, or when ``||g|| <= min_grad_norm``; the
step norm is capped at ``max_norm``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from radp_guide._checks import check_fields, nonnegative, positive

__all__ = ["GuidanceStepConfig", "StepResult", "guidance_step", "SKIP_REASONS"]

#: codes of :attr:`StepResult.reason`
SKIP_REASONS = {0: "applied", 1: "zero cost", 2: "non-finite cost or gradient", 3: "gradient too small"}


@dataclass
class GuidanceStepConfig:
    """Step-size rule.

    Attributes:
        eta: step size (dimensionless for Polyak; squared queue units for the literal rule).
        rule: ``"polyak"`` or ``"literal"``.
        max_norm: cap on ``||delta_b||`` per batch element, in the queue's (normalised) units; ``inf`` disables.
        min_grad_norm: no step when ``||g_b||`` is at or below this.
        min_cost: no step when ``f_b`` is at or below this (0 for compact-support costs).
        iters: guidance steps per denoising call (>= 1). With more than one, the cost and its gradient are
            evaluated again where the previous steps moved the sequence and the steps add up (the correction
            approaches the nearest zero of a compact-support cost instead of one linearised step towards it);
            each step is capped at ``max_norm`` on its own. 1: the paper's single step.
    """

    eta: float = 1.0
    rule: str = "polyak"
    max_norm: float = 1.0
    min_grad_norm: float = 1e-8
    min_cost: float = 0.0
    iters: int = 1

    def __post_init__(self) -> None:
        check_fields(self)
        self.eta = nonnegative(self.eta, "eta", "dimensionless (polyak) or squared queue units (literal)")
        if self.rule not in ("polyak", "literal"):
            raise ValueError(f"rule must be 'polyak' or 'literal', got {self.rule!r}")
        self.max_norm = positive(self.max_norm, "max_norm", "queue units; inf disables the cap", allow_inf=True)
        self.min_grad_norm = nonnegative(self.min_grad_norm, "min_grad_norm", "cost per queue unit")
        self.min_cost = nonnegative(self.min_cost, "min_cost", "cost units")
        if isinstance(self.iters, bool) or not isinstance(self.iters, int) or self.iters < 1:
            raise ValueError(f"iters must be an int >= 1 (guidance steps per denoising call), got {self.iters!r}")


class StepResult(NamedTuple):
    """delta: like ``grad``, to subtract; applied: (B,) bool; reason: (B,) int codes (:data:`SKIP_REASONS`)."""

    delta: torch.Tensor
    applied: torch.Tensor
    reason: torch.Tensor


def guidance_step(cost: torch.Tensor, grad: torch.Tensor, config: GuidanceStepConfig,
                  max_norm: torch.Tensor | None = None) -> StepResult:
    """Turn per-element costs and gradients into a correction.

    Args:
        cost: (B,) guidance cost per batch element.
        grad: (B, ...) gradient of ``cost[b]`` with respect to element b of the queue.
        config: :class:`GuidanceStepConfig`.
        max_norm: (B,) a cap per batch element in queue units, used instead of ``config.max_norm`` (None: the
            config's for every element; e.g. :class:`radp_core.queue.StallConfig`'s larger cap for a stalled one).

    Returns:
        :class:`StepResult`; ``delta`` is zero (and finite) wherever no step is made.
    """
    if cost.ndim != 1 or grad.shape[0] != cost.shape[0]:
        raise ValueError(f"cost must be (B,) and grad (B, ...); got {tuple(cost.shape)} and {tuple(grad.shape)}")
    B = cost.shape[0]
    g = grad.reshape(B, -1)
    # ||g|| after scaling by max |g|: huge finite gradients neither overflow nor lose their direction; any NaN or
    # inf entry makes gnorm NaN, so one finiteness test covers cost, gradient and overflow
    gmax = g.abs().amax(dim=1)
    gs = g / gmax.clamp_min(torch.finfo(g.dtype).tiny).unsqueeze(1)
    gs_norm = gs.norm(dim=1)
    gnorm = gs_norm * gmax
    finite = torch.isfinite(cost) & torch.isfinite(gnorm)
    has_cost = cost > config.min_cost
    applied = finite & has_cost & (gnorm > config.min_grad_norm)
    size = (config.eta * cost / gnorm) if config.rule == "polyak" else (config.eta / gnorm)
    if max_norm is None:
        size = size.clamp(max=config.max_norm)
    else:
        if max_norm.shape != (B,) or not bool((max_norm > 0).all()):
            raise ValueError(f"max_norm must be None or (B,)={(B,)} caps > 0 in queue units, got "
                             f"{tuple(max_norm.shape)}")
        size = torch.minimum(size, max_norm.to(size))
    delta = torch.where(applied.unsqueeze(1), gs * (size / gs_norm).unsqueeze(1), torch.zeros_like(g))
    delta = delta.reshape(grad.shape)
    reason = torch.where(~finite, 2, torch.where(~has_cost, 1, torch.where(applied, 0, 3)))
    return StepResult(delta, applied, reason)
