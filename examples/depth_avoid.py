"""Avoid spheres seen only by two depth cameras: the headline recipe fed from a point cloud; one episode, as a GIF.

The spheres are MuJoCo bodies; every tick the cameras' rays give their points (segmented by geom id, ground truth
standing in for Grounded-SAM), each point becomes a 2 cm sphere moving at its segment's estimated velocity, and the
published RA-DP guide (repulsion, line of sight, arm term, safety filter) charges those. No oracle centre, radius or
velocity is read; the environment's own spheres only score the episode. The GIF draws the cloud in yellow.

    MUJOCO_GL=osmesa python examples/depth_avoid.py --seed 70003 --gif docs/img/depth_avoid.gif
"""

import argparse
from dataclasses import replace

import imageio.v2 as imageio
import mujoco
import numpy as np
import torch

from radp_bench.envs.sphere_env import draw_sphere
from radp_bench.methods import shipped_checkpoint
from radp_bench.perception import PerceptionConfig
from radp_bench.presets import radp_scene
from radp_bench.task import get_task
from radp_core import Policy, make_sampler


def main(seed: int = 70003, gif: str | None = None, size: int = 320) -> tuple[bool, int]:
    task = get_task("reach-v3")
    env = task.make_env("scene-v2")
    policy, setting = Policy.from_pretrained(shipped_checkpoint("reach-v3", "radp")), radp_scene()
    spec = replace(setting.guide, perception=PerceptionConfig())  # the obstacles from depth, not from the env
    obs, _ = env.reset(seed=seed)
    guide = task.guide(spec, [env], policy.noise.signal_rate)
    sampler = make_sampler("radp", policy, guide.term, setting.sampler, action_filter=guide.shield)
    sampler.reset(torch.tensor(obs[None], dtype=torch.float32))
    renderer = mujoco.Renderer(env.mujoco_env.model, size, size) if gif else None
    frames, clean, done, steps = [], True, False, 0
    while not done:
        guide.update(None, obs[None])  # reads the cameras; the scenes argument is not used
        action = sampler.step(torch.tensor(obs[None], dtype=torch.float32))[0].numpy()
        if renderer is not None and steps % 2 == 0:
            renderer.update_scene(env.mujoco_env.data, camera="corner")
            for p in guide.avoidance.term.leaves()[0].spheres.centers[0].numpy():
                if np.abs(p).max() < 10:  # the cloud, not the far padding
                    draw_sphere(renderer.scene, p, 0.008, (1.0, 0.85, 0.1, 1.0))
            frames.append(np.flipud(renderer.render()).copy())  # the corner camera renders upside down
        obs, _, term, trunc, info = env.step(action)
        clean, done, steps = clean and not (info["collision"] or info["arm_collision"]), term or trunc, steps + 1
    if gif:
        imageio.mimsave(gif, frames, duration=0.05, loop=0)
        renderer.close()
    return clean and bool(info["success"]), steps


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=70003)
    ap.add_argument("--gif", default=None, help="write the episode as a GIF here (needs MUJOCO_GL=osmesa on a CPU)")
    args = ap.parse_args()
    ok, steps = main(args.seed, args.gif)
    print(f"seed {args.seed}: strict success {ok} after {steps} steps" + (f"; wrote {args.gif}" if args.gif else ""))
