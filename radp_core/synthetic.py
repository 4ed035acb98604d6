"""A small synthetic task: 2-D point reaching, for the end-to-end test and the quick demo.

State: a point ``p`` (2,) metres; goal ``g`` (2,) metres; observation ``[p, g]`` (4,). Action: the absolute
target position (2,) metres for the next tick. The environment moves the point towards the target by at
most ``v_max * dt`` per tick. The expert commands ``p + clip_norm(g - p, v_max * dt)``: a straight line at
the speed limit, then it holds the goal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

__all__ = [
    "PointReachConfig", "PointReach", "expert_action", "collect_point_reach", "point_reach_policy", "train_point_reach",
    "rollout", "expert_rollout",
]


@dataclass
class PointReachConfig:
    """dt: tick (s); v_max: speed limit (m/s); episode_len: ticks; goal_tol: success radius (m)."""

    dt: float = 0.1
    v_max: float = 1.0
    episode_len: int = 40
    goal_tol: float = 0.05


def _clip_norm(v: torch.Tensor, m: float) -> torch.Tensor:
    n = v.norm(dim=-1, keepdim=True)
    return v * torch.clamp(m / n.clamp_min(1e-12), max=1.0)


def expert_action(obs: torch.Tensor, cfg: PointReachConfig) -> torch.Tensor:
    """obs (B, 4) -> expert target (B, 2)."""
    p, g = obs[:, :2], obs[:, 2:]
    return p + _clip_norm(g - p, cfg.v_max * cfg.dt)


class PointReach:
    """Batched point-reaching environment. ``reset(seed) -> obs (B, 4)``; ``step(a (B, 2)) -> obs``."""

    def __init__(self, batch: int, cfg: PointReachConfig | None = None):
        self.B, self.cfg = batch, cfg or PointReachConfig()

    def reset(self, seed: int) -> torch.Tensor:
        g = torch.Generator().manual_seed(seed)
        self.p = torch.rand(self.B, 2, generator=g) * 2 - 1
        self.g = torch.rand(self.B, 2, generator=g) * 2 - 1
        return self.obs()

    def obs(self) -> torch.Tensor:
        return torch.cat([self.p, self.g], dim=1)

    def step(self, action: torch.Tensor) -> torch.Tensor:
        self.p = self.p + _clip_norm(action - self.p, self.cfg.v_max * self.cfg.dt)
        return self.obs()

    def distance(self) -> torch.Tensor:
        return (self.p - self.g).norm(dim=1)


def collect_point_reach(n_episodes: int, seed: int = 0, cfg: PointReachConfig | None = None):
    """Expert demonstrations: returns obs (T, 4), actions (T, 2), episode_ends (E,) as numpy arrays."""
    cfg = cfg or PointReachConfig()
    env = PointReach(n_episodes, cfg)
    o = env.reset(seed)
    obs, act = [], []
    for _ in range(cfg.episode_len):
        a = expert_action(o, cfg)
        obs.append(o)
        act.append(a)
        o = env.step(a)
    obs_t = torch.stack(obs, 1).reshape(-1, 4).numpy()  # (E, T, 4) episode-major
    act_t = torch.stack(act, 1).reshape(-1, 2).numpy()
    ends = np.arange(1, n_episodes + 1) * cfg.episode_len
    return obs_t, act_t, ends


def point_reach_policy(horizon: int = 8, K: int = 32, noise_levels: str = "mixed"):
    """A small policy sized for the point task (trains in well under a minute on 2 CPU cores)."""
    from radp_core.network import UNetConfig
    from radp_core.policy import Policy, PolicyConfig
    from radp_core.schedule import ScheduleConfig

    pc = PolicyConfig(obs_dim=4, action_dim=2, horizon=horizon, n_obs_steps=2, noise_levels=noise_levels,
                      prediction="sample", action_low=(-1.5, -1.5), action_high=(1.5, 1.5), task="point-reach")
    uc = UNetConfig(down_dims=(32, 64), step_embed_dim=32, cond_dim=64, kernel_size=3)
    return Policy(pc, uc, ScheduleConfig(num_train_steps=K))


def train_point_reach(out_dir: str, steps: int = 1000, seed: int = 0, n_episodes: int = 500, progress: bool = True):
    """Collect expert demos and train an RA-DP policy on them; returns the trained policy (EMA weights)."""
    from radp_core.training import SequenceDataset, TrainConfig, train

    obs, act, ends = collect_point_reach(n_episodes, seed=seed)
    policy = point_reach_policy()
    ds = SequenceDataset(obs, act, ends, policy.config.horizon, policy.config.n_obs_steps)
    cfg = TrainConfig(steps=steps, batch_size=128, lr=2e-3, warmup_steps=50, seed=seed, out_dir=out_dir,
                      checkpoint_every=0, progress=progress)
    return train(policy, ds, cfg)


def rollout(sampler, env: PointReach, seed: int, steps: int | None = None) -> torch.Tensor:
    """Run ``sampler`` on ``env`` from ``reset(seed)``; returns positions (T+1, B, 2)."""
    obs = env.reset(seed)
    sampler.reset(obs)
    traj = [env.p.clone()]
    for _ in range(steps or env.cfg.episode_len):
        obs = env.step(sampler.step(obs))
        traj.append(env.p.clone())
    return torch.stack(traj)


def expert_rollout(env: PointReach, seed: int, steps: int | None = None) -> torch.Tensor:
    """The expert's positions (T+1, B, 2) from ``reset(seed)``."""
    obs = env.reset(seed)
    traj = [env.p.clone()]
    for _ in range(steps or env.cfg.episode_len):
        obs = env.step(expert_action(obs, env.cfg))
        traj.append(env.p.clone())
    return torch.stack(traj)
