"""The schedule of the MetaWorld Table I subset (issue #14): collect, train, evaluate periodically; resumable.

For every task of :data:`TABLE` (three per difficulty group of Seo et al. 2022, as the 3D Diffusion Policy paper
lists the groups: :data:`GROUPS`) and both methods (RA-DP and DP, the same network and budget):

1. ``radp collect --task mw-<name> --n-episodes 10`` (MetaWorld's scripted expert, ``--episode-len`` steps each);
2. ``radp train`` with ``--snapshot-every`` (the EMA policy kept every ``steps / evals`` steps), resumed from its
   training state when a previous session stopped it;
3. every snapshot evaluated on ``--episodes`` seeded episodes (test seeds from 10000, obstacle-free, unguided):
   success per snapshot, the mean of the best five (the paper's protocol) and the final snapshot's, in
   ``docs/data/metaworld/<name>_<method>.json``, written as each run finishes.

Everything already on disk is skipped (demonstrations, finished trainings, evaluated runs), so the script can be
rerun until the table is complete.

Usage::

    python benchmarks/metaworld_table.py --steps 3000 --evals 10 --episodes 50 --threads 2
    python benchmarks/metaworld_table.py --tasks button-press-v3 --steps 20 --evals 2 --episodes 2   # a smoke run
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from radp_bench.evaluate import RunConfig, run_episodes, summarize
from radp_core import Policy

#: MetaWorld's 50 tasks by difficulty (Seo et al. 2022, as listed by Ze et al. 2024, 3D Diffusion Policy)
GROUPS = {
    "medium": ["basketball", "bin-picking", "box-close", "coffee-pull", "coffee-push", "hammer", "peg-insert-side",
               "push-wall", "soccer", "sweep", "sweep-into"],
    "hard": ["assembly", "hand-insert", "pick-out-of-hole", "pick-place", "push", "push-back"],
    "very hard": ["shelf-place", "disassemble", "stick-pull", "stick-push", "pick-place-wall"],
}  # "easy": the other 28
#: the subset of Table I run here: three tasks per group
TABLE = {"easy": ["button-press-v3", "drawer-open-v3", "reach-v3"],
         "medium": ["basketball-v3", "hammer-v3", "sweep-into-v3"],
         "hard": ["assembly-v3", "pick-place-v3", "push-v3"],
         "very hard": ["shelf-place-v3", "stick-pull-v3", "disassemble-v3"]}


def _radp(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "radp_bench.cli", *args], check=True)


def run_one(name: str, method: str, a: argparse.Namespace) -> dict:
    out_json = a.data_out / f"{name}_{method}.json"
    if out_json.exists():
        print(f"[skip] {out_json} exists", flush=True)
        return json.loads(out_json.read_text())
    work = a.runs / name
    demos = work / "demos.zarr"
    if not demos.exists():
        _radp("collect", "--task", f"mw-{name}", "--out", str(demos), "--n-episodes", str(a.demos),
              "--episode-len", str(a.episode_len), "--seed", "0")
    run = work / method
    every = max(a.steps // a.evals, 1)
    final = run / "snapshots" / f"step_{a.steps:06d}"
    if not final.exists():
        resume = ["--resume"] if (run / "train_state" / "state.safetensors").is_file() else []
        _radp("train", "--task", f"mw-{name}", "--data", str(demos), "--method", method, "--out", str(run),
              "--steps", str(a.steps), "--snapshot-every", str(every), "--threads", str(a.threads), *resume)
    seeds = list(range(10_000, 10_000 + a.episodes))
    evals = []
    for snap in sorted((run / "snapshots").iterdir()):
        policy = Policy.from_pretrained(snap)
        s = summarize(run_episodes("radp-unguided" if method == "radp" else "dp", policy, seeds,
                                   RunConfig(batch=min(a.episodes, 25), reference=False, arm_check=False),
                                   task=f"mw-{name}"))
        evals.append({"step": int(snap.name.split("_")[1]), "success": s["success"], "ci95": s["success_ci95"]})
        print(f"[eval] {name} {method} {snap.name}: {s['success']:.2f}", flush=True)
    top5 = sorted((e["success"] for e in evals), reverse=True)[:5]
    res = {"task": name, "method": method, "demos": a.demos, "steps": a.steps, "episodes": a.episodes,
           "evals": evals, "top5_mean": float(np.mean(top5)), "final": evals[-1]["success"]}
    a.data_out.mkdir(parents=True, exist_ok=True)
    out_json.write_text(json.dumps(res, indent=1) + "\n")
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", nargs="+", default=[t for ts in TABLE.values() for t in ts])
    ap.add_argument("--methods", nargs="+", default=["radp", "dp"], choices=["radp", "dp"])
    ap.add_argument("--demos", type=int, default=10)
    ap.add_argument("--episode-len", type=int, default=200)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--evals", type=int, default=10, help="periodic evaluations per run")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=Path, default=Path("runs/metaworld"))
    ap.add_argument("--data-out", type=Path, default=Path("docs/data/metaworld"))
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    for name in a.tasks:
        for method in a.methods:
            r = run_one(name, method, a)
            print(f"[done] {name} {method}: top-5 mean {r['top5_mean']:.2f}, final {r['final']:.2f}", flush=True)


if __name__ == "__main__":
    main()
