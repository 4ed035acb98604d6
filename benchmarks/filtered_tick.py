"""The control loop's safety layer at batch 1: what one filtered control tick costs, on the latest measurement.

    python benchmarks/filtered_tick.py --ticks 2000 --threads 2 [--json OUT]

Per tick, on the Sawyer's scene distribution (scene-v2, the published filter: tcp + 84 fitted arm spheres, gamma
0.15, smoothing 0.92, min gain 0.5): the arm model refreshed from the simulator (``env.arm_linearization``: the
spheres and their gains w.r.t. the tcp) and written into the filter's slots with the tick's spheres, then the
filter on the command about to execute (:class:`radp_bench.guides.ShieldGuard`, the guard the control loop calls).
The command is the expert's next target pushed 1 cm towards the nearest sphere, so the filter both passes and
projects. Prints median / p99 / max ms of the refresh, the filter and their sum. Run it alone on the machine.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from radp_bench.envs.reach_obstacle import expert_target
from radp_bench.guides import ShieldGuard
from radp_bench.presets import radp_scene
from radp_bench.task import get_task
from radp_guide.scene import arm_slots, sphere_slots


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ticks", type=int, default=2000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=70000)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    task = get_task("reach-v3")
    env = task.make_env("scene-v2")
    env.arm_info = False
    spec = radp_scene().guide
    seed = a.seed
    obs, _ = env.reset(seed=seed)
    guide = task.guide(spec, [env], lambda lv: torch.ones(lv.shape))
    guard = ShieldGuard(guide.shield, task)
    sph = guide.shield.spheres
    arm_map = guide.shield.bodies[0]
    refresh, filt, total, changed = [], [], [], 0
    for _ in range(a.ticks):
        target = expert_target(obs)
        scene = env.scene()
        if len(scene):  # 1 cm towards the nearest sphere
            c = scene.centers[np.argmin(np.linalg.norm(scene.centers - obs[:3], axis=1))]
            target = target + 0.01 * (c - obs[:3]) / max(np.linalg.norm(c - obs[:3]), 1e-9)
        t0 = time.perf_counter()
        arm = env.arm_linearization(spheres=spec.avoid.arm.spheres)
        data = arm_slots([arm])
        arm_map.set(**data)
        sph.set(**sphere_slots([scene], guide.M))
        t1 = time.perf_counter()
        a_out = guard(np.asarray(target, dtype=np.float64)[None], obs[None])
        t2 = time.perf_counter()
        refresh.append(t1 - t0)
        filt.append(t2 - t1)
        total.append(t2 - t0)
        changed += int(guide.shield.last_changed.any())
        obs, _, term, trunc, _ = env.step(a_out[0])
        if term or trunc:
            seed += 1
            obs, _ = env.reset(seed=seed)
            guide = task.guide(spec, [env], lambda lv: torch.ones(lv.shape))
            guard = ShieldGuard(guide.shield, task)
            sph, arm_map = guide.shield.spheres, guide.shield.bodies[0]

    def stats(xs):
        ms = 1e3 * np.asarray(xs)
        return {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)), "max": float(ms.max())}

    res = {"ticks": a.ticks, "threads": a.threads, "episodes": seed - a.seed + 1, "ticks_projected": changed,
           "refresh_ms": stats(refresh), "filter_ms": stats(filt), "filtered_tick_ms": stats(total)}
    print(json.dumps(res, indent=1))
    if a.json is not None:
        a.json.write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
