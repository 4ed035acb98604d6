"""A toy task on the task interface: 2-D point reaching, for the end-to-end test (test-only code).

This file is all a new task needs (plus its tests): an environment with ``scene``/``arm``/``max_speed``, a
:class:`~radp_bench.task.Task` naming the observation parts and the expert, and ``@register_task``.


State: a point ``p`` (2,) metres; goal ``g`` (2,) metres; observation ``[p, g]`` (4,). Action: the absolute
target position (2,) metres for the next tick. The environment moves the point towards the target by at
most ``v_max * dt`` per tick. The expert commands ``p + clip_norm(g - p, v_max * dt)``: a straight line at
the speed limit, then it holds the goal.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch

from radp_bench.task import SphereScene, Task, register_task

__all__ = [
    "PointReachConfig", "PointReachEnv", "PointTask", "expert_action", "collect_point_reach", "point_reach_policy",
    "train_point_reach",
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


class PointReachEnv(gym.Env):
    """One point-reaching environment on the task interface: ``reset(seed)`` draws start and goal in [-1, 1]^2.

    Episodes run ``episode_len`` ticks (truncated, never terminated early, so trajectories align); ``info``
    has ``success`` (within ``goal_tol`` of the goal), ``collision`` False and ``clearance`` inf: no obstacles.
    """

    def __init__(self, cfg: PointReachConfig | None = None):
        self.cfg = cfg or PointReachConfig()
        self.dt, self.max_episode_steps = self.cfg.dt, self.cfg.episode_len
        self.action_space = gym.spaces.Box(-1.5, 1.5, (2,), dtype=np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (4,), dtype=np.float64)
        self.p = self.g = np.zeros(2)
        self._t = 0

    @property
    def max_speed(self) -> float:
        return self.cfg.v_max

    def scene(self) -> SphereScene:
        return SphereScene.empty()

    def arm(self) -> None:
        return None

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.p, self.g])

    def _info(self) -> dict:
        return {"success": bool(np.linalg.norm(self.p - self.g) < self.cfg.goal_tol), "collision": False,
                "clearance": np.inf}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        g = torch.Generator().manual_seed(0 if seed is None else seed)
        self.p = (torch.rand(2, generator=g) * 2 - 1).double().numpy()
        self.g = (torch.rand(2, generator=g) * 2 - 1).double().numpy()
        self._t = 0
        return self._obs(), self._info()

    def step(self, action):
        a = torch.as_tensor(np.asarray(action, dtype=np.float64))
        self.p = self.p + _clip_norm(a - torch.as_tensor(self.p), self.cfg.v_max * self.cfg.dt).numpy()
        self._t += 1
        return self._obs(), 0.0, False, self._t >= self.max_episode_steps, self._info()


@register_task
class PointTask(Task):
    """The toy task: :class:`PointReachEnv` and :func:`expert_action`, registered as ``point-reach``."""

    name = "point-reach"
    obs_parts = {"ee": slice(0, 2), "goal": slice(2, 4)}

    def make_env(self, obstacle: str = "none", obstacle_speed: float = 0.0, **kwargs) -> PointReachEnv:
        self.check_obstacle(obstacle)
        return PointReachEnv(**kwargs)

    def expert(self, obs: np.ndarray) -> np.ndarray:
        return expert_action(torch.as_tensor(obs), PointReachConfig()).numpy()


def collect_point_reach(n_episodes: int, seed: int = 0, cfg: PointReachConfig | None = None):
    """Expert demonstrations: returns obs (T, 4), actions (T, 2), episode_ends (E,) as numpy arrays."""
    cfg = cfg or PointReachConfig()
    g = torch.Generator().manual_seed(seed)
    p = torch.rand(n_episodes, 2, generator=g) * 2 - 1
    goal = torch.rand(n_episodes, 2, generator=g) * 2 - 1
    obs, act = [], []
    for _ in range(cfg.episode_len):
        o = torch.cat([p, goal], dim=1)
        a = expert_action(o, cfg)
        obs.append(o)
        act.append(a)
        p = p + _clip_norm(a - p, cfg.v_max * cfg.dt)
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
