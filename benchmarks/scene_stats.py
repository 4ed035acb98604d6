"""What a task's scene distribution actually draws (after its rejections), per seed range.

    python benchmarks/scene_stats.py --seeds 10000 10199
    python benchmarks/scene_stats.py --task franka-reach --obstacle static --seeds 10000 10099

Prints JSON: the share of scenes with 1-4 spheres, of placements and motions per sphere, and radius quantiles.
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
    a = ap.parse_args()
    warnings.simplefilter("ignore")
    env = get_task(a.task).make_env(a.obstacle)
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
