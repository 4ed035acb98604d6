"""Faster execution of a trained network for the control tick, with the same outputs (issue #13).

:func:`frozen_network` traces :class:`~radp_core.network.ConditionalUnet1D` with precomputed level features
(:meth:`ConditionalUnet1D.level_features`), freezes it (weights become constants) and lets TorchScript optimise it
for inference (``torch.jit.optimize_for_inference``: oneDNN convolutions with prepacked weights, fused
elementwise ops). It runs without autograd only: RA-DP's unguided tick and its guided tick with ``gradient="x0"``
(the cost's gradient is taken w.r.t. the predicted clean actions, never through the network). The traced graph
serves any batch size. ``QueueSampler(jit=True)`` uses it; the eager network stays the reference and the
fallback (outputs equal to 1e-5: ``tests/test_fast_tick.py``).

:func:`compile_tick` serves the guided tick, whose gradient goes through the network. ``QueueSampler(
compile=True)`` hands it the whole correction (:meth:`radp_core.guidance.Guidance.fusable`: the network, the
guide's cost, its gradient by ``torch.func.grad`` and the guidance step), which inductor compiles into one
inference graph, no autograd tape at run time. The network in it is :func:`gemm_network`'s copy: every
``Conv1d`` and ``ConvTranspose1d`` as im2col (``unfold``) and one GEMM (:class:`GemmConv1d`,
:class:`GemmConvTranspose1d`); at batch 1 PyTorch runs those convolutions on its slow native path, and the GEMM
form is what inductor fuses with the GroupNorm / Mish / FiLM chains around it. On this project's CPU the guided
tick falls to about 0.4x the eager network's forward + backward (``benchmarks/tick_speed.py --compile``; what
each piece buys: ``benchmarks/compile_options.py``). The first call per batch size compiles (tens of seconds).
:func:`compiled_network` is the network alone under the same options, differentiable with autograd (the
fallback, and ``iters > 1``).
"""

from __future__ import annotations

import copy
import os
import shutil
import types
import warnings

import torch
import torch.nn.functional as F
from torch import nn

from radp_core.network import ConditionalUnet1D

__all__ = ["GemmConv1d", "GemmConvTranspose1d", "WithFeatures", "compile_available", "compile_tick", "compiled_network",
           "frozen_network", "gemm_network"]


class WithFeatures(nn.Module):
    """``model`` called as ``f(x, levels, obs, features)`` (a module for tracing and compiling)."""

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
            traced = torch.jit.trace(WithFeatures(model), (x, levels, obs, feats), check_trace=False)
            return torch.jit.optimize_for_inference(torch.jit.freeze(traced.eval()))
    finally:
        model.train(was_training)


class GemmConv1d(nn.Module):
    """An ``nn.Conv1d`` (no dilation, one group, zero padding, any stride) as im2col and one GEMM, same numbers.

    Args:
        conv: the convolution; its weight (C_out, C_in, k) is copied once, transposed to (C_in k, C_out).

    ``forward``: x (B, C_in, T) -> (B, C_out, T'), T' = (T + 2 padding - k) // stride + 1; differentiable
    w.r.t. x.
    """

    def __init__(self, conv: nn.Conv1d):
        super().__init__()
        if (conv.dilation, conv.groups, conv.padding_mode) != ((1,), 1, "zeros") or isinstance(conv.padding, str):
            raise ValueError(f"GemmConv1d needs an undilated, ungrouped, zero-padded Conv1d, got {conv}")
        w = conv.weight.detach()
        self._setup(w.reshape(w.shape[0], -1).t(), conv.bias, w.shape[0], conv.kernel_size[0], conv.stride[0],
                    conv.padding[0])

    def _setup(self, weight_t: torch.Tensor, bias: torch.Tensor | None, c_out: int, k: int, stride: int,
               pad: int) -> None:
        self.k, self.stride, self.pad = k, stride, pad
        self.register_buffer("weight_t", weight_t.contiguous().clone())  # (C_in k, C_out)
        bias = bias.detach().clone() if bias is not None else torch.zeros(c_out, dtype=weight_t.dtype)
        self.register_buffer("bias", bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, C, _ = x.shape
        if self.k == 1 and self.stride == 1 and self.pad == 0:  # a pointwise convolution: no im2col
            out = torch.addmm(self.bias, x.transpose(1, 2).reshape(-1, C), self.weight_t)
            return out.reshape(B, -1, self.bias.shape[0]).transpose(1, 2)
        cols = F.pad(x, (self.pad, self.pad)).unfold(2, self.k, self.stride)  # (B, C, T', k)
        T = cols.shape[2]
        out = torch.addmm(self.bias, cols.permute(0, 2, 1, 3).reshape(B * T, C * self.k), self.weight_t)
        return out.reshape(B, T, -1).transpose(1, 2)


class GemmConvTranspose1d(GemmConv1d):
    """An ``nn.ConvTranspose1d`` (no dilation, one group, zero padding) as a stride-1 :class:`GemmConv1d` of its
    input with ``stride - 1`` zeros between samples, the kernel flipped; same numbers.

    ``forward``: x (B, C_in, T) -> (B, C_out, (T - 1) stride - 2 padding + k + output_padding).
    """

    def __init__(self, conv: nn.ConvTranspose1d):  # noqa: D107 - documented on the class
        nn.Module.__init__(self)
        if (conv.dilation, conv.groups, conv.padding_mode) != ((1,), 1, "zeros") or \
                conv.padding[0] > conv.kernel_size[0] - 1:
            raise ValueError(f"GemmConvTranspose1d needs an undilated, ungrouped ConvTranspose1d with "
                             f"padding < kernel, got {conv}")
        w = conv.weight.detach()  # (C_in, C_out, k)
        k = conv.kernel_size[0]
        # equivalent stride-1 convolution weight (C_out, C_in, k), flipped in time
        w_conv = w.flip(-1).transpose(0, 1)
        self._setup(w_conv.reshape(w_conv.shape[0], -1).t(), conv.bias, w.shape[1], k, 1, 0)
        self.up, self.tpad = conv.stride[0], k - 1 - conv.padding[0]
        self.out_pad = conv.output_padding[0]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, C, T = x.shape
        if self.up > 1:  # (B, C, T, up) with the sample first, then zeros -> (B, C, T up - (up - 1))
            x = F.pad(x.unsqueeze(-1), (0, self.up - 1)).reshape(B, C, T * self.up)[..., : (T - 1) * self.up + 1]
        return super().forward(F.pad(x, (self.tpad, self.tpad + self.out_pad)))


def gemm_network(model: ConditionalUnet1D) -> ConditionalUnet1D:
    """A frozen copy of ``model`` (eval mode, no parameter gradients) with every ``Conv1d`` and ``ConvTranspose1d``
    replaced by :class:`GemmConv1d` / :class:`GemmConvTranspose1d`; the same outputs and input gradients (to
    float32 rounding)."""
    out = copy.deepcopy(model).eval()
    out.requires_grad_(False)
    for mod in list(out.modules()):
        for name, child in list(mod.named_children()):
            if isinstance(child, nn.Conv1d):
                setattr(mod, name, GemmConv1d(child))
            elif isinstance(child, nn.ConvTranspose1d):
                setattr(mod, name, GemmConvTranspose1d(child))
    return out


# Inductor options, each measured on this project's CPU (benchmarks/compile_options.py): the C++ wrapper
# (the graph's kernels and GEMM calls are sequenced in C++, not Python), one thread in the generated elementwise
# kernels (at batch 1 an OpenMP parallel region costs more than the kernel; the GEMMs keep torch's threads), and
# no guards on nn.Modules (the compiled functions close over private, frozen module copies that nothing changes,
# so checking them on every call is pure cost).
_OPTIONS = {"cpp_wrapper": True, "cpp.threads": 1}
if hasattr(torch.compiler, "skip_guard_on_all_nn_modules_unsafe"):  # torch >= 2.8
    _OPTIONS["guard_filter_fn"] = torch.compiler.skip_guard_on_all_nn_modules_unsafe


def compile_available() -> bool:
    """Whether :func:`compile_tick` can work here: torch's inductor imports and a C++ compiler is found (``$CXX``,
    else ``c++``, ``g++`` or ``clang++`` on the ``PATH``), which inductor's CPU backend needs."""
    cxx = os.environ.get("CXX")
    if not (cxx and shutil.which(cxx)) and not any(shutil.which(c) for c in ("c++", "g++", "clang++")):
        return False
    try:
        import torch._inductor  # noqa: F401
    except Exception:  # noqa: BLE001 - any import failure means no inductor
        return False
    return True


def compile_tick(fn, batch_size: int = 1):
    """``torch.compile(fn)`` (inductor, static shapes) with the options this module measured for the control tick.

    ``batch_size``: the batch the tick will run at; above 8 the generated kernels keep torch's threads.
    Guards on nn.Modules are skipped, so ``fn`` must only close over modules that are never changed afterwards
    (a :func:`gemm_network` copy, a frozen policy); guards on everything else (a guide's tensors and numbers)
    stay, and a change there recompiles."""
    options = dict(_OPTIONS)
    if batch_size > 8:
        options.pop("cpp.threads")

    def tick(*args):
        return fn(*args)

    # torch.compile keeps its graphs per code object: a code object of its own keeps this function's graphs apart
    # from every other compile_tick's (the module guards are skipped, so another network must never match them)
    tick = types.FunctionType(tick.__code__.replace(), tick.__globals__, "tick", None, tick.__closure__)
    return torch.compile(tick, dynamic=False, options=options)


def compiled_network(model: ConditionalUnet1D, batch_size: int = 1):
    """:func:`gemm_network` of ``model`` compiled by :func:`compile_tick`, called as ``f(x, levels, obs,
    features)`` like the network; differentiable w.r.t. x. Compiles on the first call per input shape (tens of
    seconds)."""
    return compile_tick(WithFeatures(gemm_network(model)), batch_size)
