"""Cost per tick of perceiving obstacles from depth (issue #30): sensing, segmentation, downsampling, guide update.

On MetaWorld's ``reach-wall-v3`` (its own wall, two of its cameras), for each backend (``raycast``:
``mujoco.mj_multiRay``, also with geom group 1, the robot's meshes and the table, see-through, and then with the rays
culled to the wall's bounding sphere, ``DepthConfig.cull``; ``render``: osmesa depth + segmentation) and resolution,
one tick is: the depth images of
both cameras, the segmentation by geom id, the robot's and the table's points removed, the voxel grid and
farthest-point sampling to the budget, and the update of a ``RepelPoints`` term with one guided cost and gradient
on a (1, 16, 3) plan (what the guide does with the cloud each tick). Median and p99 over ``--ticks`` ticks, each
after an env step (the arm moves). The target is <= 3 ms per tick at batch 1.

With ``--scene`` it times the perceived scene guide instead: the reach task's ``scene-v2`` spheres (MuJoCo bodies)
seen by the default :class:`~radp_bench.perception.PerceptionConfig` (two cameras, 64 x 48 rays, robot and table
see-through, 2 cm voxels, 96 points, each a 2 cm sphere, velocities from the clouds), and one tick is the cloud read
plus the published RA-DP guide's update (every slot of the repulsion, line of sight, arm term and safety filter,
:meth:`radp_bench.guides.SceneGuide.update`), at batch 1.

With ``--pick`` it times the grasp-and-lift guide (``mw-pick-place-obstacles``, the ``pick-place`` preset): its
cloud read and its slot update, batch 1, while the expert carries the puck past a static obstacle.

Usage::

    MUJOCO_GL=osmesa python benchmarks/perception_cost.py --ticks 100 --json docs/data/perception30/cost.json
    MUJOCO_GL=osmesa python benchmarks/perception_cost.py --scene --json docs/data/perception30/scene_cost.json
    MUJOCO_GL=osmesa python benchmarks/perception_cost.py --scene --coarse 2   # DepthConfig.coarse, and what it misses
    MUJOCO_GL=osmesa python benchmarks/perception_cost.py --pick --ticks 400 --seeds 4 --json pick_cost.json
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from _timing import report

from radp_bench.perception import DepthConfig, DepthSensor, padded
from radp_bench.task import get_task
from radp_guide.shapes import RepelPoints


def scene_guide(a: argparse.Namespace) -> None:
    """The perceived scene guide's tick at batch 1 (module docstring)."""
    from dataclasses import replace

    from radp_bench.perception import PerceptionConfig
    from radp_bench.presets import radp_scene
    from radp_core import Policy

    task = get_task("reach-v3")
    policy = Policy.from_pretrained("checkpoints/reach-v3-radp")
    config = PerceptionConfig()
    config = replace(config, depth=replace(config.depth, coarse=a.coarse, cull=not a.no_cull))
    spec = replace(radp_scene().guide, perception=config)
    sense, update, total, counts, rays, lost = [], [], [], [], [], []
    for seed in range(a.seeds):
        env = task.make_env("scene-v2", terminate_on_success=False)
        obs, _ = env.reset(seed=seed)
        guide = task.guide(spec, [env], policy.noise.signal_rate)
        perceive, guide.perceive = guide.perceive, None  # timed apart: the read, then the update with it
        sensor = perceive.sensors[0]
        # with --coarse: every pixel's read of the same scene, untimed, to count the points coarse blocks miss
        full = DepthSensor(sensor.model, sensor.data, replace(sensor.config, coarse=1)) if a.coarse > 1 else None
        for t in range(a.ticks // a.seeds + 5):
            obs, *_ = env.step(task.expert(obs[None])[0])
            t0 = time.perf_counter()
            scenes = perceive()
            t1 = time.perf_counter()
            guide.update(scenes, obs[None])
            t2 = time.perf_counter()
            if t >= 5:
                sense.append((t1 - t0) * 1e3)
                update.append((t2 - t1) * 1e3)
                total.append((t2 - t0) * 1e3)
                counts.append(len(scenes[0]))
                rays.append(sensor.last_rays)
                if full is not None:
                    lost.append(len(full.read().points) - len(scenes[0]))
        perceive.close()
    out = {"task": "reach-v3", "obstacle": "scene-v2", "threads": a.threads, "ticks": len(total),
           "perception": {"cameras": list(config.depth.cameras), "size": f"{config.depth.width}x{config.depth.height}",
                          "budget": config.depth.budget, "voxel": config.depth.voxel,
                          "skip_groups": list(config.depth.skip_groups), "point_radius": config.point_radius,
                          "coarse": config.depth.coarse, "cull": config.depth.cull},
           "sense_ms_median": float(np.median(sense)), "sense_ms_p99": float(np.percentile(sense, 99)),
           "update_ms_median": float(np.median(update)), "update_ms_p99": float(np.percentile(update, 99)),
           "tick_ms_median": float(np.median(total)), "tick_ms_p99": float(np.percentile(total, 99)),
           "points_median": float(np.median(counts)), "rays_median": float(np.median(rays))}
    if lost:  # against every pixel's read: ticks with fewer points, and the points missed per tick
        out["ticks_with_points_missed"] = int(np.count_nonzero(lost))
        out["points_missed_mean"] = float(np.mean(lost))
        out["points_mean_full"] = float(np.mean(np.asarray(counts) + np.asarray(lost)))
    print(f"perceived scene guide, batch 1: read {out['sense_ms_median']:.2f} ms (p99 {out['sense_ms_p99']:.2f}), "
          f"guide update {out['update_ms_median']:.2f} ms (p99 {out['update_ms_p99']:.2f}), "
          f"tick {out['tick_ms_median']:.2f} ms (p99 {out['tick_ms_p99']:.2f}), {out['points_median']:.0f} points, "
          f"{out['rays_median']:.0f} rays")
    report(out, a.json)


class _Timed:
    """A guide's cloud read, timed: each call's seconds in ``spent``."""

    def __init__(self, inner):
        self.inner, self.M, self.spent = inner, inner.M, 0.0

    def __call__(self):
        t = time.perf_counter()
        out = self.inner()
        self.spent = time.perf_counter() - t
        return out


def pick_guide(a: argparse.Namespace) -> None:
    """The grasp-and-lift guide's tick at batch 1: its cloud read (two cameras, 96 x 72 rays culled to the
    obstacles, 1.5 cm voxels, 64 points, velocities) and its slot update (``DeltaPointGuide.update``: the 10 body
    points' repulsion, the grasp zone and anchor, the safety filter's spheres), while the expert moves."""
    from radp_bench.presets import radp_pick
    from radp_core import Policy

    task = get_task("mw-pick-place-obstacles")
    policy = Policy.from_pretrained("checkpoints/mw-pick-place-obstacles-radp")
    spec = radp_pick().guide
    sense, total, counts, rays = [], [], [], []
    for seed in range(a.seeds):
        env = task.make_env("static", terminate_on_success=False)
        obs, _ = env.reset(seed=seed)
        guide = task.guide(spec, [env], policy.noise.signal_rate)
        read = guide.perceive
        guide.perceive = timed = _Timed(read)
        for t in range(a.ticks // a.seeds + 5):
            obs, *_ = env.step(task.expert(obs[None])[0])
            t0 = time.perf_counter()
            guide.update(None, obs[None])
            t1 = time.perf_counter()
            if t >= 5:
                sense.append(timed.spent * 1e3)
                total.append((t1 - t0) * 1e3)
                counts.append(int(guide.repel.obstacle_valid.sum()))
                rays.append(read.sensors[0].last_rays)
        read.close()
    update = np.asarray(total) - np.asarray(sense)
    out = {"task": "mw-pick-place-obstacles", "obstacle": "static", "threads": a.threads, "ticks": len(total),
           "sense_ms_median": float(np.median(sense)), "sense_ms_p99": float(np.percentile(sense, 99)),
           "update_ms_median": float(np.median(update)), "update_ms_p99": float(np.percentile(update, 99)),
           "tick_ms_median": float(np.median(total)), "tick_ms_p99": float(np.percentile(total, 99)),
           "points_charged_median": float(np.median(counts)), "rays_median": float(np.median(rays))}
    print(f"grasp-and-lift guide, batch 1: read {out['sense_ms_median']:.2f} ms (p99 {out['sense_ms_p99']:.2f}), "
          f"slot update {out['update_ms_median']:.2f} ms (p99 {out['update_ms_p99']:.2f}), tick "
          f"{out['tick_ms_median']:.2f} ms (p99 {out['tick_ms_p99']:.2f}), {out['rays_median']:.0f} rays")
    report(out, a.json)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=100)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--sizes", nargs="+", default=["32x24", "64x48", "96x72"])
    ap.add_argument("--scene", action="store_true", help="time the perceived reach-scene guide (module docstring)")
    ap.add_argument("--pick", action="store_true", help="time the grasp-and-lift guide (module docstring)")
    ap.add_argument("--seeds", type=int, default=10, help="with --scene: scenes the ticks are spread over")
    ap.add_argument("--coarse", type=int, default=1,
                    help="with --scene: DepthConfig.coarse (pixels per block side; 1: every pixel's ray)")
    ap.add_argument("--no-cull", action="store_true",
                    help="with --scene: DepthConfig.cull off (every ray cast, as before the culling)")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    if a.scene:
        scene_guide(a)
        return
    if a.pick:
        pick_guide(a)
        return
    env = get_task("mw-reach-wall-v3").make_env("none")
    out = {"task": "mw-reach-wall-v3", "threads": a.threads, "ticks": a.ticks, "runs": []}
    for backend, skip, cull in (("raycast", (), False), ("raycast", (1,), False), ("raycast", (1,), True),
                                ("render", (), False)):
        for size in a.sizes:
            w, h = (int(v) for v in size.split("x"))
            obs, _ = env.reset(seed=0)
            m, d = env._mw.model, env._mw.data
            cfg = DepthConfig(backend=backend, width=w, height=h, skip_groups=skip, cull=cull)
            sensor = DepthSensor(m, d, cfg)
            term = RepelPoints(torch.zeros(1, cfg.budget, 3), torch.zeros(1, cfg.budget, dtype=torch.bool))
            plan = torch.tensor(obs[:3], dtype=torch.float32).expand(1, 16, 3).clone().requires_grad_(True)
            sense, total, counts, rays = [], [], [], []
            for t in range(a.ticks + 5):
                obs, *_ = env.step(np.array([0.0, 0.3, 0.0, 0.0]) if t % 40 < 20 else np.array([0.0, -0.3, 0, 0]))
                t0 = time.perf_counter()
                cloud = sensor.read()
                t1 = time.perf_counter()
                pts, valid = padded([cloud.points], cfg.budget)
                term.update(obstacle_points=torch.as_tensor(pts, dtype=torch.float32),
                            obstacle_valid=torch.as_tensor(valid))
                (g,) = torch.autograd.grad(term(plan).sum(), plan)
                t2 = time.perf_counter()
                if t >= 5:
                    sense.append((t1 - t0) * 1e3)
                    total.append((t2 - t0) * 1e3)
                    counts.append(len(cloud.points))
                    rays.append(sensor.last_rays if backend == "raycast" else 2 * w * h)
            sensor.close()
            row = {"backend": backend, "skip_groups": list(skip), "cull": cull, "size": size,
                   "rays_per_tick_median": float(np.median(rays)),
                   "sense_ms_median": float(np.median(sense)), "sense_ms_p99": float(np.percentile(sense, 99)),
                   "tick_ms_median": float(np.median(total)), "tick_ms_p99": float(np.percentile(total, 99)),
                   "points_median": float(np.median(counts))}
            out["runs"].append(row)
            print(f"{backend:8s} skip {str(skip):5s} cull {cull:d} {size:6s} "
                  f"sense {row['sense_ms_median']:6.2f} ms (p99 {row['sense_ms_p99']:6.2f})  "
                  f"tick {row['tick_ms_median']:6.2f} ms (p99 {row['tick_ms_p99']:6.2f})  "
                  f"{row['points_median']:.0f} points", flush=True)
    report(out, a.json, skip=("runs",))


if __name__ == "__main__":
    main()
