"""What a task's scene distribution actually draws (after its rejections), per seed range.

    python benchmarks/scene_stats.py --seeds 10000 10199
    python benchmarks/scene_stats.py --task franka-reach --obstacle static --seeds 10000 10099

    python benchmarks/scene_stats.py --obstacle static --feasibility --seeds 10000 10099

Prints JSON: the share of scenes with 1-4 spheres, of placements and motions per sphere, and radius quantiles.
With ``--feasibility`` (reach task, any obstacle kind): per seed, the whole arm's clearance to the spheres at the
reset (-1: in contact before the first action; strict success then needs the first step to leave the contact)
and between the arm holding at the goal (the expert's pose) and the spheres as placed at the reset (-1:
intersecting; success needs only the tcp within 5 cm of the goal, so a pose short of it may still be clear), and
the share of seeds with each. Neither is an exact feasibility verdict; both mark the hardest seeds.
"""

from __future__ import annotations

import argparse
import json
import warnings
from collections import Counter

import numpy as np

from radp_bench.task import get_task


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs=2, default=[10000, 10199], help="first and last seed")
    ap.add_argument("--task", default="reach-v3")
    ap.add_argument("--obstacle", default="scene", help="an obstacle kind of the task drawn from a scene distribution")
    ap.add_argument("--feasibility", action="store_true", help="the arm at the reset and at the goal vs the spheres")
    a = ap.parse_args()
    warnings.simplefilter("ignore")
    env = get_task(a.task).make_env(a.obstacle)
    if a.feasibility:
        start, goal = {}, {}
        for s in range(a.seeds[0], a.seeds[1] + 1):
            env.reset(seed=s)
            c = env.arm_clearance(cutoff=1.0)
            start[s] = -1.0 if c.collision else round(c.distance, 4)
            goal[s] = round(env.goal_pose_clearance(), 4)
        st, g = np.array(list(start.values())), np.array(list(goal.values()))
        print(json.dumps({"task": a.task, "obstacle": a.obstacle, "seeds": a.seeds,
                          "share_touching_at_reset": float((st <= 0).mean()),
                          "share_goal_pose_intersecting": float((g < 0).mean()),
                          "share_goal_pose_within_2cm": float((g < 0.02).mean()),
                          "share_neither": float(((st > 0) & (g >= 0)).mean()),
                          "touching_at_reset": [s for s, v in start.items() if v <= 0],
                          "goal_pose_intersecting": [s for s, v in goal.items() if v < 0],
                          "start_clearance_m": start, "goal_pose_clearance_m": goal}, indent=1))
        return
    n, places, motions, radii, redrawn = Counter(), Counter(), Counter(), [], 0
    for s in range(a.seeds[0], a.seeds[1] + 1):
        env.reset(seed=s)
        d = env.scene_draw
        n[len(d.radii)] += 1
        places.update(d.placements)
        motions.update(d.motions)
        radii += d.radii.tolist()
        redrawn += getattr(env, "goal_draws", 1) > 1
    scenes, spheres = sum(n.values()), sum(places.values())
    print(json.dumps({
        "task": a.task, "obstacle": a.obstacle, "seeds": a.seeds, "scenes": scenes, "spheres": spheres,
        "spheres_per_scene": {k: v / scenes for k, v in sorted(n.items())},
        "placement": {k: v / spheres for k, v in sorted(places.items())},
        "motion": {k: v / spheres for k, v in sorted(motions.items())},
        "radius_m_quantiles_10_50_90": np.quantile(radii, [0.1, 0.5, 0.9]).round(4).tolist(),
        "goal_redrawn": redrawn / scenes,
    }, indent=2))


if __name__ == "__main__":
    main()
