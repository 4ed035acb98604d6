"""MetaWorld's own wall, perceived from depth (issue #30, item 4): policies trained without it, guided around it.

The task is MetaWorld's ``reach-wall-v3``: reach a goal behind a wall. The policies are trained on the wall-free
``reach-v3`` only (``radp collect --task mw-reach-v3``, ``radp train --task mw-reach-v3``). The wall is never
given to them. Two depth cameras of the scene (``corner``, ``corner2``; :class:`radp_bench.perception.DepthSensor`,
ray casting) see it each tick. The cloud is segmented by geom id (ground truth, standing in for the paper's
Grounded-SAM), the robot's and the table's points are removed, and the cloud is downsampled. It feeds
``RepelPoints(...).through(IntegrateDeltas(action_scale))``: MetaWorld's actions are position deltas, so the guide
charges the positions a plan reaches from the measured tcp.

Methods: ``radp`` (guided from depth), ``radp-unguided``, ``guided-dp`` (guided from depth at every DDIM step),
``dp`` (unguided), ``expert`` (MetaWorld's scripted reach-wall policy, which knows the wall: the reference).
Per episode: MetaWorld's success within 500 steps, and the steps with a contact between any robot geom and the
wall (MuJoCo's contacts, counted exactly). The wall is physical: it collides.

Usage::

    MUJOCO_GL=osmesa python benchmarks/wall_from_depth.py --radp runs/mw-reach-v3-radp/policy \\
        --dp runs/mw-reach-v3-dp/policy --seeds 0 30 --etas 0.25 0.5 1.0 --json docs/data/perception30/val.json
    MUJOCO_GL=osmesa python benchmarks/wall_from_depth.py ... --seeds 10000 50 --etas 0.5 --json .../test.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from radp_bench.envs.mujoco_shapes import in_contact
from radp_bench.metrics import wilson
from radp_bench.perception import DepthConfig, DepthSensor, padded
from radp_bench.task import get_task
from radp_core import Policy, SamplerConfig, make_sampler
from radp_core.history import ObservationLimits
from radp_guide import GuidanceStepConfig, IntegrateDeltas, RepelPoints


def episode(task, env, seed: int, method: str, policy, cfg: argparse.Namespace, eta: float) -> dict:
    obs, _ = env.reset(seed=seed)
    m, d = env._mw.model, env._mw.data
    sensor = DepthSensor(m, d, DepthConfig(width=cfg.width, height=cfg.height, budget=cfg.budget))
    wall = np.array([m.body(int(m.geom_bodyid[g])).name == "wall" for g in range(m.ngeom)])
    guided = method in ("radp", "guided-dp")
    sampler = term = delta = None
    if method != "expert":
        if guided:
            delta = IntegrateDeltas(float(env._mw.action_scale), in_dim=4, current=torch.tensor(obs[:3]))
            term = RepelPoints(torch.zeros(1, cfg.budget, 3), torch.zeros(1, cfg.budget, dtype=torch.bool),
                               radius=cfg.radius, margin=cfg.margin).through(delta)
        name = {"radp": "radp", "radp-unguided": "radp", "guided-dp": "guided-dp", "dp": "dp"}[method]
        sampler = make_sampler(name, policy, guide=term,
                               config=SamplerConfig(step=GuidanceStepConfig(eta=eta)),
                               obs_limits=ObservationLimits(error=float("inf")))
        sampler.reset(torch.tensor(obs[None], dtype=torch.float32))
    contacts, success, steps, path, points, tick = 0, False, 0, 0.0, [], []
    last = obs[:3].copy()
    for t in range(env.max_episode_steps):
        t0 = time.perf_counter()
        if method == "expert":
            action = task.expert(obs[None])[0]
        else:
            if guided:
                cloud = sensor.read()
                pts, valid = padded([cloud.points], cfg.budget)
                term.update(obstacle_points=torch.as_tensor(pts, dtype=torch.float32),
                            obstacle_valid=torch.as_tensor(valid))
                delta.set_state(torch.tensor(obs[:3], dtype=torch.float32))
                points.append(len(cloud.points))
            action = sampler.step(torch.tensor(obs[None], dtype=torch.float32))[0].numpy()
        tick.append((time.perf_counter() - t0) * 1e3)
        obs, _, term_, trunc, info = env.step(action)
        steps = t + 1
        contacts += int(in_contact(d, sensor.robot_geom, wall))
        path += float(np.linalg.norm(obs[:3] - last))
        last = obs[:3].copy()
        if info["success"]:
            success = True
        if term_ or trunc:
            break
    return {"seed": seed, "success": success, "wall_contact_steps": contacts, "steps": steps, "path_m": path,
            "points_median": float(np.median(points)) if points else 0.0, "tick_ms_median": float(np.median(tick))}


def summary(rows: list[dict]) -> dict:
    n = len(rows)
    k = sum(r["success"] for r in rows)
    free = sum(r["wall_contact_steps"] == 0 for r in rows)
    strict = sum(r["success"] and r["wall_contact_steps"] == 0 for r in rows)
    return {"episodes": n, "success": k / n, "success_ci95": list(wilson(k, n)),
            "no_wall_contact": free / n, "no_wall_contact_ci95": list(wilson(free, n)),
            "success_without_contact": strict / n, "success_without_contact_ci95": list(wilson(strict, n)),
            "mean_wall_contact_steps": float(np.mean([r["wall_contact_steps"] for r in rows])),
            "mean_path_m": float(np.mean([r["path_m"] for r in rows])),
            "mean_steps": float(np.mean([r["steps"] for r in rows])),
            "tick_ms_median": float(np.median([r["tick_ms_median"] for r in rows]))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--radp", type=Path, default=None, help="an RA-DP checkpoint trained on mw-reach-v3")
    ap.add_argument("--dp", type=Path, default=None, help="a DP checkpoint trained on mw-reach-v3")
    ap.add_argument("--methods", nargs="+", default=["radp", "radp-unguided", "guided-dp", "dp", "expert"])
    ap.add_argument("--seeds", nargs=2, type=int, default=[0, 30], metavar=("FIRST", "N"))
    ap.add_argument("--etas", nargs="+", type=float, default=[0.5])
    ap.add_argument("--margin", type=float, default=0.05)
    ap.add_argument("--radius", type=float, default=0.01)
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--height", type=int, default=48)
    ap.add_argument("--budget", type=int, default=256)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    task = get_task("mw-reach-wall-v3")
    env = task.make_env("none")
    policies = {"radp": Policy.from_pretrained(a.radp) if a.radp else None,
                "dp": Policy.from_pretrained(a.dp) if a.dp else None}
    seeds = list(range(a.seeds[0], a.seeds[0] + a.seeds[1]))
    results, episodes = {}, {}
    for method in a.methods:
        policy = policies["dp" if method in ("guided-dp", "dp") else "radp"]
        if method != "expert" and policy is None:
            continue
        for eta in (a.etas if method in ("radp", "guided-dp") else [None]):
            key = method if eta is None else f"{method}/eta{eta:g}"
            t0 = time.perf_counter()
            rows = [episode(task, env, s, method, policy, a, eta or 0.0) for s in seeds]
            results[key] = summary(rows) | {"seconds": time.perf_counter() - t0}
            episodes[key] = rows
            r = results[key]
            print(f"{key:22s} success {r['success']:.2f}  no wall contact {r['no_wall_contact']:.2f}  both "
                  f"{r['success_without_contact']:.2f}  path {r['mean_path_m']:.3f} m  tick {r['tick_ms_median']:.1f} "
                  f"ms  ({r['seconds']:.0f} s)", flush=True)
    out = {"task": "mw-reach-wall-v3", "trained_on": "mw-reach-v3", "seeds": [seeds[0], seeds[-1]],
           "checkpoints": {"radp": str(a.radp), "dp": str(a.dp)},
           "sensor": {"cameras": ["corner", "corner2"], "width": a.width, "height": a.height, "budget": a.budget,
                      "backend": "raycast"}, "margin": a.margin, "radius": a.radius,
           "results": results, "episodes": episodes}
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(out, indent=1) + "\n")
        print(f"wrote {a.json}")


if __name__ == "__main__":
    main()
