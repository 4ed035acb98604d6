"""The observation history a sampler conditions on: the last N observations, validated and normalised.

Observations are also checked against the range the policy was trained on (:class:`ObservationLimits`): the
normaliser maps the training data to [-1, 1], so a normalised magnitude far beyond 1 means input the network has
never seen. Beyond ``error`` (default 10, i.e. 4.5 training ranges past the edge) ``ValueError``: almost surely
wrong units (millimetres for metres give ~10^3) or garbage (1e30 would otherwise silently give the centre of the
action box). Beyond ``warn`` (default 1.5) a ``RuntimeWarning`` (once per sampler) and the counter
``stats.obs_out_of_range`` (entries): a robot pushed off the demonstrated region by guidance does get there.

The error is judged on a half-range of at least ``floor`` (default 0.25) times the feature's magnitude and at
least ``min_half_range`` (default 0.2 environment units): a feature that barely moved in the demonstrations (a
gripper that stayed open, range [0.9966, 1]; a ball's quaternion that stayed near identity, x in [-0.04, 0.03])
would otherwise turn a legitimate change (the gripper 2 % closed, the ball rolling to x = -0.35; a quaternion
component may go anywhere in [-1, 1]) into "10 training ranges off" and stop the episode. With the floors an
error needs a value at least 2 units and 2.5 magnitudes from the range's centre; millimetres for metres (10^3)
still are.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch

from radp_core.policy import Policy
from radp_core.stats import SamplerStats

__all__ = ["ObservationHistory", "ObservationLimits"]


@dataclass(frozen=True)
class ObservationLimits:
    """Bounds on ``|normalised observation|`` (1 = the edge of the training range; dimensionless).

    Attributes:
        warn: beyond this a warning and ``stats.obs_out_of_range`` count; error: beyond this ``ValueError``
        (``inf`` disables either); floor: for the error, each feature's half-range is taken as at least this
        fraction of its largest training magnitude ``max(|low|, |high|)`` (dimensionless, >= 0) and at least
        ``min_half_range`` (environment units, >= 0); both 0: the raw training range.
    """

    warn: float = 1.5
    error: float = 10.0
    floor: float = 0.25
    min_half_range: float = 0.2

    def __post_init__(self) -> None:
        if not (self.warn > 0 and self.error >= self.warn) or math.isnan(self.warn + self.error):
            raise ValueError(f"ObservationLimits needs 0 < warn <= error, got warn={self.warn}, error={self.error}")
        if not (math.isfinite(self.floor) and self.floor >= 0):
            raise ValueError(f"ObservationLimits.floor must be a finite fraction >= 0, got {self.floor}")
        if not (math.isfinite(self.min_half_range) and self.min_half_range >= 0):
            raise ValueError(f"ObservationLimits.min_half_range must be a finite number >= 0 (environment units), "
                             f"got {self.min_half_range}")


class ObservationHistory:
    """The last ``N = policy.config.n_obs_steps`` observations of B environments, normalised.

    ``start(obs)`` fills all N slots with the first observation; ``push(obs)`` drops the oldest. Observations are
    validated by :meth:`Policy.check_obs` ((B, Do) finite, environment units) and against ``limits``.

    Attributes:
        value: (B, N, Do) normalised observations, oldest first (None before ``start``).
        limits: :class:`ObservationLimits`.
    """

    def __init__(self, policy: Policy, stats: SamplerStats | None = None, limits: ObservationLimits | None = None):
        self.policy = policy
        self.N = policy.config.n_obs_steps
        self.normalizer = policy.obs_normalizer.frozen()  # fixed while sampling: computed once (hot path)
        self.stats = stats if stats is not None else SamplerStats()
        self.limits = limits or ObservationLimits()
        self.value: torch.Tensor | None = None
        self._warned = False
        lo, hi = policy.obs_normalizer.low.float(), policy.obs_normalizer.high.float()
        self._center = (lo + hi) / 2  # (Do,) environment units
        half = torch.maximum((hi - lo) / 2, self.limits.floor * torch.maximum(lo.abs(), hi.abs()))
        self._half = half.clamp_min(self.limits.min_half_range)

    @property
    def batch_size(self) -> int:
        return 0 if self.value is None else self.value.shape[0]

    def _off(self, obs: torch.Tensor) -> torch.Tensor:
        """(B, Do) half-ranges of the floored training range from its centre (module docstring), >= 0."""
        off = ((obs - self._center) / self._half.clamp_min(1e-12)).abs()
        return torch.where(self._half > 0, off, torch.zeros_like(off))  # constant at 0: sent to 0, never off

    def bad(self, obs) -> torch.Tensor:
        """Which environments' observations a step would reject: obs (B, Do) environment units -> (B,) bool.

        True where a row holds NaN or inf or a feature beyond ``limits.error`` (the rule :meth:`push` raises on),
        so a batch evaluation can end only those episodes and go on with the others. A wrong shape still raises
        ``ValueError`` (it is no single environment's fault)."""
        obs = torch.as_tensor(obs, dtype=torch.float32)
        Do = self.policy.config.obs_dim
        if obs.ndim != 2 or obs.shape[1] != Do:
            raise ValueError(f"obs must have shape (B, obs_dim={Do}) in environment units, got {tuple(obs.shape)}")
        finite = torch.isfinite(obs).all(dim=1)
        far = (self._off(torch.where(torch.isfinite(obs), obs, self._center)) > self.limits.error).any(dim=1)
        return ~finite | far

    def _normalize(self, obs: torch.Tensor, name: str) -> torch.Tensor:
        obs = self.policy.check_obs(obs, name)
        y = self.normalizer.normalize(obs)
        mag = y.abs()
        worst = float(mag.max()) if mag.numel() else 0.0
        if worst > self.limits.error:  # on the floored range (module docstring)
            off = self._off(obs)
            if float(off.max()) > self.limits.error:
                env, feat = divmod(int(off.argmax()), y.shape[1])
                lo, hi = self.policy.obs_normalizer.low[feat].item(), self.policy.obs_normalizer.high[feat].item()
                raise ValueError(
                    f"{name}[{env}, {feat}] = {obs[env, feat].item():.6g} is far outside the policy's training "
                    f"range [{lo:.4g}, {hi:.4g}] for that feature ({off[env, feat].item():.3g} half-ranges from its "
                    f"centre, limit {self.limits.error:g}): observations must be in the environment units the "
                    "policy was trained in (metres, not millimetres)"
                )
        if worst > self.limits.warn:
            n = int((mag > self.limits.warn).sum())
            self.stats.obs_out_of_range += n
            if not self._warned:
                self._warned = True
                warnings.warn(f"{name}: {n} entries beyond {self.limits.warn:g}x the policy's training range "
                              f"(max {worst:.3g}); counted in stats.obs_out_of_range", RuntimeWarning, stacklevel=4)
        return y

    def start(self, obs: torch.Tensor) -> torch.Tensor:
        """obs (B, Do) environment units: a new episode in every environment; returns obs as float32."""
        obs = torch.as_tensor(obs, dtype=torch.float32)
        self.value = self._normalize(obs, "obs").unsqueeze(1).expand(-1, self.N, -1).contiguous()
        return obs

    def set(self, window: torch.Tensor) -> None:
        """Replace the whole history with ``window`` (B, N, Do) environment units, oldest first (same B)."""
        w = torch.as_tensor(window, dtype=torch.float32)
        if w.ndim != 3 or w.shape[1] != self.N:
            raise ValueError(f"window must be (B, N={self.N}, Do) observations, oldest first, got {tuple(w.shape)}")
        if self.value is not None and w.shape[0] != self.value.shape[0]:
            raise ValueError(f"window has batch size {w.shape[0]} but reset() was called with {self.value.shape[0]}")
        B, N, Do = w.shape
        self.value = self._normalize(w.reshape(B * N, Do), "obs").reshape(B, N, -1)

    def push(self, obs: torch.Tensor) -> None:
        """Append obs (B, Do) environment units (same B as ``start``)."""
        if self.value is None:
            raise RuntimeError("call reset(obs) before step(obs)")
        y = self._normalize(obs, "obs")
        if y.shape[0] != self.value.shape[0]:
            raise ValueError(f"obs has batch size {y.shape[0]} but reset() was called with {self.value.shape[0]}")
        self.value = torch.cat([self.value[:, 1:], y.unsqueeze(1)], dim=1)
