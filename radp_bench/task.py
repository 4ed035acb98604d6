"""The task interface: what the rollout loop, the guides, data collection and the CLI need from a task.

A task is a :class:`Task` subclass registered with :func:`register_task`. It makes gymnasium environments that
also implement :class:`TaskEnv` (a typed :class:`SphereScene`, the arm's :class:`ArmGeometry`, ``dt`` and the
end-effector's maximum speed), names the parts of its observation (``obs_parts``: at least ``"ee"`` and
``"goal"``, metres) and provides an expert. Adding a task is one file with the env and the :class:`Task`,
plus its tests; ``radp collect / train / eval --task NAME`` then work on it.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar, Protocol

import gymnasium as gym
import numpy as np

from radp_guide.scene import ArmLinearization, SphereScene  # the plain-array scene types, re-exported here

__all__ = ["SphereScene", "ArmGeometry", "ArmLinearization", "TaskEnv", "Task", "register_task", "get_task",
           "task_names", "TASKS"]


@dataclass(frozen=True)
class ArmGeometry:
    """The arm as capsules: ``points`` (F, 3) metres, consecutive points joined by capsules of ``radii`` (F-1,) m."""

    points: np.ndarray
    radii: tuple[float, ...]


class TaskEnv(Protocol):
    """What a task's gymnasium environment offers beyond ``reset`` / ``step``.

    ``step``'s ``info`` has ``"success"`` (goal reached), ``"collision"`` (the end-effector inside any sphere) and
    ``"clearance"`` (metres from the end-effector to the nearest sphere surface; inf without spheres).

    Optionally ``arm_clearance() -> radp_guide.collision.Clearance``: the exact clearance of the whole arm (links,
    hand, fingers) from the spheres now; the rollout's strict-success metric uses it, or ``arm()``'s capsules.
    And optionally ``arm_linearization() -> ArmLinearization``, for arm-aware guidance (``GuideSpec(arm=True)``).
    """

    dt: float
    max_episode_steps: int
    action_space: gym.spaces.Box
    observation_space: gym.spaces.Box

    @property
    def max_speed(self) -> float:
        """The end-effector's maximum speed per axis, m/s."""

    def scene(self) -> SphereScene: ...

    def arm(self) -> ArmGeometry | None: ...

    def reset(self, *, seed: int | None = None, options: dict | None = None): ...

    def step(self, action): ...


class Task(ABC):
    """A benchmark task: environments, the observation layout and an expert.

    Class attributes:
        name: registry key (``--task``); obstacle_kinds: what ``make_env(obstacle=...)`` accepts;
        obs_parts: named slices of the observation, at least ``"ee"`` and ``"goal"`` (metres);
        demo_env_kwargs: extra ``make_env`` arguments for collecting demonstrations (e.g. not ending an episode
        at the goal, so the expert's holding is recorded);
        checkpoint_task: the task whose shipped checkpoints this one evaluates (None: its own), for a test task
        in another task's spaces whose policies never saw it (``reach-wall-v3`` runs ``reach-v3``'s).
    """

    name: ClassVar[str]
    obstacle_kinds: ClassVar[tuple[str, ...]] = ("none",)
    obs_parts: ClassVar[dict[str, slice]]
    demo_env_kwargs: ClassVar[dict] = {}
    checkpoint_task: ClassVar[str | None] = None

    @abstractmethod
    def make_env(self, obstacle: str = "none", obstacle_speed: float = 0.3, **kwargs) -> TaskEnv:
        """A fresh environment with the given obstacle kind and speed (m/s)."""

    @abstractmethod
    def expert(self, obs: np.ndarray) -> np.ndarray:
        """obs (B, Do) -> expert actions (B, D), environment units."""

    def guide(self, spec, envs, level_weight):
        """The guide a guided method uses on ``envs`` (just reset): an object with ``term`` (the DSL expression),
        ``shield`` (a safety filter of the executed command, or None) and ``update(scenes, obs)``, called before
        every tick. ``spec``: a :class:`~radp_bench.guides.GuideSpec`; ``level_weight``: the policy's
        ``levels (B, H) -> (B, H)`` signal rate.

        The default is the Cartesian :class:`~radp_bench.guides.SceneGuide` of ``spec.avoid`` on end-effector
        targets (observation parts ``"ee"``, ``"goal"``; the envs' ``arm_linearization(spheres=)`` for the arm
        term; with ``spec.perception`` the scenes come from the envs' depth cameras). Joint-space tasks override it
        (e.g. :class:`~radp_bench.guides.JointSceneGuide`)."""
        from radp_bench.guides import SceneGuide

        arm = None if spec.avoid is None else spec.avoid.arm
        kw = {} if arm is None or arm.spheres == "enclosing" else {"spheres": arm.spheres}
        arms = None if arm is None else (lambda: [env.arm_linearization(**kw) for env in envs])
        perceive = None
        if spec.perception is not None:
            from radp_bench.perception import PerceivedScenes

            perceive = PerceivedScenes(spec.perception, envs)
        return SceneGuide(spec, self, [env.scene() for env in envs], envs[0].dt, envs[0].max_speed,
                          level_weight=level_weight, arms=arms, perceive=perceive)

    def point_encoder(self):
        """The point-cloud encoder a policy of this task's observations needs (a :class:`radp_core.PointCloudConfig`,
        where its observations carry points), or None: the observation vector is the network's input. ``radp train``
        builds the network with it."""
        return None

    def predict_obs(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        """The observation (B, Do) one control tick after executing ``action`` (B, D) from ``obs`` (B, Do), for a
        delayed policy that plans for the state its first action will act in
        (:class:`radp_core.realtime.Chunker`'s ``predict_obs``). The base task has no model:
        ``NotImplementedError``."""
        raise NotImplementedError(f"task {self.name!r} has no model of its next observation (Task.predict_obs)")

    def reference_kind(self, obstacle: str) -> str:
        """The obstacle kind of the environment the expert's obstacle-free reference runs in for episodes of
        ``obstacle``: the same kind (default: a task may redraw goals for a scene), or ``"none"`` where start and goal
        do not depend on the obstacles and the spheres are not simulated (no scene to place per reference)."""
        return obstacle

    def part(self, obs: np.ndarray, name: str) -> np.ndarray:
        """The named part of observations (..., Do) -> (..., k)."""
        if name not in self.obs_parts:
            raise ValueError(f"task {self.name!r} has no observation part {name!r}; parts: {sorted(self.obs_parts)}")
        return obs[..., self.obs_parts[name]]

    def check_obstacle(self, obstacle: str) -> str:
        if obstacle not in self.obstacle_kinds:
            raise ValueError(f"task {self.name!r} has obstacle kinds {self.obstacle_kinds}, got {obstacle!r}")
        return obstacle


TASKS: dict[str, type[Task]] = {}


def register_task(cls: type[Task]) -> type[Task]:
    """Class decorator: make ``cls`` available as ``get_task(cls.name)`` and ``--task cls.name``."""
    if not (isinstance(cls, type) and issubclass(cls, Task)):
        raise ValueError(f"register_task needs a Task subclass, got {cls!r}")
    TASKS[cls.name] = cls
    return cls


def _load_builtin() -> None:
    import radp_bench.envs  # noqa: F401 - registers the built-in tasks


def get_task(name: str) -> Task:
    """A new instance of the registered task ``name`` (ValueError naming the registered ones otherwise)."""
    _load_builtin()
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; registered tasks: {sorted(TASKS)}")
    return TASKS[name]()


def task_names() -> list[str]:
    _load_builtin()
    return sorted(TASKS)
