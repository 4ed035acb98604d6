"""Avoid spheres the policy never saw: the headline recipe plus a speed limit of your own; one episode."""

import argparse

import gymnasium as gym
import torch

import radp_bench  # noqa: F401 - registers the radp/ environments
from radp_bench.methods import shipped_checkpoint
from radp_bench.presets import radp_scene
from radp_core import Policy, make_sampler
from radp_guide import SceneAvoidance, SpeedLimit


def main(seed: int = 70000, speed_weight: float = 0.5, v_max: float = 0.5) -> tuple[bool, list]:
    env = gym.make("radp/ReachObstacle-v0", obstacle="scene-v2").unwrapped
    policy, setting = Policy.from_pretrained(shipped_checkpoint("reach-v3", "radp")), radp_scene()
    obs, _ = env.reset(seed=seed)
    arm = lambda: [env.arm_linearization(spheres="fitted")]  # noqa: E731 - the whole arm, linearised now
    avoid = SceneAvoidance(setting.guide.avoid, [env.scene()], env.dt, env.max_speed, arm(), policy.noise.signal_rate)
    speed = SpeedLimit(v_max, env.dt, current=torch.zeros(1, 3))  # m/s of the planned targets
    guide = avoid.term + speed_weight * speed  # the library's avoidance, composed like any other term
    sampler = make_sampler("radp", policy, guide, setting.sampler, action_filter=avoid.shield)
    sampler.reset(torch.tensor(obs[None], dtype=torch.float32))
    clean, actions, done = True, [], False
    while not done:
        avoid.update([env.scene()], obs[None, :3], obs[None, 3:], arm())
        speed.update(current=torch.tensor(obs[None, :3], dtype=torch.float32))
        actions.append(sampler.step(torch.tensor(obs[None], dtype=torch.float32))[0].numpy())
        obs, _, term, trunc, info = env.step(actions[-1])
        clean, done = clean and not (info["collision"] or info["arm_collision"]), term or trunc
    return clean and info["success"], actions


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seed", type=int, default=70000)
    ap.add_argument("--speed-weight", type=float, default=0.5)
    ok, actions = main((args := ap.parse_args()).seed, args.speed_weight)
    print(f"seed {args.seed}: strict success {ok} after {len(actions)} steps")
