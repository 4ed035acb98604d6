"""The RA-DP action-queue sampler (paper Section III-C, Algorithm 1).

The queue holds H noisy actions at monotonically increasing levels ``k = [tau, 2 tau, ..., H tau = K]``.

- ``reset(obs)``: a DDIM run from pure noise with uniform levels K, K - tau, ..., tau; slot h keeps action h of
  the intermediate at level (h + 1) tau (slot H - 1 keeps the pure noise itself), so the queue is filled after
  H - 1 network calls.
- ``step(obs)``: ONE network call on the queue conditioned on the latest observations, ONE DDIM step from
  ``k`` to ``k - tau`` (line 2-3), the guidance correction when a guide is set (line 4-5), then the now-clean
  first action is popped and returned in environment units, and fresh noise is appended at level K (line 7).

With no guide, ``step`` runs under ``torch.inference_mode`` (no autograd at all). The levels of the queue
never change, so the DDIM coefficients are computed once per ``reset``.
"""

from __future__ import annotations

import torch

from radp_core.guidance import GradientMode, Guide, _takes_levels
from radp_core.history import ObservationLimits
from radp_core.policy import Policy
from radp_core.sampling import SamplerBase
from radp_guide.step import GuidanceStepConfig

__all__ = ["QueueSampler"]


class QueueSampler(SamplerBase):
    """RA-DP: one denoising step and one executed action per control tick, batched over B environments.

    Args:
        policy: a policy trained with ``noise_levels="mixed"`` (a DP-trained policy runs but was never trained
            on staircase levels).
        guide: optional cost callable on (B, H, D) environment-unit trajectories.
        step: guidance step configuration; seed: noise generator seed.
        candidates: n >= 1 queues per environment, denoised in the batch dimension from independent noise; with a
            guide, each tick executes the first action of the queue whose plan the guide charges least (cost-based
            selection: the queues explore different ways around an obstacle). The guide is evaluated per
            candidate (wrapped in :class:`radp_guide.algebra.Tiled` when it is a Term). n = 1 is the paper's sampler.

    Attributes:
        queue: (B, H, D) noisy normalised actions after the latest ``reset``/``step``.
        levels: (B, H) the queue's levels ``tau * (1..H)``.
    """

    def __init__(self, policy: Policy, guide: Guide | None = None, step: GuidanceStepConfig | None = None,
                 seed: int = 0, gradient: GradientMode = "network", obs_limits: ObservationLimits | None = None,
                 max_action_change: float | None = None, candidates: int = 1):
        if isinstance(candidates, bool) or not isinstance(candidates, int) or candidates < 1:
            raise ValueError(f"candidates must be an int >= 1 (queues per environment), got {candidates!r}")
        if candidates > 1 and guide is not None:
            guide = _tile(guide, candidates)
        super().__init__(policy, guide=guide, step=step, seed=seed, gradient=gradient, obs_limits=obs_limits,
                         max_action_change=max_action_change)
        self.candidates = candidates
        self.chosen: torch.Tensor | None = None  # (B,) the candidate executed at the latest tick
        self.queue: torch.Tensor | None = None
        self.levels: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return self.history.batch_size // self.candidates

    @torch.no_grad()
    def reset(self, obs: torch.Tensor) -> None:
        """Start an episode: obs (B, Do) environment units; fills the queue (H - 1 network calls)."""
        obs = torch.as_tensor(obs, dtype=torch.float32)
        if self.candidates > 1:
            obs = obs.repeat_interleave(self.candidates, dim=0)
        obs = self._start(obs)
        B, H, D, tau = obs.shape[0], self.H, self.D, self.tau
        noise = self.policy.noise
        x = self._noise(B, H, D)
        queue = torch.empty(B, H, D)
        queue[:, H - 1] = x[:, H - 1]
        for m in range(H, 1, -1):  # level m*tau -> (m-1)*tau
            k = torch.full((B, H), m * tau, dtype=torch.long)
            x0 = self.denoiser.predict(x, k, self.history.value)
            x = noise.ddim_step(x, x0, k, k - tau)
            queue[:, m - 2] = x[:, m - 2]
        self.queue = queue
        self.levels = (tau * torch.arange(1, H + 1, dtype=torch.long)).expand(B, H).contiguous()
        self._c0, self._c1 = noise.ddim_coefficients(self.levels, self.levels - tau, queue)

    def step(self, obs: torch.Tensor) -> torch.Tensor:
        """One control tick: obs (B, Do) environment units -> action (B, D) environment units."""
        if self.queue is None:
            raise RuntimeError("call reset(obs) before step(obs)")
        n = self.candidates
        obs = torch.as_tensor(obs, dtype=torch.float32)
        self.history.push(obs.repeat_interleave(n, dim=0) if n > 1 else obs)
        if n > 1:
            self.stats.last_cost = None  # so a guide that raised this tick cannot select by a stale cost
        new = self._denoise(self.queue, self.levels, self._c0, self._c1)
        if n == 1:
            action = self.output.emit(new[:, 0])
        else:
            B = new.shape[0] // n
            cost = self.stats.last_cost
            pick = (cost.view(B, n).argmin(dim=1) if cost is not None and cost.shape == (B * n,)
                    else torch.zeros(B, dtype=torch.long))
            self.chosen = pick
            action = self.output.emit(new.view(B, n, *new.shape[1:])[torch.arange(B), pick, 0])
        self.queue = torch.cat([new[:, 1:], self._noise(new.shape[0], 1, self.D)], dim=1)
        return action


def _tile(guide, n: int):
    """The guide on B * n candidate trajectories (candidate j of environment b at row b * n + j)."""
    from radp_guide.algebra import Term, Tiled

    if isinstance(guide, Term):
        return Tiled(guide, n)

    takes_levels = _takes_levels(guide)

    def tiled(traj, levels=None):
        B = traj.shape[0] // n
        x = traj.view(B, n, *traj.shape[1:])
        lv = None if levels is None else levels.view(B, n, *levels.shape[1:])
        costs = [guide(x[:, j], levels=lv[:, j]) if takes_levels and lv is not None else guide(x[:, j])
                 for j in range(n)]
        return torch.stack(costs, dim=1).reshape(B * n)

    return tiled
