"""Gymnasium environments and their tasks. Importing this package registers ``radp/ReachObstacle-v0`` (task
``reach-v3``), ``radp/FrankaReach-v0`` (task ``franka-reach``) and ``radp/MetaWorld-v0`` (tasks ``mw-<name>``,
every MetaWorld v3 task)."""

import gymnasium as gym

from radp_bench.envs.franka_reach import FrankaReachEnv, FrankaReachTask
from radp_bench.envs.metaworld_tasks import MetaWorldEnv, MetaWorldTask, metaworld_task_names
from radp_bench.envs.reach_obstacle import (
    MAX_EPISODE_STEPS,
    OBSTACLE_KINDS,
    ObstacleState,
    ReachObstacleEnv,
    ReachTask,
)

ENV_ID = "radp/ReachObstacle-v0"
FRANKA_ENV_ID = "radp/FrankaReach-v0"
METAWORLD_ENV_ID = "radp/MetaWorld-v0"
for _id, _entry in ((ENV_ID, "radp_bench.envs.reach_obstacle:ReachObstacleEnv"),
                    (FRANKA_ENV_ID, "radp_bench.envs.franka_reach:FrankaReachEnv"),
                    (METAWORLD_ENV_ID, "radp_bench.envs.metaworld_tasks:MetaWorldEnv")):
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_entry, disable_env_checker=True)

__all__ = ["ENV_ID", "FRANKA_ENV_ID", "METAWORLD_ENV_ID", "FrankaReachEnv", "FrankaReachTask", "MAX_EPISODE_STEPS",
           "MetaWorldEnv", "MetaWorldTask", "OBSTACLE_KINDS", "ObstacleState", "ReachObstacleEnv", "ReachTask",
           "metaworld_task_names"]
