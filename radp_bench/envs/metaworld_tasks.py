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

**Point-cloud observations** (issue #31, ``--task mw-pc-<name>``, the paper's Table I point-cloud half and DP3's
MetaWorld setting): with ``points=`` (a :class:`~radp_bench.perception.DepthConfig`) the observation is
MetaWorld's 39 state values followed by ``budget`` points (x, y, z, metres, world frame) from the depth camera,
``39 + 3 budget`` values. The default, :data:`DP3_DEPTH`, is MetaWorld's ``corner4`` camera (a corner view close
to the table; one camera, as DP3 uses on MetaWorld), 96 x 96 rays, the robot's and the table's points removed by
geom-id segmentation (ground truth, standing in for DP3's crop box), farthest-point sampling to 256 points and
padding with the cloud's own points (:func:`~radp_bench.perception.fixed_size`).

256, not DP3's 512, to fit a 2-core CPU: DP3's encoder costs time linear in the points (at 512 it made a training
step 5x slower than the state network's, 1.7 s against 0.35 s at batch 64 on one thread), and these clouds hold
about 80-500 object points before sampling.

A policy trained on it reads only the points and the proprioception ``obs[0:4]`` (hand xyz, gripper;
:meth:`MetaWorldPointsTask.point_encoder`): the state values stay in the vector for MetaWorld's scripted expert,
which needs them to collect demonstrations, as DP3 keeps its ``full_state`` beside the points.
"""

from __future__ import annotations

import math
import re
import warnings

import gymnasium as gym
import numpy as np

from radp_bench.perception import DepthConfig, DepthSensor, fixed_size
from radp_bench.task import SphereScene, Task, register_task

__all__ = ["MetaWorldEnv", "MetaWorldTask", "MetaWorldPointsTask", "metaworld_task_names", "MAX_EPISODE_STEPS",
           "DP3_DEPTH", "STATE_DIM", "seeded_metaworld", "seeded_reset"]

MAX_EPISODE_STEPS = 500
#: MetaWorld's state observation: hand xyz, gripper, two objects' poses, the previous frame's, goal xyz
STATE_DIM = 39
#: the depth camera of the point-cloud tasks (module docstring): robot and table meshes (geom group 1) seen through
DP3_DEPTH = DepthConfig(cameras=("corner4",), width=96, height=96, voxel=0.0, budget=256, skip_groups=(1,))
#: where the points of an empty cloud are put (metres, world frame: the table's centre)
_EMPTY_CLOUD = (0.0, 0.7, 0.0)


def metaworld_task_names() -> list[str]:
    """The MetaWorld v3 environment names (e.g. ``"button-press-v3"``), 50 of them."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

    return sorted(k.removesuffix("-goal-observable") for k in ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE)


def seeded_metaworld(env_cls: type):
    """An instance of a MetaWorld goal-observable class whose every ``seeded_reset(env, s)`` gives seed ``s``'s own
    object and goal placement, the same in every instance (the module docstring's seeding)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = env_cls(seed=0)
    env._freeze_rand_vec = False
    env.seeded_rand_vec = True
    return env


def seeded_reset(env, seed: int) -> np.ndarray:
    """Reset a :func:`seeded_metaworld` environment to episode ``seed``; its first observation (39,)."""
    env.seed(int(seed))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        obs, _ = env.reset()
    return obs


class MetaWorldEnv(gym.Env):
    """One MetaWorld v3 task, goal observable, seeded per episode (module docstring).

    Args:
        task_name: a MetaWorld v3 name (:func:`metaworld_task_names`); terminate_on_success: end the episode at the
            first success step; max_episode_steps: truncation (<= 500); points: a depth camera whose points
            (``budget`` of them) follow the state in the observation, (39 + 3 budget,); None: the state alone.
    """

    metadata = {"render_modes": []}

    def __init__(self, task_name: str = "reach-v3", terminate_on_success: bool = True,
                 max_episode_steps: int = MAX_EPISODE_STEPS, points: DepthConfig | None = None):
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        key = f"{task_name}-goal-observable"
        if key not in ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE:
            raise ValueError(f"task_name must be a MetaWorld v3 task, one of {metaworld_task_names()}, got "
                             f"{task_name!r}")
        if not (isinstance(max_episode_steps, int) and 1 <= max_episode_steps <= MAX_EPISODE_STEPS):
            raise ValueError(f"max_episode_steps must be an int in [1, {MAX_EPISODE_STEPS}], got {max_episode_steps!r}")
        self._mw = seeded_metaworld(ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[key])
        self.task_name = task_name
        self.terminate_on_success = bool(terminate_on_success)
        self.max_episode_steps = max_episode_steps
        if points is not None and not isinstance(points, DepthConfig):
            raise ValueError(f"points must be a DepthConfig (radp_bench.perception) or None, got {points!r}")
        self.points = points
        self._sensor = None if points is None else DepthSensor(self._mw.model, self._mw.data, points)
        n_obs = STATE_DIM + (0 if points is None else 3 * points.budget)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (n_obs,), dtype=np.float64)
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
        obs = seeded_reset(self._mw, s)
        self._steps = 0
        return self._observe(obs), {"success": False, "collision": False, "clearance": math.inf}

    def _observe(self, state) -> np.ndarray:
        """MetaWorld's state (39,), followed by the depth camera's points when ``points`` is set."""
        state = np.asarray(state, dtype=np.float64)
        if self._sensor is None:
            return state
        cloud = fixed_size(self._sensor.read().points, self.points.budget, np.array(_EMPTY_CLOUD))
        return np.concatenate([state, cloud.reshape(-1)])

    def close(self) -> None:
        if self._sensor is not None:
            self._sensor.close()
        super().close()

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
        return self._observe(obs), float(reward), terminated, truncated, out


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
        """obs (B, 39 [+ points]) -> MetaWorld's scripted actions (B, 4) from the state part, clipped to [-1, 1] as
        the env executes them."""
        o = np.asarray(obs, dtype=np.float64)
        o = o.reshape(-1, o.shape[-1])[:, :STATE_DIM]
        a = np.stack([np.asarray(self._expert.get_action(x), dtype=np.float64) for x in o])
        return np.clip(a, -1.0, 1.0)


class MetaWorldPointsTask(MetaWorldTask):
    """Base of the registered ``mw-pc-<name>`` tasks: MetaWorld with point-cloud observations (module docstring)."""

    depth: DepthConfig = DP3_DEPTH

    def make_env(self, obstacle: str = "none", obstacle_speed: float = 0.0, **kwargs) -> MetaWorldEnv:
        self.check_obstacle(obstacle)
        return MetaWorldEnv(self.mw_name, points=kwargs.pop("points", self.depth), **kwargs)

    def point_encoder(self):
        """DP3's encoder on the camera's points and the proprioception (hand xyz, gripper): a
        :class:`radp_core.PointCloudConfig`."""
        from radp_core.encoder import PointCloudConfig

        return PointCloudConfig(n_points=self.depth.budget, points_offset=STATE_DIM, state_dims=(0, 1, 2, 3))


def _register_all() -> None:
    for name in metaworld_task_names():
        cls_name = "MW" + "".join(p.capitalize() for p in re.split(r"[-_]", name))
        doc = f"MetaWorld's {name} (radp_bench.envs.metaworld_tasks)."
        register_task(type(cls_name, (MetaWorldTask,), {"name": f"mw-{name}", "mw_name": name, "__doc__": doc}))
        doc = f"MetaWorld's {name} with point-cloud observations (radp_bench.envs.metaworld_tasks)."
        register_task(type(cls_name + "Points", (MetaWorldPointsTask,),
                           {"name": f"mw-pc-{name}", "mw_name": name, "__doc__": doc}))


_register_all()
