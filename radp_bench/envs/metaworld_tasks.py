"""Every MetaWorld v3 task as a radp task (issue #14): ``--task mw-<name>``, e.g. ``mw-button-press-v3``.

``radp/MetaWorld-v0`` (``gymnasium.make("radp/MetaWorld-v0", task_name="button-press-v3")``) wraps MetaWorld's
goal-observable environment of that name as MetaWorld gives it:

- **observation** (39,): MetaWorld's state (hand xyz, gripper, object poses, the previous frame's, goal xyz);
  the task's ``obs_parts``: ``"ee"`` = [0:3], ``"goal"`` = [36:39] (metres);
- **action** (4,) in [-1, 1]: MetaWorld's own (hand xyz delta scaled by ``action_scale``, gripper), clipped;
- **expert**: MetaWorld's scripted policy for the task (``metaworld.policies.ENV_POLICY_MAP``), its actions clipped
  to [-1, 1] as the env executes them (the scripted policies return unclipped ones, up to ~8);
- **success**: MetaWorld's criterion (``info["success"]``); the episode ends when it is first reached (for
  evaluation; demonstrations run their full length) or after MetaWorld's 500 steps;
- **seeding**: per episode ``env.seed(s)`` with MetaWorld's random task vector unfrozen, so every seed gets its
  own object and goal placement, the same on every instance (../shared/FACTS.md: MetaWorld's ``reset(seed=)``
  ignores its seed, and ``Meta-World/MT1`` cycles through 50 fixed goals).

No obstacles (``obstacle="none"`` only): these are the paper's obstacle-free Table I tasks.
"""

from __future__ import annotations

import math
import re
import warnings

import gymnasium as gym
import numpy as np

from radp_bench.task import SphereScene, Task, register_task

__all__ = ["MetaWorldEnv", "MetaWorldTask", "metaworld_task_names", "MAX_EPISODE_STEPS"]

MAX_EPISODE_STEPS = 500


def metaworld_task_names() -> list[str]:
    """The MetaWorld v3 environment names (e.g. ``"button-press-v3"``), 50 of them."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

    return sorted(k.removesuffix("-goal-observable") for k in ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE)


class MetaWorldEnv(gym.Env):
    """One MetaWorld v3 task, goal observable, seeded per episode (module docstring).

    Args:
        task_name: a MetaWorld v3 name (:func:`metaworld_task_names`); terminate_on_success: end the episode at the
            first success step; max_episode_steps: truncation (<= 500).
    """

    metadata = {"render_modes": []}

    def __init__(self, task_name: str = "reach-v3", terminate_on_success: bool = True,
                 max_episode_steps: int = MAX_EPISODE_STEPS):
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        key = f"{task_name}-goal-observable"
        if key not in ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE:
            raise ValueError(f"task_name must be a MetaWorld v3 task, one of {metaworld_task_names()}, got "
                             f"{task_name!r}")
        if not (isinstance(max_episode_steps, int) and 1 <= max_episode_steps <= MAX_EPISODE_STEPS):
            raise ValueError(f"max_episode_steps must be an int in [1, {MAX_EPISODE_STEPS}], got {max_episode_steps!r}")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self._mw = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[key](seed=0)
        self._mw._freeze_rand_vec = False
        self._mw.seeded_rand_vec = True
        self.task_name = task_name
        self.terminate_on_success = bool(terminate_on_success)
        self.max_episode_steps = max_episode_steps
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, self._mw.observation_space.shape, dtype=np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)
        self.dt = float(self._mw.dt)
        self._steps = 0
        self._next_seed = 0

    @property
    def max_speed(self) -> float:
        """The hand's maximum speed along one axis, m/s: ``action_scale / dt``."""
        return float(self._mw.action_scale) / self.dt

    def scene(self) -> SphereScene:
        return SphereScene.empty()

    def arm(self):
        return None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        s = self._next_seed if seed is None else int(seed)
        self._next_seed = s + 1
        self._mw.seed(s)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            obs, info = self._mw.reset()
        self._steps = 0
        return np.asarray(obs, dtype=np.float64), {"success": False, "collision": False, "clearance": math.inf}

    def step(self, action):
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (4,):
            raise ValueError(f"action must be MetaWorld's (4,) [hand xyz delta, gripper] in [-1, 1], got shape "
                             f"{np.asarray(action).shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"action contains NaN or inf: {a}")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            obs, reward, _, _, info = self._mw.step(np.clip(a, -1.0, 1.0).astype(np.float32))
        self._steps += 1
        success = bool(info.get("success", 0.0) > 0)
        out = {"success": success, "collision": False, "clearance": math.inf, "mw_reward": float(reward)}
        terminated = success and self.terminate_on_success
        truncated = self._steps >= self.max_episode_steps
        return np.asarray(obs, dtype=np.float64), float(reward), terminated, truncated, out


class MetaWorldTask(Task):
    """Base of the registered ``mw-<name>`` tasks (one subclass per MetaWorld v3 task)."""

    mw_name: str = "reach-v3"
    obs_parts = {"ee": slice(0, 3), "goal": slice(36, 39)}
    demo_env_kwargs = {"terminate_on_success": False}

    def __init__(self):
        from metaworld.policies import ENV_POLICY_MAP

        self._expert = ENV_POLICY_MAP[self.mw_name]()

    def make_env(self, obstacle: str = "none", obstacle_speed: float = 0.0, **kwargs) -> MetaWorldEnv:
        self.check_obstacle(obstacle)
        return MetaWorldEnv(self.mw_name, **kwargs)

    def expert(self, obs: np.ndarray) -> np.ndarray:
        """obs (B, 39) -> MetaWorld's scripted actions (B, 4), clipped to [-1, 1] as the env executes them."""
        o = np.asarray(obs, dtype=np.float64)
        a = np.stack([np.asarray(self._expert.get_action(x), dtype=np.float64) for x in o.reshape(-1, o.shape[-1])])
        return np.clip(a, -1.0, 1.0)


def _register_all() -> None:
    for name in metaworld_task_names():
        cls_name = "MW" + "".join(p.capitalize() for p in re.split(r"[-_]", name))
        doc = f"MetaWorld's {name} (radp_bench.envs.metaworld_tasks)."
        register_task(type(cls_name, (MetaWorldTask,), {"name": f"mw-{name}", "mw_name": name, "__doc__": doc}))


_register_all()
