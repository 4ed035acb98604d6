"""Carry a puck over MetaWorld's own wall, seen only by two depth cameras: one pick-place-wall-v3 episode, as a GIF.

The policy is the grasp-and-lift's, trained on obstacle-free ``pick-place-v3`` demonstrations: it never saw a
wall, and the wall is not in its observation. Every tick the cameras' rays give the wall's points (segmented by
geom id, ground truth standing in for Grounded-SAM), each point a 2 cm sphere, and the published grasp-and-lift
guide (``presets.radp_pick``: the gripper's body points, the grasp left to the policy, the safety filter) charges
the hand positions the planned deltas reach. The GIF draws in yellow the points the repulsion charges (none while
the hand is over the resting puck: the grasp is the policy's; the safety filter still sees them).

    MUJOCO_GL=osmesa python examples/wall_pick.py --seed 10000 --gif docs/img/wall_pick.gif
"""

import argparse

import imageio.v2 as imageio
import mujoco
import numpy as np
import torch

from radp_bench.envs.sphere_env import draw_sphere
from radp_bench.methods import shipped_checkpoint
from radp_bench.presets import radp_pick
from radp_bench.task import get_task
from radp_core import Policy, make_sampler


def main(seed: int = 10000, gif: str | None = None, size: int = 320) -> tuple[bool, int, int]:
    """Run episode ``seed``; returns (strict success, steps, contact steps with the wall)."""
    task = get_task("pick-place-wall-v3")
    env = task.make_env("wall")
    policy = Policy.from_pretrained(shipped_checkpoint(task.checkpoint_task, "radp"))
    setting = radp_pick()
    obs, _ = env.reset(seed=seed)
    guide = task.guide(setting.guide, [env], policy.noise.signal_rate)  # the wall from depth
    sampler = make_sampler("radp", policy, guide.term, setting.sampler, action_filter=guide.shield)
    sampler.reset(torch.tensor(obs[None], dtype=torch.float32))
    renderer = mujoco.Renderer(env.mujoco_env.model, size, size) if gif else None
    frames, contact, done, steps, info = [], 0, False, 0, {}
    while not done:
        guide.update(None, obs[None])  # reads the cameras
        action = sampler.step(torch.tensor(obs[None], dtype=torch.float32))[0].numpy()
        if renderer is not None and steps % 2 == 0:
            renderer.update_scene(env.mujoco_env.data, camera="corner3")  # the wall seen end-on
            points, valid = guide.repel.obstacle_points[0].numpy(), guide.repel.obstacle_valid[0].numpy()
            for p in points[valid]:
                draw_sphere(renderer.scene, p, 0.008, (1.0, 0.85, 0.1, 1.0))
            frames.append(np.flipud(renderer.render()).copy())  # MetaWorld's corner cameras render upside down
        obs, _, term, trunc, info = env.step(action)
        contact += bool(info["collision"] or info["arm_collision"])
        done, steps = term or trunc, steps + 1
    if gif:
        imageio.mimsave(gif, frames, duration=0.05, loop=0)
        renderer.close()
    return contact == 0 and bool(info["success"]), steps, contact


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=10000)
    ap.add_argument("--gif", default=None, help="write the episode as a GIF here (needs MUJOCO_GL=osmesa on a CPU)")
    args = ap.parse_args()
    ok, steps, contact = main(args.seed, args.gif)
    print(f"seed {args.seed}: strict success {ok} after {steps} steps, {contact} contact steps with the wall"
          + (f"; wrote {args.gif}" if args.gif else ""))
