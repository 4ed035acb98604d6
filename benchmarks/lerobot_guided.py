"""radp's guidance on a LeRobot DiffusionPolicy, no retraining (issue #32): strict success with and without it.

The policy is a LeRobot 0.4.4 ``DiffusionPolicy`` trained by ``lerobot-train`` on radp's reach demonstrations
exported as a LeRobotDataset v3 (obstacle-free). :func:`radp_bench.lerobot_data.lerobot_policy` wraps it as a radp
policy (:mod:`radp_core.lerobot`), and ``radp_bench.methods.run_episodes`` runs it exactly as ``radp eval`` runs a
DP checkpoint:

- ``dp``: the LeRobot network, unguided (DDIM over its 16-step horizon, 8 actions per plan);
- ``guided-dp``: the same network guided at every DDIM step by the published Guided-DP setting
  (:func:`radp_bench.presets.guided_dp_scene`: the headline avoidance, tuned for radp's own DP, not for this
  policy), its safety filter on every executed command included;
- ``guided-dp-noshield``: the same guide without the safety filter, so what guidance alone
  does to the LeRobot network's plans.

Run in the LeRobot venv with radp installed (``benchmarks/lerobot_venv.sh``, then ``pip install -e .`` there)::

    .venv-lerobot/bin/lerobot-train --dataset.repo_id=radp/reach-v3 --dataset.root=data/reach-v3-lerobot ...
    MUJOCO_GL=osmesa .venv-lerobot/bin/python benchmarks/lerobot_guided.py \\
        --policy runs/lerobot-dp-reach/checkpoints/last/pretrained_model --obstacles none static-v2 \\
        --episodes 100 --seed 70000 --json docs/data/lerobot32/guided.json

``--latency D`` runs the real-time protocol (every call takes D control periods while the world runs on).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import torch

from radp_bench.lerobot_data import lerobot_policy
from radp_bench.methods import RunConfig, run_episodes
from radp_bench.metrics import summarize
from radp_bench.presets import guided_dp_scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", type=Path, required=True, help="the LeRobot pretrained_model folder")
    ap.add_argument("--obstacles", nargs="+", default=["none", "static-v2"])
    ap.add_argument("--methods", nargs="+", default=["dp", "guided-dp", "guided-dp-noshield"],
                    choices=["dp", "guided-dp", "guided-dp-noshield"])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=70000)
    ap.add_argument("--batch", type=int, default=50)
    ap.add_argument("--latency", type=int, default=None)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    policy = lerobot_policy(a.policy, "reach-v3")
    setting = guided_dp_scene()
    noshield = replace(setting, guide=replace(setting.guide, avoid=replace(setting.guide.avoid, shield=None)))
    run = RunConfig(batch=a.batch, latency=a.latency)
    seeds = list(range(a.seed, a.seed + a.episodes))
    results = {}
    for obstacle in a.obstacles:
        for method in a.methods:
            if obstacle == "none" and method != "dp" and "dp" in a.methods:
                continue  # without obstacles nothing is guided: the same episodes as dp
            t0 = time.perf_counter()
            m, cfg = ("guided-dp", noshield) if method == "guided-dp-noshield" else (method, setting)
            rs = run_episodes(m, policy, seeds, obstacle, setting=cfg, run=run, task="reach-v3")
            s = summarize(rs)
            s["seconds"] = time.perf_counter() - t0
            results[f"{method}/{obstacle}"] = s
            print(f"{method:18s} {obstacle:12s} success {s['success']:.2f}  strict {s['strict_success']:.2f} "
                  f"[{s['strict_success_ci95'][0]:.2f}, {s['strict_success_ci95'][1]:.2f}]  ({s['seconds']:.0f} s)",
                  flush=True)
            write(a, results)  # after every cell: an interrupted run keeps what it finished


def write(a: argparse.Namespace, results: dict) -> None:
    out = {"policy": str(a.policy), "lerobot_config": json.loads((a.policy / "config.json").read_text()),
           "setting": "radp_bench.presets.guided_dp_scene (guided-dp-noshield: its avoid.shield = None)",
           "seeds": [a.seed, a.seed + a.episodes - 1], "latency": a.latency, "results": results}
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(out, indent=2, default=float) + "\n")
        print(f"wrote {a.json}", flush=True)

if __name__ == "__main__":
    main()
