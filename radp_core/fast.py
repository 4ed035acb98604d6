"""Faster execution of a trained network for the control tick, with the same outputs (issue #13).

:func:`frozen_network` traces :class:`~radp_core.network.ConditionalUnet1D` with precomputed level features
(:meth:`ConditionalUnet1D.level_features`), freezes it (weights become constants) and lets TorchScript optimise it
for inference (``torch.jit.optimize_for_inference``: oneDNN convolutions with prepacked weights, fused
elementwise ops). It runs without autograd only: RA-DP's unguided tick and its guided tick with ``gradient="x0"``
(the cost's gradient is taken w.r.t. the predicted clean actions, never through the network). The traced graph
serves any batch size. ``QueueSampler(jit=True)`` uses it; the eager network stays the reference and the
fallback (outputs equal to 1e-5: ``tests/test_fast_tick.py``).

:func:`compiled_network` serves the guided tick, whose gradient goes through the network (autograd). It
rewrites every stride-1 ``Conv1d`` of kernel > 1 as im2col (``unfold``) and one GEMM
(:class:`GemmConv1d`): at batch 1 PyTorch runs those convolutions on its slow native path, and the
im2col/GEMM form is what inductor can fuse and hand to a BLAS GEMM. Then it compiles the copy with
``torch.compile`` (inductor, static shapes; forward and backward graphs). On this project's CPU the
network's forward + backward at batch 1 falls to about 0.65-0.7x of the eager one
(``benchmarks/tick_speed.py --compile``). The first call per batch size compiles, which takes tens of
seconds. ``QueueSampler(compile=True)`` uses it.
"""

from __future__ import annotations

import copy
import warnings

import torch
import torch.nn.functional as F
from torch import nn

from radp_core.network import ConditionalUnet1D

__all__ = ["GemmConv1d", "compiled_network", "frozen_network", "gemm_network"]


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


class GemmConv1d(nn.Module):
    """A stride-1 ``nn.Conv1d`` (no dilation, one group, zero padding) as im2col and one GEMM, same numbers.

    Args:
        conv: the convolution; its weight (C_out, C_in, k) is copied once, transposed to (C_in k, C_out).

    ``forward``: x (B, C_in, T) -> (B, C_out, T'), T' = T + 2 padding - k + 1; differentiable w.r.t. x.
    """

    def __init__(self, conv: nn.Conv1d):
        super().__init__()
        if (conv.stride, conv.dilation, conv.groups, conv.padding_mode) != ((1,), (1,), 1, "zeros") or \
                isinstance(conv.padding, str):
            raise ValueError(f"GemmConv1d needs a stride-1, undilated, ungrouped, zero-padded Conv1d, got {conv}")
        self.k, self.pad = conv.kernel_size[0], conv.padding[0]
        w = conv.weight.detach()
        self.register_buffer("weight_t", w.reshape(w.shape[0], -1).t().contiguous())  # (C_in k, C_out)
        bias = conv.bias.detach().clone() if conv.bias is not None else torch.zeros(w.shape[0], dtype=w.dtype)
        self.register_buffer("bias", bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, C, _ = x.shape
        cols = F.pad(x, (self.pad, self.pad)).unfold(2, self.k, 1)  # (B, C, T', k)
        T = cols.shape[2]
        out = torch.addmm(self.bias, cols.permute(0, 2, 1, 3).reshape(B * T, C * self.k), self.weight_t)
        return out.reshape(B, T, -1).transpose(1, 2)


def gemm_network(model: ConditionalUnet1D) -> ConditionalUnet1D:
    """A frozen copy of ``model`` (eval mode, no parameter gradients) with every stride-1 ``Conv1d`` of kernel > 1
    replaced by :class:`GemmConv1d`; the same outputs and input gradients (to float32 rounding)."""
    out = copy.deepcopy(model).eval()
    out.requires_grad_(False)
    for mod in list(out.modules()):
        for name, child in list(mod.named_children()):
            if isinstance(child, nn.Conv1d) and child.kernel_size[0] > 1 and child.stride == (1,):
                setattr(mod, name, GemmConv1d(child))
    return out


def compiled_network(model: ConditionalUnet1D):
    """:func:`gemm_network` of ``model`` compiled by ``torch.compile`` (inductor, static shapes), called as
    ``f(x, levels, obs, features)`` like the network; differentiable w.r.t. x. Compiles on the first call per
    input shape (tens of seconds)."""
    return torch.compile(_WithFeatures(gemm_network(model)), dynamic=False)
