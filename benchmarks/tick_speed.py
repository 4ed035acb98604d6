"""The control tick against its own reference and the compute bound (issue #13), in one run.

Timed, interleaved in rounds after warm-up, batch 1 unless said (the shipped ``reach-v3-radp`` network):

- ``fwd`` / ``fwd_bwd``: the eager bare network forward (no autograd) / forward + backward of a scalar of the
  output w.r.t. the noisy input, levels recomputed every call (the reference of the issue's ratios);
- ``tick_ref`` / ``tick_fast``: one unguided ``QueueSampler.step`` with ``cache_levels=False`` (the tick as it was
  before issue #13) / ``True`` (what depends only on the queue's levels computed once per reset);
- ``guided_ref`` / ``guided_fast``: the same with the reach guide (``Repel + SpeedLimit``, obstacle next to the
  path so the correction is applied; gradient through the network);
- ``tick_jit``: the unguided tick through the frozen TorchScript copy (``QueueSampler(jit=True)``);
- ``guided_x0_ref`` / ``guided_x0_jit``: the guided tick with ``gradient="x0"`` (no backward pass through the
  network) on the reference path / through the frozen copy;
- ``guided_fast_bB``: the fast guided tick at batch B (8, 64, 256), reported per environment;
- with ``--compile``: ``guided_compiled``, the guided tick with ``QueueSampler(compile=True)`` (network, guide,
  gradient and guidance step as one compiled graph, :func:`radp_core.fast.compile_tick`; compiled before timing,
  the compile time reported as ``compile_s``), at batch 1 and at the ``--batches``; ``tick_compiled``, the
  unguided tick with ``compile=True`` (the compiled GEMM copy of the network), batch 1.

The compute bound: FLOPs of one call (``torch.utils.flop_counter``: the forward for the unguided tick, the
forward + backward w.r.t. the input, ~1.9x the forward, for the guided one) divided by the GFLOP/s the same
network reaches in this run at batch 256 (forward, no autograd).

Usage::

    python benchmarks/tick_speed.py --threads 2 --json docs/data/perf/tick_speed.json [--compile]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from _timing import median_p95, queue_inputs, report, timer
from torch.utils.flop_counter import FlopCounterMode

from radp_core import QueueSampler
from radp_guide import GuidanceStepConfig, Repel, SpeedLimit, Spheres


def _guide(B: int):
    sph = Spheres(torch.tensor([[0.0, 0.6, 0.2]]).expand(B, 1, 3).clone(), torch.full((B, 1), 0.05))
    return Repel(sph, margin=0.3) + SpeedLimit(0.8, 0.0125)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="checkpoints/reach-v3-radp")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--ticks", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--batches", type=int, nargs="+", default=[8, 64, 256])
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--compile", action="store_true", help="also time the compiled guided tick (compiles first)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    policy, m, lv, x, hist = queue_inputs(a.checkpoint)
    (_, H, D), (_, N, Do) = x.shape, hist.shape

    def fwd():
        with torch.inference_mode():
            m(x, lv, hist)

    def fwd_bwd():
        xg = x.clone().requires_grad_(True)
        torch.autograd.grad(m(xg, lv, hist).sum(), xg)

    def sampler(B, guided, cache, jit=False, gradient="network", compile=False):
        s = QueueSampler(policy, guide=_guide(B) if guided else None, step=GuidanceStepConfig(eta=1.0), seed=0,
                         cache_levels=cache, jit=jit, gradient=gradient, compile=compile)
        obs = torch.tensor([[0.0, 0.6, 0.2, 0.1, 0.8, 0.2]]).expand(B, Do).clone()
        s.reset(obs)
        return lambda: s.step(obs)

    fns = {"fwd_ms": fwd, "fwd_bwd_ms": fwd_bwd,
           "tick_ref_ms": sampler(1, False, False), "tick_fast_ms": sampler(1, False, True),
           "guided_ref_ms": sampler(1, True, False), "guided_fast_ms": sampler(1, True, True),
           "tick_jit_ms": sampler(1, False, True, jit=True),
           "guided_x0_ref_ms": sampler(1, True, False, gradient="x0"),
           "guided_x0_jit_ms": sampler(1, True, True, jit=True, gradient="x0")}
    batched = {f"guided_fast_b{B}_ms": sampler(B, True, True) for B in a.batches}
    compile_s = None
    if a.compile:
        t0 = time.perf_counter()
        fns["guided_compiled_ms"] = sampler(1, True, True, compile=True)
        fns["guided_compiled_ms"]()  # the first tick is eager, the second compiles
        fns["guided_compiled_ms"]()
        compile_s = time.perf_counter() - t0
        fns["tick_compiled_ms"] = sampler(1, False, True, compile=True)
        fns["tick_compiled_ms"]()
        for B in a.batches:
            batched[f"guided_compiled_b{B}_ms"] = sampler(B, True, True, compile=True)
            batched[f"guided_compiled_b{B}_ms"]()
            batched[f"guided_compiled_b{B}_ms"]()
    samples: dict[str, list[float]] = {k: [] for k in [*fns, *batched]}
    for f in [*fns.values(), *batched.values()]:
        timer(f, 10)
    for _ in range(a.rounds):  # batch-1 measurements interleaved in rounds, the batched ones after them
        for k, f in fns.items():
            samples[k] += timer(f, a.ticks)
    for _ in range(a.rounds):
        for k, f in batched.items():
            samples[k] += timer(f, max(a.ticks // 10, 5))
    res = median_p95(samples)
    with FlopCounterMode(display=False) as fc:
        m(x, lv, hist)
    flops = fc.get_total_flops()
    xg = x.clone().requires_grad_(True)
    with FlopCounterMode(display=False) as fc:  # the backward w.r.t. the input only (frozen weights): ~1x more
        m(xg, lv, hist).sum().backward()
    flops_fwd_bwd = fc.get_total_flops()
    xb, lb, hb = torch.randn(256, H, D), lv.expand(256, H), torch.randn(256, N, Do)
    with torch.inference_mode():
        m(xb, lb, hb)
        t0 = time.perf_counter()
        for _ in range(5):
            m(xb, lb, hb)
        big = (time.perf_counter() - t0) / 5
    gflops = 256 * flops / big / 1e9
    bound_ms = flops / (gflops * 1e9) * 1e3
    bound_fb_ms = flops_fwd_bwd / (gflops * 1e9) * 1e3
    out = {"threads": a.threads, "flops_fwd": flops, "flops_fwd_bwd": flops_fwd_bwd, "gflops_batch256": gflops,
           "bound_fwd_ms": bound_ms, "bound_fwd_bwd_ms": bound_fb_ms, **res}
    out["ratio_tick_fast_to_fwd"] = res["tick_fast_ms"] / res["fwd_ms"]
    out["ratio_tick_ref_to_fwd"] = res["tick_ref_ms"] / res["fwd_ms"]
    out["ratio_tick_jit_to_fwd"] = res["tick_jit_ms"] / res["fwd_ms"]
    out["ratio_guided_x0_jit_to_fwd_bwd"] = res["guided_x0_jit_ms"] / res["fwd_bwd_ms"]
    out["ratio_guided_fast_to_fwd_bwd"] = res["guided_fast_ms"] / res["fwd_bwd_ms"]
    out["ratio_guided_ref_to_fwd_bwd"] = res["guided_ref_ms"] / res["fwd_bwd_ms"]
    out["tick_fast_over_bound"] = res["tick_fast_ms"] / bound_ms
    out["guided_fast_over_bound"] = res["guided_fast_ms"] / bound_fb_ms
    for B in a.batches:
        out[f"guided_fast_per_env_b{B}_ms"] = res[f"guided_fast_b{B}_ms"] / B
        out[f"ratio_per_env_b{B}_to_b1"] = out[f"guided_fast_per_env_b{B}_ms"] / res["guided_fast_ms"]
    if a.compile:
        out["compile_s"] = compile_s
        out["ratio_guided_compiled_to_fwd_bwd"] = res["guided_compiled_ms"] / res["fwd_bwd_ms"]
        out["ratio_tick_compiled_to_fwd"] = res["tick_compiled_ms"] / res["fwd_ms"]
        out["tick_compiled_over_bound"] = res["tick_compiled_ms"] / bound_ms
        out["guided_compiled_over_bound"] = res["guided_compiled_ms"] / bound_fb_ms
        for B in a.batches:
            out[f"guided_compiled_per_env_b{B}_ms"] = res[f"guided_compiled_b{B}_ms"] / B
            out[f"ratio_compiled_per_env_b{B}_to_b1"] = (out[f"guided_compiled_per_env_b{B}_ms"]
                                                        / res["guided_compiled_ms"])
    report(out, a.json)


if __name__ == "__main__":
    main()
