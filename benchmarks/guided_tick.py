"""Batch-1 latency of the guided control tick per task, measured in one run (the figures docs/performance.md
quotes side by side).

For each task: its shipped RA-DP and DP checkpoints, one environment of an obstacle kind reset with a seed, and
the guide ``radp eval`` builds for it (:meth:`radp_bench.task.Task.guide`) with the settings of its
docs/notebook.md runs: the Cartesian scene guide with the whole-arm term for ``reach-v3`` (gradient through the
network); ``JointCollision`` through forward kinematics + per-joint speed limits + joint limits for
``franka-reach`` (gradient w.r.t. the predicted clean actions, ``x0``). Timed, interleaved in rounds after
warm-up: the guide's slot update from the scene, the unguided and the guided RA-DP tick (``QueueSampler.step``),
the Guided-DP replan (H guided DDIM steps), and one environment step. Median and p95 in ms.

Usage::

    python benchmarks/guided_tick.py --threads 2 --json runs/guided_tick.json
    python benchmarks/guided_tick.py --tasks reach-v3+headline --compile --threads 2   # + the compiled tick
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from _timing import median_p95, timer

from radp_bench.guides import GuideSpec
from radp_bench.presets import radp_scene, radp_scene_realtime
from radp_bench.task import get_task
from radp_core import DiffusionPolicySampler, Policy, QueueSampler
from radp_guide import ArmConfig, AvoidConfig, GuidanceStepConfig, JointConfig

#: task (``+variant``: another guide for it) -> (RA-DP checkpoint, DP checkpoint, obstacle kind, guide spec and
#: gradient mode of its docs/notebook.md runs)
SETUPS = {
    "reach-v3": ("checkpoints/reach-v3-radp", "checkpoints/reach-v3-dp", "scene",
                 GuideSpec(avoid=AvoidConfig(arm=ArmConfig(weight=3.0))), "network"),
    "franka-reach": ("checkpoints/franka-reach-radp", "checkpoints/franka-reach-dp", "moving",
                     GuideSpec(avoid=None, joint=JointConfig(margin=0.03, swept=6, lead=8), level_weight="none"), "x0"),
    # the same guide with the servo-predicted configurations charged as well (--joint-servo add)
    "franka-reach+servo": ("checkpoints/franka-reach-radp", "checkpoints/franka-reach-dp", "moving",
                           GuideSpec(avoid=None, joint=JointConfig(margin=0.03, swept=6, lead=8, servo="add"),
                                     level_weight="none"), "x0"),
    # the headline scene guide (radp_bench.presets.radp_scene: lanes, line of sight, fitted arm, filter)
    "reach-v3+headline": ("checkpoints/reach-v3-radp", "checkpoints/reach-v3-dp", "scene-v2",
                          radp_scene().guide, "network"),
    # the same guide with the real-time setting's gradient w.r.t. the predicted clean actions (radp_scene_realtime)
    "reach-v3+realtime": ("checkpoints/reach-v3-radp", "checkpoints/reach-v3-dp", "scene-v2",
                          radp_scene_realtime().guide, radp_scene_realtime().sampler.gradient),
}



def _measures(task_name: str, seed: int, compiled: bool = False) -> dict:
    radp_ckpt, dp_ckpt, kind, spec, gradient = SETUPS[task_name]
    task = get_task(task_name.split("+")[0])
    radp, dp = Policy.from_pretrained(radp_ckpt), Policy.from_pretrained(dp_ckpt)
    for p in (radp, dp):
        p.requires_grad_(False)
    env = task.make_env(kind)
    obs_np, _ = env.reset(seed=seed)
    obs = torch.tensor(obs_np, dtype=torch.float32).unsqueeze(0)
    guide = task.guide(spec, [env], radp.noise.signal_rate)
    guide_dp = task.guide(spec, [env], dp.noise.signal_rate)
    step = GuidanceStepConfig(eta=1.0)
    q = QueueSampler(radp, seed=0)
    qg = QueueSampler(radp, guide=guide.term, step=step, seed=0, gradient=gradient)
    dpg = DiffusionPolicySampler(dp, guide=guide_dp.term, step=step, seed=0, gradient=gradient)
    samplers = [q, qg, dpg]
    if compiled:  # the guided tick as compiled graphs (QueueSampler(compile=True): network, guide, gradient, step)
        qc = QueueSampler(radp, guide=guide.term, step=step, seed=0, gradient=gradient, compile=True)
        samplers.append(qc)
    for s in samplers:
        s.reset(obs)
    hold = np.asarray(q.step(obs)[0].numpy(), dtype=np.float64)  # a real command of the policy, held

    def env_step():
        nonlocal obs_np
        obs_np, _, term, trunc, _ = env.step(hold)
        if term or trunc:
            obs_np, _ = env.reset(seed=seed)
    def update_and_tick(sampler):
        guide.update([env.scene()], obs_np[None])
        return sampler.step(obs)

    out = {
        "guide_update_ms": lambda: guide.update([env.scene()], obs_np[None]),
        "radp_tick_ms": lambda: q.step(obs),
        "radp_guided_tick_ms": lambda: qg.step(obs),
        "update_and_guided_tick_ms": lambda: update_and_tick(qg),
        "guided_dp_replan_ms": dpg.plan,
        "env_step_ms": env_step,
    }
    if compiled:
        out["radp_guided_compiled_tick_ms"] = lambda: qc.step(obs)
        out["update_and_compiled_tick_ms"] = lambda: update_and_tick(qc)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", nargs="+", default=list(SETUPS), choices=list(SETUPS))
    ap.add_argument("--ticks", type=int, default=200, help="timed calls per measurement and round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--seed", type=int, default=10000)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--compile", action="store_true", help="also time QueueSampler(compile=True)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    measures = {t: _measures(t, args.seed, args.compile) for t in args.tasks}
    samples = {t: {k: [] for k in m} for t, m in measures.items()}
    for m in measures.values():
        for fn in m.values():
            timer(fn, args.warmup)
    for _ in range(args.rounds):
        for t, m in measures.items():
            for k, fn in m.items():
                samples[t][k] += timer(fn, max(args.ticks // 16, 5) if "replan" in k else args.ticks)
    out = {"threads": torch.get_num_threads(), "batch": 1, "tasks": {}}
    print(f"{'task':<20}{'measure':<22}{'median ms':>10}{'p95 ms':>9}")
    for t, ks in samples.items():
        res = out["tasks"][t] = median_p95(ks)
        for k in ks:
            print(f"{t:<20}{k:<22}{res[k]:>10.2f}{res[k.replace('_ms', '_p95_ms')]:>9.2f}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
