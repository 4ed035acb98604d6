"""Where the batch-1 guided tick's time goes, and which CPU execution paths could cut it (issue #13).

At batch 1 PyTorch runs the U-Net's ``Conv1d`` layers on its native ``_slow_conv2d`` path: oneDNN is chosen
only for batch > 1, large inputs or kernels wider than 3 in both spatial dims. This script times, interleaved
in rounds after warm-up, for each distinct (C_in, C_out, T) kernel-5 convolution of the shipped network:

- ``conv1d``: ``F.conv1d`` (the network's path); ``mkldnn``: ``torch.mkldnn_convolution`` forced;
  ``gemm``: :class:`radp_core.fast.GemmConv1d`, im2col (``unfold``) and one ``addmm`` with the weight
  pre-transposed, the same arithmetic;
- each forward alone and forward + backward w.r.t. the input (autograd; the guided tick's pattern);

and, for the whole network, the eager forward + backward against ``torch.compile`` (inductor) of the same
module (``--compile``; the compile time is printed too). Outputs agree to float32 rounding (printed).

Usage::

    python benchmarks/conv_paths.py --threads 2 --json docs/data/perf/conv_paths.json [--compile]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from _timing import median_p95, queue_inputs, report, timer

from radp_core.fast import GemmConv1d


def _conv_shapes(model: torch.nn.Module, x: torch.Tensor, levels: torch.Tensor, obs: torch.Tensor):
    """The distinct (conv module, input shape) of the stride-1 kernel>1 Conv1d layers in one forward."""
    seen, hooks = {}, []

    def record(mod, inp, out) -> None:
        seen.setdefault((mod.in_channels, mod.out_channels, inp[0].shape[-1]), mod)

    for mod in model.modules():
        if isinstance(mod, torch.nn.Conv1d) and mod.kernel_size[0] > 1 and mod.stride[0] == 1:
            hooks.append(mod.register_forward_hook(record))
    with torch.no_grad():
        model(x, levels, obs)
    for h in hooks:
        h.remove()
    return seen


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="checkpoints/reach-v3-radp")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--compile", action="store_true", help="also time torch.compile of the network's fwd + bwd")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    _, m, lv, x, hist = queue_inputs(a.checkpoint)

    fns, out = {}, {"threads": a.threads}
    for (cin, cout, T), conv in sorted(_conv_shapes(m, x, lv, hist).items()):
        w, b, p = conv.weight, conv.bias, conv.padding[0]
        gemm = GemmConv1d(conv)
        xi = torch.randn(1, cin, T)
        name = f"{cin}x{cout}xT{T}"
        out[f"{name}_gemm_max_abs_diff"] = float((gemm(xi) - F.conv1d(xi, w, b, padding=p)).abs().max())

        def fb(f, xi=xi):
            def run():
                xg = xi.clone().requires_grad_(True)
                torch.autograd.grad(f(xg).sum(), xg)
            return run

        def conv1d(z, w=w, b=b, p=p):
            return F.conv1d(z, w, b, padding=p)

        def mkl(z, w=w, b=b, p=p):
            return torch.mkldnn_convolution(z, w, b, [p], [1], [1], 1)

        fns[f"{name}_conv1d_fwd_ms"] = (lambda f=conv1d, xi=xi: f(xi))
        fns[f"{name}_mkldnn_fwd_ms"] = (lambda f=mkl, xi=xi: f(xi))
        fns[f"{name}_gemm_fwd_ms"] = (lambda f=gemm, xi=xi: f(xi))
        fns[f"{name}_conv1d_fwd_bwd_ms"] = fb(conv1d)
        fns[f"{name}_gemm_fwd_bwd_ms"] = fb(gemm)

    def net_fb(model):
        def run():
            xg = x.clone().requires_grad_(True)
            torch.autograd.grad(model(xg, lv, hist).sum(), xg)
        return run

    fns["net_fwd_bwd_eager_ms"] = net_fb(m)
    if a.compile:
        cm = torch.compile(m, dynamic=False)
        t = time.perf_counter()
        net_fb(cm)()
        out["compile_s"] = time.perf_counter() - t
        xg = x.clone().requires_grad_(True)
        g_ref = torch.autograd.grad(m(xg, lv, hist).sum(), xg)[0]
        xg = x.clone().requires_grad_(True)
        out["compiled_grad_max_abs_diff"] = float((torch.autograd.grad(cm(xg, lv, hist).sum(), xg)[0] - g_ref)
                                                  .abs().max())
        fns["net_fwd_bwd_compiled_ms"] = net_fb(cm)
    samples: dict[str, list[float]] = {k: [] for k in fns}
    for f in fns.values():
        timer(f, 10)
    calls = {k: (a.calls if "net_" not in k else max(20, a.calls // 5)) for k in fns}
    for _ in range(a.rounds):
        for k, f in fns.items():
            samples[k] += timer(f, calls[k])
    out.update(median_p95(samples))
    report(out, a.json, skip=tuple(k for k in out if "_p95_" in k))


if __name__ == "__main__":
    main()
