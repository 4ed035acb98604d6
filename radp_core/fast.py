"""Faster execution of a trained network for the control tick, with the same outputs (issue #13).

:func:`frozen_network` traces :class:`~radp_core.network.ConditionalUnet1D` with precomputed level features
(:meth:`ConditionalUnet1D.level_features`), freezes it (weights become constants) and lets TorchScript optimise it
for inference (``torch.jit.optimize_for_inference``: oneDNN convolutions with prepacked weights, fused
elementwise ops). It runs without autograd only: RA-DP's unguided tick and its guided tick with ``gradient="x0"``
(the cost's gradient is taken w.r.t. the predicted clean actions, never through the network). The traced graph
serves any batch size. ``QueueSampler(jit=True)`` uses it; the eager network stays the reference and the
fallback (outputs equal to 1e-5: ``tests/test_fast_tick.py``).
"""

from __future__ import annotations

import warnings

import torch
from torch import nn

from radp_core.network import ConditionalUnet1D

__all__ = ["frozen_network"]


class _WithFeatures(nn.Module):
    def __init__(self, model: ConditionalUnet1D):
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor, levels: torch.Tensor, obs: torch.Tensor,
                features: tuple[torch.Tensor, ...]) -> torch.Tensor:
        return self.model(x, levels, obs, features)


def frozen_network(model: ConditionalUnet1D, x: torch.Tensor, levels: torch.Tensor, obs: torch.Tensor):
    """A frozen, inference-optimised TorchScript copy of ``model`` called as ``f(x, levels, obs, features)``.

    Args:
        model: the trained network (eval mode; it is not modified); x (B, H, D), levels (B, H), obs (B, N, Do):
            example inputs (any batch size; the copy serves all).

    Returns:
        the frozen module; ``features`` must be ``model.level_features(levels)`` (the copy does not compute them).
    """
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad(), warnings.catch_warnings():
            # GroupNorm's input check converts a shape to a bool while tracing: constant for this network
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            feats = model.level_features(levels)
            traced = torch.jit.trace(_WithFeatures(model), (x, levels, obs, feats), check_trace=False)
            return torch.jit.optimize_for_inference(torch.jit.freeze(traced.eval()))
    finally:
        model.train(was_training)
