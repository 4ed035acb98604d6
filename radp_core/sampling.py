"""What the RA-DP queue sampler and the DP baselines share.

Every sampler has the same interface::

    sampler.reset(obs)          # obs: (B, Do) environment units; starts a new episode in every environment
    action = sampler.step(obs)  # obs: (B, Do) latest observation -> action (B, D) environment units

and keeps its observation history (the last N observations) itself. :func:`make_sampler` builds any of the
three methods from one string so benchmarks can swap them with one argument.

A guide is any callable mapping the predicted clean trajectory ``traj`` (B, H, D) in environment units to a
cost (B,) (a ``radp_guide`` expression, or a plain function). If its signature has a ``levels`` parameter it
also receives the (B, H) noise levels of the queue. Its gradient is taken through the network with respect
to the noisy actions and turned into a correction by :func:`radp_guide.step.guidance_step`, the only place
where a cost becomes a step. A guide that raises, returns NaN, or has a zero/tiny/non-finite gradient never
produces a bad action: that tick falls back to the unguided update and ``sampler.stats`` says why.
"""

from __future__ import annotations

import inspect
import warnings
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from radp_core.policy import Policy
from radp_guide.step import SKIP_REASONS, GuidanceStepConfig, guidance_step

__all__ = ["SamplerStats", "BaseSampler", "make_sampler", "SAMPLERS"]

Guide = Callable[..., torch.Tensor]


@dataclass
class SamplerStats:
    """Counters of one sampler since construction (``reset`` does not clear them).

    Attributes:
        ticks: calls of ``step``; network_calls: forward passes of the network.
        guided: guidance corrections applied (per batch element); skipped: per-reason counts of guidance that
            was requested but not applied (``"zero cost"``, ``"guide raised: ..."``, ...).
        repaired_actions: action entries that were non-finite and replaced (should stay 0).
        last_cost: (B,) guidance cost of the latest guided network call, or None.
    """

    ticks: int = 0
    network_calls: int = 0
    guided: int = 0
    skipped: Counter = field(default_factory=Counter)
    repaired_actions: int = 0
    last_cost: torch.Tensor | None = None


class BaseSampler:
    """Observation history, guidance and safe action output shared by all samplers.

    Args:
        policy: a trained :class:`~radp_core.policy.Policy` (put in eval mode; its weights are frozen).
        guide: optional cost callable, see the module docstring.
        step: :class:`~radp_guide.step.GuidanceStepConfig` (eta, rule, cap).
        seed: seed of the sampler's own noise generator (same seed + same observations = same actions).
        gradient: ``"network"`` (the paper: the cost's gradient w.r.t. the noisy queue, back-propagated through
            the network) or ``"x0"`` (the gradient w.r.t. the predicted clean actions, no backward pass through
            the network; the correction on x0 is carried into the DDIM update with its coefficient ``c0``).
    """

    def __init__(
        self,
        policy: Policy,
        guide: Guide | None = None,
        step: GuidanceStepConfig | None = None,
        seed: int = 0,
        gradient: str = "network",
    ):
        if gradient not in ("network", "x0"):
            raise ValueError(f"gradient must be 'network' (through the network, the paper) or 'x0', got {gradient!r}")
        self.gradient = gradient
        self.policy = policy.eval()
        self.policy.requires_grad_(False)
        self.guide = guide
        self.step_config = step or GuidanceStepConfig()
        self._guide_takes_levels = guide is not None and _takes_levels(guide)
        self.generator = torch.Generator().manual_seed(seed)
        self.stats = SamplerStats()
        cfg = policy.config
        self.H, self.D, self.N = cfg.horizon, cfg.action_dim, cfg.n_obs_steps
        self.K, self.tau = policy.K, policy.tau
        lo, hi = policy.action_bounds()
        self._lo, self._hi = lo, hi
        # the normalisers are fixed while sampling: precompute their affine maps once (hot path)
        self._obs_scale, self._obs_offset = policy.obs_normalizer.affine()
        self._act_scale, self._act_offset = policy.action_normalizer.affine()
        self._hist: torch.Tensor | None = None  # (B, N, Do) normalised observations
        self._last_action: torch.Tensor | None = None

    # ------------------------------------------------------------------ observations
    def _start(self, obs: torch.Tensor) -> torch.Tensor:
        obs = self.policy.check_obs(obs)
        o = (obs - self._obs_offset) / self._obs_scale
        self._hist = o.unsqueeze(1).expand(-1, self.N, -1).contiguous()
        self._last_action = None
        return obs

    def _push(self, obs: torch.Tensor) -> None:
        if self._hist is None:
            raise RuntimeError("call reset(obs) before step(obs)")
        obs = self.policy.check_obs(obs)
        if obs.shape[0] != self._hist.shape[0]:
            raise ValueError(f"obs has batch size {obs.shape[0]} but reset() was called with {self._hist.shape[0]}")
        o = (obs - self._obs_offset) / self._obs_scale
        self._hist = torch.cat([self._hist[:, 1:], o.unsqueeze(1)], dim=1)

    @property
    def batch_size(self) -> int:
        return 0 if self._hist is None else self._hist.shape[0]

    def _noise(self, *shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=self.generator)

    # ------------------------------------------------------------------ network calls
    def _x0(self, x: torch.Tensor, levels: torch.Tensor) -> torch.Tensor:
        self.stats.network_calls += 1
        with torch.inference_mode():
            return self.policy.predict_x0(x, levels, self._hist)

    def _x0_guided(self, x: torch.Tensor, levels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """One network call with the guidance gradient.

        Returns:
            x0: (B, H, D) predicted clean normalised actions (detached);
            delta: (B, H, D) correction to subtract from the DDIM update, or None if nothing was applied.
        """
        self.stats.network_calls += 1
        if self.gradient == "network":
            xg = x.detach().requires_grad_(True)
            with torch.enable_grad():
                x0 = self.policy.predict_x0(xg, levels, self._hist)
        else:
            with torch.inference_mode():
                x0 = self.policy.predict_x0(x, levels, self._hist)
            x0 = x0.clone().requires_grad_(True)  # leave inference mode: the cost's graph starts at x0
            xg = x0
        with torch.enable_grad():
            try:
                traj = x0 * self._act_scale + self._act_offset
                cost = self.guide(traj, levels=levels) if self._guide_takes_levels else self.guide(traj)
                cost = torch.as_tensor(cost)
                if cost.shape != (x.shape[0],):
                    raise ValueError(f"guide must return a cost of shape (B,)={(x.shape[0],)}, got {tuple(cost.shape)}")
                (grad,) = torch.autograd.grad(cost.sum(), xg, allow_unused=True)
                if grad is None:
                    grad = torch.zeros_like(xg)
            except Exception as e:  # noqa: BLE001 - the control loop must never crash on a bad guide
                reason = f"guide raised {type(e).__name__}: {e}"
                if not self.stats.skipped[reason]:
                    warnings.warn(f"guidance skipped this tick: {reason}", RuntimeWarning, stacklevel=3)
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
        return x0.detach(), (res.delta if n_applied else None)

    def _denoise(self, x: torch.Tensor, levels: torch.Tensor, c0: torch.Tensor, c1: torch.Tensor) -> torch.Tensor:
        """One (guided) DDIM step of the whole sequence: (B, H, D) -> (B, H, D)."""
        if self.guide is None:
            return c0 * self._x0(x, levels) + c1 * x
        x0, delta = self._x0_guided(x, levels)
        out = c0 * x0 + c1 * x
        if delta is None:
            return out
        return out - delta if self.gradient == "network" else out - c0 * delta

    # ------------------------------------------------------------------ output
    def _emit(self, a_norm: torch.Tensor) -> torch.Tensor:
        """(B, D) normalised -> (B, D) environment units, finite and inside the action bounds."""
        a = torch.addcmul(self._act_offset, a_norm, self._act_scale)
        if not bool(torch.isfinite(a).all()):  # never expected; repaired, counted, never emitted
            bad = ~torch.isfinite(a)
            self.stats.repaired_actions += int(bad.sum())
            fallback = self._last_action if self._last_action is not None else (self._lo + self._hi) / 2
            a = torch.where(bad, fallback.expand_as(a), a)
        a = torch.clamp(a, self._lo, self._hi)
        self._last_action = a
        self.stats.ticks += 1
        return a

    def reset(self, obs: torch.Tensor) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def step(self, obs: torch.Tensor) -> torch.Tensor:  # pragma: no cover - interface
        raise NotImplementedError


def _takes_levels(fn: Callable) -> bool:
    try:
        return "levels" in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


SAMPLERS = ("radp", "dp", "guided-dp")


def make_sampler(
    name: str,
    policy: Policy,
    guide: Guide | None = None,
    step: GuidanceStepConfig | None = None,
    action_horizon: int = 8,
    seed: int = 0,
    gradient: str = "network",
) -> BaseSampler:
    """Build a sampler by name: ``"radp"`` (queue, guided when ``guide`` is given), ``"dp"`` (unguided
    baseline, ``guide`` ignored) or ``"guided-dp"`` (DP with guidance at every DDIM step)."""
    from radp_core.baselines import DiffusionPolicySampler
    from radp_core.queue import QueueSampler

    if name == "radp":
        return QueueSampler(policy, guide=guide, step=step, seed=seed, gradient=gradient)
    if name == "dp":
        return DiffusionPolicySampler(policy, guide=None, action_horizon=action_horizon, seed=seed)
    if name == "guided-dp":
        if guide is None:
            raise ValueError("sampler 'guided-dp' needs a guide")
        return DiffusionPolicySampler(policy, guide=guide, step=step, action_horizon=action_horizon, seed=seed,
                                      gradient=gradient)
    raise ValueError(f"unknown sampler {name!r}; choose one of {SAMPLERS}")
