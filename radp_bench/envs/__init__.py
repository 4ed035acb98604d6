"""Gymnasium environments and their tasks. Importing this package registers ``radp/ReachObstacle-v0`` (task
``reach-v3``), ``radp/FrankaReach-v0`` (task ``franka-reach``), ``radp/FrankaPick-v0`` (task ``franka-pick``) and
``radp/MetaWorld-v0`` (tasks ``mw-<name>``,
every MetaWorld v3 task; ``mw-pc-<name>`` with point clouds) the grasp-and-lift task
``mw-pick-place-obstacles`` and MetaWorld's ``reach-wall-v3`` in reach-v3's spaces (task ``reach-wall-v3``)."""

from radp_bench.envs.franka_pick import FrankaPickEnv, FrankaPickTask
from radp_bench.envs.franka_reach import FrankaReachEnv, FrankaReachTask
from radp_bench.envs.metaworld_tasks import MetaWorldEnv, MetaWorldTask, metaworld_task_names
from radp_bench.envs.pick_obstacles import PickObstacleEnv, PickObstaclesTask
from radp_bench.envs.reach_obstacle import (
    MAX_EPISODE_STEPS,
    OBSTACLE_KINDS,
    ObstacleState,
    ReachObstacleEnv,
    ReachTask,
)
from radp_bench.envs.reach_wall import ReachWallEnv, ReachWallTask

ENV_ID = "radp/ReachObstacle-v0"
FRANKA_ENV_ID = "radp/FrankaReach-v0"
METAWORLD_ENV_ID = "radp/MetaWorld-v0"  # registered by ``import radp_bench`` (radp_bench.ENVIRONMENTS)

__all__ = ["ENV_ID", "FRANKA_ENV_ID", "METAWORLD_ENV_ID", "FrankaPickEnv", "FrankaPickTask", "FrankaReachEnv",
           "FrankaReachTask", "MAX_EPISODE_STEPS",
           "MetaWorldEnv", "MetaWorldTask", "OBSTACLE_KINDS",
           "PickObstacleEnv", "PickObstaclesTask", "ObstacleState", "ReachObstacleEnv", "ReachTask",
           "ReachWallEnv", "ReachWallTask",
           "metaworld_task_names"]
