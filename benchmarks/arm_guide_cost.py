"""Cost per control tick of arm-aware guidance on the reach task (issue #10): the environment's linearisation of
the arm (MuJoCo Jacobians of K arm spheres) and the ArmRepel cost + gradient through LinearizedArm.

    python benchmarks/arm_guide_cost.py [--batch 1 50] [--ticks 200] [--threads 1] [--arm-spheres fitted]
        [--arm-min-gain 0.5]

Prints JSON: per batch size, milliseconds per tick (median and p95) of ``arm_linearization`` for the whole batch,
of ``SceneGuide.update`` with the arm term, of the guide's cost and its gradient w.r.t. a (B, 16, 3) plan, and
of the safety filter (``AvoidConfig(shield=ShieldConfig())``, tcp + arm spheres) on a (B, 3) command, both for a
command that passes (the common case) and for one it has to project (aimed at the nearest sphere's centre).
Run it alone (no other job on the machine).
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

import numpy as np
import torch

from radp_bench.guides import GuideSpec, SceneGuide
from radp_bench.task import get_task
from radp_guide import ArmConfig, AvoidConfig, ShieldConfig


def _stats(xs):
    return {"median_ms": float(np.median(xs)), "p95_ms": float(np.percentile(xs, 95))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 50])
    ap.add_argument("--ticks", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--arm-spheres", choices=["enclosing", "fitted"], default="enclosing",
                    help="the arm's spheres (ArmConfig.spheres)")
    ap.add_argument("--arm-min-gain", type=float, default=0.0,
                    help="ArmConfig.min_gain and ShieldConfig.min_gain (0: off)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    warnings.simplefilter("ignore")
    task = get_task("reach-v3")
    out = {"threads": args.threads, "arm_spheres": args.arm_spheres, "arm_min_gain": args.arm_min_gain, "results": {}}
    for B in args.batch:
        envs = [task.make_env("scene") for _ in range(B)]
        obs = np.stack([e.reset(seed=i)[0] for i, e in enumerate(envs)])
        spec = GuideSpec(avoid=AvoidConfig(arm=ArmConfig(spheres=args.arm_spheres, min_gain=args.arm_min_gain),
                                           shield=ShieldConfig(min_gain=args.arm_min_gain)))

        def arms(envs=envs):
            return [e.arm_linearization(spheres=args.arm_spheres) for e in envs]

        guide = SceneGuide(spec, task, [e.scene() for e in envs], envs[0].dt, envs[0].max_speed,
                           level_weight=lambda lv: torch.ones(lv.shape), arms=arms)
        lin, upd, cost, keep, cut = [], [], [], [], []
        plan = torch.as_tensor(obs[:, None, :3], dtype=torch.float32).repeat(1, 16, 1)
        levels = torch.ones(B, 16, dtype=torch.long)
        for _ in range(args.ticks):
            t0 = time.perf_counter()
            arms()
            lin.append((time.perf_counter() - t0) * 1e3)
            t0 = time.perf_counter()
            guide.update([e.scene() for e in envs], obs)
            upd.append((time.perf_counter() - t0) * 1e3)
            x = (plan + 0.01 * torch.randn_like(plan)).requires_grad_(True)
            t0 = time.perf_counter()
            (g,) = torch.autograd.grad(guide.term(x, levels).sum(), x)
            cost.append((time.perf_counter() - t0) * 1e3)
            ee = torch.as_tensor(obs[:, :3], dtype=torch.float32)
            t0 = time.perf_counter()
            guide.shield(ee.clone())  # stay: safe where nothing moves into the arm
            keep.append((time.perf_counter() - t0) * 1e3)
            into = torch.as_tensor(np.stack([e.scene().centers[0] for e in envs]), dtype=torch.float32)
            t0 = time.perf_counter()
            guide.shield(into)
            cut.append((time.perf_counter() - t0) * 1e3)
        K = len(envs[0].arm_linearization(spheres=args.arm_spheres).radii)
        out["results"][str(B)] = {"arm_spheres": K, "spheres_max": guide.M, "arm_linearization": _stats(lin),
                                  "scene_guide_update": _stats(upd), "guide_cost_and_grad": _stats(cost),
                                  "shield_pass": _stats(keep), "shield_project": _stats(cut),
                                  "shield_projected_commands": guide.shield.filtered}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
