"""MetaWorld's reach-wall-v3 in reach-v3's spaces (issue #30, item 4): the wall collides, is seen, is counted."""

import numpy as np
import pytest

from radp_bench.envs.reach_obstacle import expert_target
from radp_bench.envs.reach_wall import wall_expert_target
from radp_bench.perception import DepthConfig, DepthSensor
from radp_bench.task import get_task


@pytest.fixture(scope="module")
def env():
    return get_task("reach-wall-v3").make_env("wall")


def _run(env, seed, policy, steps=200):
    obs, _ = env.reset(seed=seed)
    arm = tcp = touch = 0
    info = {}
    for _ in range(steps):
        obs, _, term, trunc, info = env.step(policy(obs))
        arm += info["arm_collision"]
        tcp += info["collision"]
        touch += env.wall_contact()
        if term or trunc:
            break
    return info, arm, tcp, touch


def test_spaces_and_goals_are_reach_v3s(env):
    reach = get_task("reach-v3").make_env("none")
    assert env.observation_space.shape == reach.observation_space.shape == (6,)
    np.testing.assert_allclose(env.action_space.low, reach.action_space.low)
    obs, _ = env.reset(seed=4)
    assert -0.05 <= obs[3] <= 0.05 and 0.85 <= obs[4] <= 0.9 and 0.05 <= obs[5] <= 0.3  # reach-wall's goal box
    np.testing.assert_array_equal(env.reset(seed=4)[0], obs)  # seeded
    assert get_task("reach-wall-v3").checkpoint_task == "reach-v3"
    assert env.obstacle_bodies.body_names[-1] == "wall" and len(env.scene().radii) == 0


def test_metaworlds_expert_goes_over_the_wall_untouched(env):
    for seed in range(3):
        info, arm, tcp, touch = _run(env, seed, wall_expert_target)
        assert info["success"] and arm == tcp == touch == 0


def test_a_straight_reach_to_a_low_goal_hits_the_wall_and_is_counted(env):
    low = next(s for s in range(50) if env.reset(seed=s)[0][5] < 0.08)
    info, arm, tcp, touch = _run(env, low, expert_target)
    assert touch > 0 and arm > 0  # MuJoCo's physical contact and the exact (fcl) count agree it touched
    assert not info["success"]  # the wall is physical: the arm is stopped in front of it
    assert info["arm_clearance"] == 0.0


def test_the_cameras_see_the_wall_and_only_the_wall(env):
    env.reset(seed=0)
    sensor = DepthSensor(env._mw.model, env._mw.data,
                         DepthConfig(keep=env.obstacle_bodies.body_names, voxel=0.0, budget=10_000))
    pts = sensor.read().points
    centres, _, halves = env.wall_boxes()
    q = np.abs(pts - centres[0]) - halves[0]
    assert len(pts) > 30 and np.abs(q.max(axis=1)).max() < 1e-6  # every point on the wall's surface
