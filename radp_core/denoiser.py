"""The denoiser: the network, its prediction-type conversion and the schedule's DDIM step, as one component.

``Denoiser.step`` is the only place a sampler moves a noisy sequence down the schedule::

    out = denoiser.step(x, levels, hist, c0, c1, guidance)   # DenoiseOutput(x0, x_prev)

with ``x_prev = c0 * x0 + c1 * x`` (:meth:`NoiseSchedule.ddim_apply`) and, when a :class:`~radp_core.guidance.
Guidance` is given, its correction subtracted.
"""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING, NamedTuple

import torch

from radp_core.policy import Policy
from radp_core.stats import SamplerStats

if TYPE_CHECKING:
    from radp_core.guidance import Guidance

__all__ = ["Denoiser", "DenoiseOutput"]


class DenoiseOutput(NamedTuple):
    """x0: (B, H, D) predicted clean normalised actions (detached); x_prev: (B, H, D) after the (guided) step."""

    x0: torch.Tensor
    x_prev: torch.Tensor


class Denoiser:
    """Network + prediction-type conversion (:meth:`Policy.predict_x0`) + DDIM; counts network calls in ``stats``."""

    def __init__(self, policy: Policy, stats: SamplerStats):
        self.policy, self.stats = policy, stats
        self.noise = policy.noise
        self.frozen = None  # a frozen TorchScript network for calls without autograd (radp_core.fast)
        self.compiled = None  # a compiled network (radp_core.fast.compile_tick of its GEMM copy); before frozen
        self.compile_failed = False  # the compiled network raised once: eager from then on

    def predict(self, x: torch.Tensor, levels: torch.Tensor, hist: torch.Tensor,
                features: tuple[torch.Tensor, ...] | None = None) -> torch.Tensor:
        """x (B, H, D) noisy normalised, levels (B, H), hist (B, N, Do) -> x0 (B, H, D), no autograd.

        ``features``: the network's ``level_features(levels)``, computed earlier (None: computed now)."""
        self.stats.network_calls += 1
        if self.compiled is not None:
            with torch.inference_mode():
                out = self._compiled_call(x, levels, hist, features)
            if out is not None:
                return out
        with torch.inference_mode():
            return self.policy.predict_x0(x, levels, hist, features, self.frozen)

    def predict_with_graph(self, x: torch.Tensor, levels: torch.Tensor, hist: torch.Tensor,
                           features: tuple[torch.Tensor, ...] | None = None) -> torch.Tensor:
        """Like :meth:`predict` but recording autograd from ``x`` (which must require grad)."""
        self.stats.network_calls += 1
        with torch.enable_grad():
            if self.compiled is not None:
                out = self._compiled_call(x, levels, hist, features)
                if out is not None:
                    return out
            return self.policy.predict_x0(x, levels, hist, features)

    def _compiled_call(self, x, levels, hist, features) -> torch.Tensor | None:
        """The compiled network's x0, or None (and the eager network from now on) if compiling or running it
        failed: a broken compiler toolchain must not stop a control loop."""
        try:
            return self.policy.predict_x0(x, levels, hist, features, self.compiled)
        except Exception as e:  # noqa: BLE001 - any compiler or runtime failure: the eager network
            warnings.warn(f"the compiled network failed ({type(e).__name__}: {e}); using the eager network from now "
                          "on", RuntimeWarning, stacklevel=4)
            self.compiled, self.compile_failed = None, True
            return None

    def step(self, x: torch.Tensor, levels: torch.Tensor, hist: torch.Tensor, c0: torch.Tensor, c1: torch.Tensor,
             guidance: Guidance | None = None, features: tuple[torch.Tensor, ...] | None = None) -> DenoiseOutput:
        """One (guided) DDIM step of the whole sequence x (B, H, D) at ``levels`` with coefficients c0, c1
        (``features``: the levels' network features, precomputed; None: computed in the network call)."""
        if guidance is None:
            x0 = self.predict(x, levels, hist, features)
            return DenoiseOutput(x0, self.noise.ddim_apply(x, x0, c0, c1))
        x0, delta = guidance.correction(self, x, levels, hist, c0, features)
        out = self.noise.ddim_apply(x, x0, c0, c1)
        return DenoiseOutput(x0, out if delta is None else out - delta)
