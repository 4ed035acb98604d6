"""radp_bench: MetaWorld benchmark environments, data collection, CLI, metrics and plots.

Importing it registers the gymnasium environments (``gymnasium.make("radp/ReachObstacle-v0")``,
``"radp/FrankaReach-v0"``, ``"radp/FrankaPick-v0"``, ``"radp/MetaWorld-v0"``); their modules load on the first
``make``.
"""

import gymnasium as _gym

#: gymnasium id -> entry point (registered at import; the module is imported by ``gymnasium.make``)
ENVIRONMENTS = {"radp/ReachObstacle-v0": "radp_bench.envs.reach_obstacle:ReachObstacleEnv",
                "radp/FrankaReach-v0": "radp_bench.envs.franka_reach:FrankaReachEnv",
                "radp/FrankaPick-v0": "radp_bench.envs.franka_pick:FrankaPickEnv",
                "radp/MetaWorld-v0": "radp_bench.envs.metaworld_tasks:MetaWorldEnv"}
for _id, _entry in ENVIRONMENTS.items():
    if _id not in _gym.registry:
        _gym.register(id=_id, entry_point=_entry, disable_env_checker=True)
