"""What each piece of ``QueueSampler(compile=True)`` buys, at batch 1, in one run (issue #13).

Timed, interleaved in rounds after warm-up (the shipped ``reach-v3-radp`` network, level features precomputed):

- ``fwd_bwd_eager``: the eager network's forward + backward w.r.t. the noisy input (the reference);
- ``compile_default``: ``torch.compile`` of the unchanged network, default options;
- ``gemm_default``: ``torch.compile`` of :func:`radp_core.fast.gemm_network` (every convolution an im2col + GEMM);
- ``gemm_cpp_wrapper``: + ``cpp_wrapper`` (kernels and GEMM calls sequenced in C++);
- ``gemm_cpp_wrapper_1thread``: + ``cpp.threads=1`` (one thread in the generated elementwise kernels);
- ``compile_tick_network``: + no guards on modules = :func:`radp_core.fast.compiled_network`;
- ``correction_eager`` / ``correction_fused``: the whole guided correction (network, the reach guide's cost
  ``Repel + SpeedLimit``, its gradient through the network, the guidance step), eager with autograd / as one
  compiled graph (:meth:`radp_core.guidance.Guidance.fusable` through :func:`radp_core.fast.compile_tick`, what
  ``QueueSampler(compile=True)`` runs).

Each compiled variant is checked against the eager gradient (max abs difference printed as ``err_*``). Compile
times are printed as ``compile_s_*`` (cold inductor cache: tens of seconds each).

Usage::

    python benchmarks/compile_options.py --threads 2 --json docs/data/perf/compile_options.json
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from _timing import median_p95, queue_inputs, report, timer
from tick_speed import _guide

from radp_core.fast import WithFeatures, compile_tick, compiled_network, gemm_network
from radp_core.guidance import Guidance
from radp_core.stats import SamplerStats
from radp_guide import GuidanceStepConfig
from radp_guide.step import guidance_step


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="checkpoints/reach-v3-radp")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--calls", type=int, default=150)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    policy, net, levels, x, hist = queue_inputs(a.checkpoint)
    feats = net.level_features(levels)

    def fwd_bwd(f):
        def run():
            xg = x.clone().requires_grad_(True)
            return torch.autograd.grad(f(xg, levels, hist, feats).sum(), xg)[0]
        return run

    variants = {
        "compile_default": lambda: torch.compile(WithFeatures(net), dynamic=False),
        "gemm_default": lambda: torch.compile(WithFeatures(gemm_network(net)), dynamic=False),
        "gemm_cpp_wrapper": lambda: torch.compile(WithFeatures(gemm_network(net)), dynamic=False,
                                                  options={"cpp_wrapper": True}),
        "gemm_cpp_wrapper_1thread": lambda: torch.compile(WithFeatures(gemm_network(net)), dynamic=False,
                                                          options={"cpp_wrapper": True, "cpp.threads": 1}),
        "compile_tick_network": lambda: compiled_network(net),
    }
    ref = fwd_bwd(net)()
    fns = {"fwd_bwd_eager_ms": fwd_bwd(net)}
    out: dict = {"threads": torch.get_num_threads(), "torch": torch.__version__}
    for name, make in variants.items():
        f = fwd_bwd(make())
        t0 = time.perf_counter()
        g = f()
        out[f"compile_s_{name}"] = time.perf_counter() - t0
        out[f"err_{name}"] = float((g - ref).abs().max())
        fns[f"{name}_ms"] = f

    # the whole guided correction: eager autograd vs one compiled graph
    guidance = Guidance(_guide(1), GuidanceStepConfig(eta=1.0), "network", policy.action_normalizer, SamplerStats())
    func_grad_corr = guidance.fusable(policy, net)  # torch.func.grad on the eager network, not compiled

    def correction_eager():
        xg = x.clone().requires_grad_(True)
        x0 = policy.predict_x0(xg, levels, hist, feats)
        cost = guidance.cost(guidance.actions.unnormalize(x0), levels)
        (grad,) = torch.autograd.grad(cost.sum(), xg)
        return guidance_step(cost.detach(), grad, guidance.step_config).delta

    fused = compile_tick(guidance.fusable(policy, gemm_network(net)))

    def correction_fused():
        with torch.no_grad():
            return fused(x, levels, hist, feats)[2].delta

    t0 = time.perf_counter()
    d = correction_fused()
    out["compile_s_correction_fused"] = time.perf_counter() - t0
    d_ref = correction_eager()
    out["err_correction_fused"] = float((d - d_ref).abs().max())
    out["err_correction_func_grad"] = float((func_grad_corr(x, levels, hist, feats)[2].delta - d_ref).abs().max())
    fns["correction_eager_ms"], fns["correction_fused_ms"] = correction_eager, correction_fused

    samples: dict[str, list[float]] = {k: [] for k in fns}
    for f in fns.values():
        timer(f, 10)
    for _ in range(a.rounds):
        for k, f in fns.items():
            samples[k] += timer(f, a.calls)
    res = median_p95(samples)
    out |= res
    for k in fns:
        if k != "fwd_bwd_eager_ms":
            out[f"ratio_{k[:-3]}_to_fwd_bwd_eager"] = res[k] / res["fwd_bwd_eager_ms"]
    report(out, a.json)


if __name__ == "__main__":
    main()
