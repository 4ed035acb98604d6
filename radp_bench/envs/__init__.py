"""Gymnasium environments and their tasks. Importing this package registers ``radp/ReachObstacle-v0`` and the
``reach-v3`` task."""

import gymnasium as gym

from radp_bench.envs.reach_obstacle import (
    MAX_EPISODE_STEPS,
    OBSTACLE_KINDS,
    ObstacleState,
    ReachObstacleEnv,
    ReachTask,
)

ENV_ID = "radp/ReachObstacle-v0"
if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="radp_bench.envs.reach_obstacle:ReachObstacleEnv",
                 disable_env_checker=True)

__all__ = ["ENV_ID", "MAX_EPISODE_STEPS", "OBSTACLE_KINDS", "ObstacleState", "ReachObstacleEnv", "ReachTask"]
