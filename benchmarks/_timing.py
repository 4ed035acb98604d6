"""Timing helpers shared by the benchmark scripts (run them from the repository root: ``python benchmarks/X.py``)."""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

import numpy as np


def timer(fn, n: int) -> list[float]:
    """Wall times (ms) of ``n`` calls of ``fn``."""
    out = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t) * 1e3)
    return out


def median_p95(samples: dict[str, list[float]]) -> dict[str, float]:
    """``{"x_ms": [...]}`` -> ``{"x_ms": median, "x_p95_ms": 95th percentile}``."""
    res = {}
    for k, v in samples.items():
        res[k] = statistics.median(v)
        res[k.replace("_ms", "_p95_ms")] = float(np.percentile(v, 95))
    return res


def report(out: dict, path: Path | None, skip: tuple[str, ...] = ()) -> None:
    """Print ``out`` as aligned ``key value`` lines (except ``skip``) and write it as JSON to ``path`` if given."""
    for k, v in out.items():
        if k not in skip:
            print(f"{k:<32}{v:.4g}" if isinstance(v, float) else f"{k:<32}{v}")
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(out, indent=1) + "\n")


def queue_inputs(checkpoint: str):
    """The frozen policy of ``checkpoint`` (eval mode, no parameter gradients) and one batch-1 network input at
    RA-DP's queue levels: ``(policy, network, levels (1, H), x (1, H, D) noise, history (1, N, Do) noise)``."""
    import torch

    from radp_core import Policy

    policy = Policy.from_pretrained(checkpoint).eval()
    policy.requires_grad_(False)
    c = policy.config
    levels = (policy.tau * torch.arange(1, c.horizon + 1)).unsqueeze(0)
    return (policy, policy.model, levels, torch.randn(1, c.horizon, c.action_dim),
            torch.randn(1, c.n_obs_steps, c.obs_dim))
