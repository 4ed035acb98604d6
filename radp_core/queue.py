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

**Stride** (``stride=s``, for a controller whose every call takes s control periods, see
:mod:`radp_core.realtime`): the queue's levels rise in blocks of s, ``k_h = (h // s + 1) s tau``; one call
(:meth:`QueueSampler.step_chunk`) makes one DDIM step of ``s tau``, so the first block of s actions becomes clean
and is executed, and s fresh noise actions are appended at level K. s = 1 is the paper's sampler; s = H is one
DDIM step from pure noise per chunk. The mixed noise schedule trains on independent per-action levels, which
covers the blocked ones.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import torch

from radp_core.guidance import GradientMode, Guide, _takes_levels
from radp_core.history import ObservationLimits
from radp_core.policy import Policy
from radp_core.sampling import SamplerBase
from radp_guide._checks import check_fields, integer, positive
from radp_guide.step import GuidanceStepConfig

__all__ = ["QueueSampler", "StallConfig", "check_candidates"]


@dataclass(frozen=True)
class StallConfig:
    """A larger guidance step for an environment whose commands have stopped while its guide still charges.

    RA-DP's network, trained without obstacles, re-plans the straight line to the goal at every tick; in front of
    a still obstacle the capped guidance step pushes the plan out by a fraction of the penetration and the next
    call's denoising pulls it back, so the commands stall beside the obstacle (docs/notebook.md, "A stall gets a
    larger step"). A stall is: the commands the sampler emitted moved less than ``min_motion`` over the last
    ``window`` ticks while the guide's cost of the latest call exceeded ``min_cost``. That environment's guidance
    step is then capped at ``max_norm`` instead of the step config's ``max_norm`` for ``hold`` ticks (renewed
    while the stall lasts); the others are unchanged, so an episode that never stalls is the same.

    The cap matters only where the step reaches it: with ``gradient="network"`` (the paper's) the Polyak step of
    a stalled plan does; with ``"x0"`` it stays below the cap, so this changes nothing there (measured).

    Attributes:
        window: ticks over which the commands' motion is measured (>= 2).
        min_motion: action units (m for tcp targets): the distance between the emitted command ``window`` ticks
            ago and the latest one below which the commands count as stalled. Meant for position-target actions;
            position deltas (MetaWorld's own action space) do not measure motion this way.
        min_cost: guide cost units: a stall counts only while the latest call's cost is above this.
        max_norm: the guidance step's cap for a stalled environment, queue (normalised) units per executed action
            (scaled with the stride as the step config's is, :mod:`radp_core.realtime`).
        hold: ticks the larger cap is kept after a stall was last seen (>= 1).
    """

    window: int = 40
    min_motion: float = 0.02
    min_cost: float = 1.0
    max_norm: float = 2.0
    hold: int = 40

    def __post_init__(self) -> None:
        check_fields(self)
        integer(self.window, "StallConfig.window (control ticks)", low=2)
        integer(self.hold, "StallConfig.hold (control ticks)")
        positive(self.min_motion, "StallConfig.min_motion", "action units, m for tcp targets")
        positive(self.min_cost, "StallConfig.min_cost", "guide cost units")
        positive(self.max_norm, "StallConfig.max_norm", "queue units per executed action")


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
        switch_margin: m in [0, 1), candidates > 1 only: commitment. The executed candidate is kept until another
            one's cost is below (1 - m) times its own (0: the cheapest plan at every tick).
        resample: r >= 1 or None, candidates > 1 only: a candidate whose cost exceeds r times the executed one's
            (and 1e-6) is replaced by a copy of the executed plan noised afresh to the queue's levels
            (``NoiseSchedule.add_noise`` of the clean estimate this tick implies; the slots at level K new
            noise): the losing queues restart from the winner, near it but not on it (None: queues stay
            independent).
        stride: s, actions made clean and executed per call, dividing H (1: the paper's sampler; see the module
            docstring).
        cache_levels: compute what the network derives from the queue's levels alone (the step embeddings and
            every block's step FiLM term, :meth:`ConditionalUnet1D.level_features`) once per ``reset`` instead of on
            every tick (the same numbers; False: the reference path that recomputes them).
        jit: run network calls that need no autograd (no guide, or ``gradient="x0"``) through a frozen,
            inference-optimised TorchScript copy of the network (:func:`radp_core.fast.frozen_network`; the same
            numbers to 1e-5; built at the first ``reset``, a few seconds). Needs ``cache_levels``.
        compile: run the tick's network calls through a compiled copy of the network whose convolutions are
            GEMMs (:func:`radp_core.fast.gemm_network`, :func:`radp_core.fast.compile_tick`; used instead of
            ``jit``), and the guided tick's correction as one compiled function (:meth:`Guidance.fusable`:
            with ``gradient="network"`` the network, the guide's cost, its gradient by ``torch.func.grad`` and the
            guidance step; with ``"x0"`` the guide's cost, its gradient w.r.t. the predicted clean actions and the
            step, after the compiled network); the same numbers to 1e-5. The copy is a snapshot of the
            weights at the first ``reset``. The first ticks per batch size compile (tens of seconds); a guide
            the compiler cannot take falls back to the compiled network with eager autograd (one warning).
            Needs ``cache_levels``, a C++ compiler and torch's inductor. ``"auto"``: compiled where it pays, a
            batch of one queue (a robot's tick: 2.0-2.4x faster than eager with the scene guides) when
            :func:`radp_core.fast.compile_available`; eager otherwise (at batch 8 and 50 the compiled tick
            measured no faster, and compiling costs 25-75 s: docs/performance.md).
        substeps: with a stride s > 1, a call makes s guided DDIM steps of one level ``tau`` each (s network calls)
            instead of one step of ``s tau``: the queue's levels and what a call returns are the same, and every
            action is still refined by H guided steps, not H / s (for a fixed delay of s periods, where a call's
            compute is not what sets the delay). Executes the clean slots only (``step_chunk(offset=0)``).

    Attributes:
        queue: (B, H, D) noisy normalised actions after the latest ``reset``/``step``.
        levels: (B, H) the queue's levels ``tau * (1..H)`` (stride 1), ``(h // s + 1) s tau`` (stride s).
        stalled: (B,) bool, the environments whose next call takes :class:`StallConfig`'s cap (None: no stall
            config or before the first call); ``stats.stalled`` counts their calls.
    """

    def __init__(self, policy: Policy, guide: Guide | None = None, step: GuidanceStepConfig | None = None,
                 seed: int = 0, gradient: GradientMode = "network", obs_limits: ObservationLimits | None = None,
                 max_action_change: float | None = None, max_action_accel: float | None = None,
                 candidates: int = 1, stride: int = 1,
                 cache_levels: bool = True, jit: bool = False, switch_margin: float = 0.0,
                 resample: float | None = None, action_filter=None, compile: bool = False, substeps: bool = False,
                 stall: StallConfig | None = None):
        if not getattr(policy, "supports_queue", True):
            raise ValueError(f"{type(policy).__name__} takes one noise level per sequence; RA-DP's queue holds one "
                             "level per action and needs a network trained for that: use the dp or guided-dp sampler")
        check_candidates(candidates, switch_margin, resample)
        _check_stride(stride, policy.config.horizon)
        if candidates > 1 and guide is not None:
            guide = _tile(guide, candidates)
        super().__init__(policy, guide=guide, step=step, seed=seed, gradient=gradient, obs_limits=obs_limits,
                         max_action_change=max_action_change, max_action_accel=max_action_accel,
                         action_filter=action_filter)
        self.candidates = candidates
        self.switch_margin = float(switch_margin)
        self.resample = None if resample is None else float(resample)
        self.resampled = 0  # candidate queues replaced by a copy of the executed one since construction
        self.stride = stride
        self.cache_levels = bool(cache_levels)
        if jit and not cache_levels:
            raise ValueError("jit=True needs cache_levels=True (the frozen network takes the level features)")
        self.jit = bool(jit) and (guide is None or gradient == "x0")
        if compile not in (True, False, "auto"):
            raise ValueError(f"compile must be True, False or 'auto' (compiled at batch 1), got {compile!r}")
        if compile and not cache_levels:
            raise ValueError("compile needs cache_levels=True (the compiled network takes the level features)")
        self.compile = compile
        self._compiled: tuple | None = None  # (network, correction) compiled at the first reset that compiles
        self.substeps = bool(substeps)
        self._substeps: list = []
        self._features: tuple[torch.Tensor, ...] | None = None
        self.chosen: torch.Tensor | None = None  # (B,) the candidate executed at the latest tick
        if stall is not None and not isinstance(stall, StallConfig):
            raise ValueError(f"stall must be a StallConfig or None, got {stall!r}")
        self.stall = stall
        self._max_norm0 = self.guidance.step_config.max_norm if self.guidance is not None else math.inf
        self.stalled: torch.Tensor | None = None
        self._trail: deque[torch.Tensor] = deque(maxlen=stall.window + 1 if stall else 1)  # emitted (B, D) commands
        self._hold: torch.Tensor | None = None  # (B,) ticks left of the larger cap
        self.queue: torch.Tensor | None = None
        self.levels: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return self.history.batch_size // self.candidates

    @torch.no_grad()
    def reset(self, obs: torch.Tensor, stride: int | None = None) -> None:
        """Start an episode: obs (B, Do) environment units; fills the queue (H / stride - 1 network calls).

        ``stride``: change the actions per call from now on (None: keep it)."""
        if stride is not None:
            self.stride = _check_stride(stride, self.H)
        obs = torch.as_tensor(obs, dtype=torch.float32)
        if self.candidates > 1:
            obs = obs.repeat_interleave(self.candidates, dim=0)
        obs = self._start(obs)
        self.chosen = None
        self.stalled, self._hold = None, None
        self._trail.clear()
        B, H, D, s = obs.shape[0], self.H, self.D, self.stride
        gap = s * self.tau  # the level step of one call
        noise = self.policy.noise
        x = self._noise(B, H, D)
        queue = torch.empty(B, H, D)
        queue[:, H - s :] = x[:, H - s :]
        for j in range(H // s, 1, -1):  # blocks at level j*gap -> (j-1)*gap; block j-2 keeps its intermediate
            k = torch.full((B, H), j * gap, dtype=torch.long)
            x0 = self.denoiser.predict(x, k, self.history.value)
            x = noise.ddim_step(x, x0, k, k - gap)
            queue[:, (j - 2) * s : (j - 1) * s] = x[:, (j - 2) * s : (j - 1) * s]
        self.queue = queue
        self.levels = (gap * (torch.arange(H, dtype=torch.long) // s + 1)).expand(B, H).contiguous()
        self._c0, self._c1 = noise.ddim_coefficients(self.levels, self.levels - gap, queue)
        # no_grad (not inference mode): the guided tick records autograd through the network on top of them
        level_features = getattr(self.policy.model, "level_features", None)  # None: a stand-in network (tests)
        self._features = level_features(self.levels) if self.cache_levels and level_features else None
        self._substeps = []  # with substeps and a stride s > 1: (levels, c0, c1, features) of each of the s steps
        if self.substeps and s > 1:
            for i in range(s):
                lv = (self.levels - i * self.tau).contiguous()
                c0, c1 = noise.ddim_coefficients(lv, lv - self.tau, queue)
                self._substeps.append((lv, c0, c1, level_features(lv) if self._features is not None else None))
        if self.jit and self.denoiser.frozen is None and self._features is not None:
            from radp_core.fast import frozen_network

            self.denoiser.frozen = frozen_network(self.policy.model, queue, self.levels, self.history.value)
        if self._features is not None and self._compiles(B) and not self.denoiser.compile_failed:
            if self._compiled is None:
                from radp_core.fast import WithFeatures, compile_tick, gemm_network

                net = gemm_network(self.policy.model)
                # the network alone: unguided and x0-gradient ticks (inference), iters > 1 and the fallback
                # (autograd); the correction: network + guide ("network"), or the guide ("x0")
                fused = None if self.guidance is None else compile_tick(self.guidance.fusable(self.policy, net), B)
                self._compiled = (compile_tick(WithFeatures(net), B), fused)
            self.denoiser.compiled = self._compiled[0]
            if self.guidance is not None:
                self.guidance.fused = self._compiled[1]
        elif self.compile == "auto":  # a batch where compiling does not pay: the eager tick
            self.denoiser.compiled = None
            if self.guidance is not None:
                self.guidance.fused = None

    def _compiles(self, batch: int) -> bool:
        """Whether this reset's ticks run compiled: ``compile=True``, or ``"auto"`` at one queue where it works."""
        if self.compile != "auto":
            return bool(self.compile)
        from radp_core.fast import compile_available

        return batch == 1 and compile_available()

    def step(self, obs: torch.Tensor) -> torch.Tensor:
        """One control tick: obs (B, Do) environment units -> action (B, D) environment units (stride 1)."""
        if self.stride != 1:
            raise RuntimeError(f"a stride-{self.stride} queue executes {self.stride} actions per call: use "
                               "step_chunk(obs)")
        return self.step_chunk(obs)[:, 0]

    def step_chunk(self, obs: torch.Tensor | None, offset: int = 0) -> torch.Tensor:
        """One call: obs (B, Do) environment units -> actions (B, L, D), environment units.

        The queue advances by ``stride``: its first ``stride`` actions become clean. Returned are the actions of
        slots ``offset .. offset + stride - 1`` (L = stride, fewer where that passes H): the clean ones, and beyond
        them the clean estimate this call implies for the slot (:meth:`NoiseSchedule.implied_x0`, the guidance
        included). ``offset=0`` is the paper's sampler; ``offset=d`` serves a call that returns d ticks after the
        observation it was made on (:mod:`radp_core.realtime`: slot i is the action for i ticks after it).
        ``obs=None``: condition on :attr:`history` as it is (set by the caller)."""
        if self.queue is None:
            raise RuntimeError("call reset(obs) before step(obs)")
        n, s = self.candidates, self.stride
        if isinstance(offset, bool) or not isinstance(offset, int) or not 0 <= offset < self.H:
            raise ValueError(f"offset must be an int in [0, H={self.H}) (queue slots), got {offset!r}")
        if obs is not None:
            obs = torch.as_tensor(obs, dtype=torch.float32)
            self.history.push(obs.repeat_interleave(n, dim=0) if n > 1 else obs)
        if n > 1:
            self.stats.last_cost = None  # so a guide that raised this tick cannot select by a stale cost
        g = self.guidance
        if g is not None and self.stalled is not None and bool(self.stalled.any()):
            # the stall's cap, scaled as the realtime controller scales the step config's (stride, substeps)
            base = g.step_config.max_norm
            scale = base / self._max_norm0 if math.isfinite(base) and math.isfinite(self._max_norm0) else 1.0
            rows = self.stalled.repeat_interleave(n) if n > 1 else self.stalled
            g.max_norm = torch.where(rows, torch.tensor(self.stall.max_norm * scale), torch.tensor(base))
            self.stats.stalled += int(self.stalled.sum())
        try:
            return self._advance(n, s, offset)
        finally:
            if g is not None:
                g.max_norm = None

    def _advance(self, n: int, s: int, offset: int) -> torch.Tensor:
        """step_chunk after the observation: the DDIM step, the queue's shift, the emitted actions (B, L, D)."""
        if self._substeps:  # s guided steps of one level each: every action keeps its H refinements
            if offset or self.resample is not None:
                raise ValueError("substeps execute the clean slots only: offset 0, no resampling")
            new = self.queue
            for lv, c0, c1, feats in self._substeps:
                new = self.denoiser.step(new, lv, self.history.value, c0, c1, self.guidance, feats).x_prev
            out = None
        else:
            out = self.denoiser.step(self.queue, self.levels, self.history.value, self._c0, self._c1, self.guidance,
                                     self._features)
            new = out.x_prev
        implied = None
        if offset or self.resample is not None:  # the clean estimate this step implies for every slot
            implied = self.policy.noise.implied_x0(self.queue, out.x0, new, self.levels,
                                                   self.levels - s * self.tau)
            implied = torch.where((torch.arange(self.H) < s).view(1, -1, 1), new, implied)
        est = implied if offset else new
        hi = min(offset + s, self.H)
        queue = torch.cat([new[:, s:], self._noise(new.shape[0], s, self.D)], dim=1)
        if n == 1:
            head = est[:, offset:hi]
        else:
            B = new.shape[0] // n
            cost = self.stats.last_cost
            valid = cost is not None and cost.shape == (B * n,)
            pick = self._select(cost.view(B, n)) if valid else torch.zeros(B, dtype=torch.long)
            self.chosen = pick
            head = est.view(B, n, *new.shape[1:])[torch.arange(B), pick, offset:hi]
            if valid and self.resample is not None:
                queue = self._resample(queue, implied, cost.view(B, n), pick)
        actions = torch.stack([self.output.emit(head[:, i]) for i in range(hi - offset)], dim=1)
        self.queue = queue
        if self.stall is not None and self.guidance is not None:
            self._watch(actions, n)
        return actions

    def _watch(self, actions: torch.Tensor, n: int) -> None:
        """Update :attr:`stalled` from this call's emitted actions (B, L, D) and the guide's latest cost."""
        c = self.stall
        B, L = actions.shape[:2]
        self._trail.extend(actions.unbind(1))
        hold = torch.zeros(B, dtype=torch.long) if self._hold is None else (self._hold - L).clamp_min(0)
        if len(self._trail) == c.window + 1:
            still = (self._trail[-1] - self._trail[0]).norm(dim=-1) < c.min_motion
            cost = self.stats.last_cost
            if cost is not None and cost.shape == (B * n,):
                charged = cost.view(B, n).min(dim=1).values > c.min_cost
            else:  # no cost this call (the guide raised): no stall is counted
                charged = torch.zeros(B, dtype=torch.bool)
            hold = torch.where(still & charged, torch.full_like(hold, c.hold), hold)
        self._hold = hold
        self.stalled = hold > 0

    def _select(self, cost: torch.Tensor) -> torch.Tensor:
        """(B, n) candidate costs -> (B,) the candidate to execute (cheapest, with the commitment margin)."""
        best = cost.argmin(dim=1)
        if self.chosen is None or self.switch_margin == 0.0 or self.chosen.shape != best.shape:
            return best
        rows = torch.arange(cost.shape[0])
        keep = cost[rows, best] >= (1.0 - self.switch_margin) * cost[rows, self.chosen]
        return torch.where(keep, self.chosen, best)

    def _resample(self, queue: torch.Tensor, implied: torch.Tensor, cost: torch.Tensor,
                  pick: torch.Tensor) -> torch.Tensor:
        """Replace the candidates charged ``resample`` x more than the executed one by a renoised copy of it."""
        B, n = cost.shape
        rows = torch.arange(B)
        worse = cost > self.resample * cost[rows, pick].unsqueeze(1) + 1e-6  # (B, n); never the executed one
        if not bool(worse.any()):
            return queue
        s, H, D = self.stride, self.H, self.D
        win = implied.view(B, n, H, D)[rows, pick]  # (B, H, D) the executed plan's clean estimate
        x0 = torch.cat([win[:, s:], torch.zeros(B, s, D)], dim=1).repeat_interleave(n, dim=0)
        copy = self.policy.noise.add_noise(x0, self.levels, self._noise(B * n, H, D))
        copy[:, H - s :] = self._noise(B * n, s, D)
        mask = worse.reshape(B * n, 1, 1)
        self.resampled += int(worse.sum())
        return torch.where(mask, copy.to(queue), queue)


def check_candidates(candidates, switch_margin=0.0, resample=None) -> None:
    """``ValueError`` unless candidates is an int >= 1, switch_margin in [0, 1) and resample None or >= 1 (and
    the last two only with candidates > 1)."""
    if isinstance(candidates, bool) or not isinstance(candidates, int) or candidates < 1:
        raise ValueError(f"candidates must be an int >= 1 (queues per environment), got {candidates!r}")
    if isinstance(switch_margin, bool) or not (isinstance(switch_margin, int | float) and 0 <= switch_margin < 1):
        raise ValueError(f"switch_margin must be a number in [0, 1) (relative cost), got {switch_margin!r}")
    if resample is not None and (isinstance(resample, bool) or not (
            isinstance(resample, int | float) and math.isfinite(resample) and resample >= 1)):
        raise ValueError(f"resample must be None or a finite cost ratio >= 1, got {resample!r}")
    if candidates == 1 and (switch_margin or resample is not None):
        raise ValueError("switch_margin and resample choose among candidate queues: they need candidates > 1")


def _check_stride(stride, H: int) -> int:
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1 or H % stride:
        raise ValueError(f"stride must be an int >= 1 dividing the horizon H={H} (actions executed per call), "
                         f"got {stride!r}")
    return stride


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
