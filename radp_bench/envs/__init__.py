"""Gymnasium environments. Importing this package registers ``radp/ReachObstacle-v0``."""

import gymnasium as gym

from radp_bench.envs.reach_obstacle import EE_MAX_SPEED, OBSTACLE_KINDS, ObstacleState, ReachObstacleEnv

ENV_ID = "radp/ReachObstacle-v0"
if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="radp_bench.envs.reach_obstacle:ReachObstacleEnv",
                 disable_env_checker=True)

__all__ = ["ENV_ID", "EE_MAX_SPEED", "OBSTACLE_KINDS", "ObstacleState", "ReachObstacleEnv"]
