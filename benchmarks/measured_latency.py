"""A robot's latency per method: the batch-1 call (the guide's slot update + one policy call) on this machine, and
the control periods it occupies, as ``radp eval --run.latency measured`` measures it before running.

    python benchmarks/measured_latency.py --threads 2 --obstacles scene-v2 moving-v2 [--compile] [--json OUT]
    python benchmarks/measured_latency.py --threads 2 --preset reach-wall-realtime   # the perceived wall

For RA-DP (``radp``), Guided-DP (``guided-dp``) and RTC (``guided-dp-rtc``) with the settings of ``--preset``
(``radp_bench.presets.PRESETS``; default ``scene-v2``, and its task and obstacle kinds unless ``--obstacles``),
median of ``--calls`` calls after ``--warmup``, repeated ``--rounds`` times on different
seeds; prints ms and d = ceil(ms / 12.5 ms) per round. Run it alone on the machine.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import torch

from radp_bench.methods import Method, RunConfig, measure_latency, shipped_checkpoint
from radp_bench.presets import PRESETS
from radp_bench.task import get_task
from radp_core import Policy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--preset", default="scene-v2", choices=sorted(PRESETS))
    ap.add_argument("--obstacles", nargs="+", default=None, help="default: scene-v2 moving-v2, or the preset's")
    ap.add_argument("--methods", nargs="+", default=["radp", "guided-dp", "guided-dp-rtc"])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--calls", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--seed", type=int, default=80000)
    ap.add_argument("--compile", action="store_true", help="RA-DP with SamplerConfig(compile=True)")
    ap.add_argument("--gradient", choices=["network", "x0"], default=None,
                    help="RA-DP's guidance gradient (SamplerConfig.gradient; default: the preset's)")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    task_name, kinds, settings = PRESETS[a.preset]
    obstacles = a.obstacles or (["scene-v2", "moving-v2"] if a.preset == "scene-v2" else list(kinds))
    task = get_task(task_name)
    policies = {k: Policy.from_pretrained(shipped_checkpoint(task.checkpoint_task or task_name, k))
                for k in ("radp", "dp")}
    out = {"preset": a.preset, "threads": a.threads, "compile": a.compile, "gradient": a.gradient, "period_ms": 12.5,
           "results": {}}
    for name in a.methods:
        m = Method(name)
        setting = settings[m.checkpoint]()
        if a.compile and m.checkpoint == "radp":
            setting = replace(setting, sampler=replace(setting.sampler, compile=True))
        if a.gradient is not None and m.checkpoint == "radp":
            setting = replace(setting, sampler=replace(setting.sampler, gradient=a.gradient))
        for obstacle in obstacles:
            rows = [measure_latency(task, m, policies[m.checkpoint], a.seed + r, obstacle, setting, RunConfig(),
                                    warmup=a.warmup, calls=a.calls) for r in range(a.rounds)]
            out["results"][f"{name}/{obstacle}"] = [{"ms": ms, "d": d} for ms, d in rows]
            print(f"{name:<15}{obstacle:<11}" + "  ".join(f"{ms:7.1f} ms d={d}" for ms, d in rows), flush=True)
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
