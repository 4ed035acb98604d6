import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import tiny_policy

import radp_bench.envs  # noqa: F401 - registers radp/ReachObstacle-v0
from radp_bench.data import expert_target
from radp_bench.envs import ReachObstacleEnv, ReachTask
from radp_bench.rollout import ExpertController, SamplerController, rollout
from radp_bench.task import get_task
from radp_core import QueueSampler


def test_gym_registration_and_spaces():
    env = gym.make("radp/ReachObstacle-v0", obstacle="static", seed=3)
    obs, info = env.reset()
    assert obs.shape == (6,) and env.action_space.shape == (3,)
    assert info["obstacle"]["radius"] == pytest.approx(0.05)
    np.testing.assert_allclose(obs[3:], env.unwrapped.goal)


def test_seeding_is_deterministic_across_instances():
    a, b = ReachObstacleEnv("dynamic", obstacle_speed=0.4), ReachObstacleEnv("dynamic", obstacle_speed=0.4)
    oa, ia = a.reset(seed=11)
    ob, ib = b.reset(seed=11)
    np.testing.assert_array_equal(oa, ob)
    np.testing.assert_array_equal(ia["obstacle"]["center"], ib["obstacle"]["center"])
    np.testing.assert_array_equal(ia["obstacle"]["velocity"], ib["obstacle"]["velocity"])
    oc, _ = a.reset(seed=12)
    assert not np.allclose(oc[3:], oa[3:])
    # the obstacle is not observed: same seed, same observation with or without it
    none_obs, _ = ReachObstacleEnv("none").reset(seed=11)
    np.testing.assert_array_equal(none_obs, oa)


def test_same_seed_and_checkpoint_give_the_same_actions():
    policy = tiny_policy(obs_dim=6, action_dim=3, horizon=8, K=32)
    policy.obs_normalizer.fit(torch.rand(10, 6))
    policy.action_normalizer.fit(torch.rand(10, 3))
    task = get_task("reach-v3")
    runs = []
    for _ in range(2):
        env = ReachTask().make_env("static", max_episode_steps=10)
        (r,) = rollout(task, [env], [4], SamplerController(QueueSampler(policy, seed=9)), record=True, arm_check=False)
        runs.append(np.array(r.trajectory))
    assert runs[0].shape == (10, 6)
    np.testing.assert_array_equal(runs[0], runs[1])


def _expert_collides(kind, speed, seeds):
    task = get_task("reach-v3")
    envs = [task.make_env(kind, obstacle_speed=speed) for _ in seeds]
    res = rollout(task, envs, seeds, ExpertController(task), arm_check=False)
    return float(np.mean([r.collision_steps > 0 for r in res]))


@pytest.mark.parametrize("kind,speed", [("static", 0.0), ("dynamic", 0.2), ("dynamic", 0.6), ("oncoming", 0.3),
                                        ("oncoming", 0.8)])
def test_obstacle_blocks_the_demonstrated_path(kind, speed):
    assert _expert_collides(kind, speed, range(10)) >= 0.8


def test_obstacle_free_expert_succeeds_and_dynamic_obstacle_moves():
    env = ReachObstacleEnv("none")
    obs, _ = env.reset(seed=0)
    for _ in range(100):
        obs, r, term, trunc, info = env.step(expert_target(obs))
        if term:
            break
    assert term and info["success"] and r == 1.0
    dyn = ReachObstacleEnv("dynamic", obstacle_speed=0.4)
    _, info = dyn.reset(seed=0)
    c0 = info["obstacle"]["center"].copy()
    _, _, _, _, info = dyn.step(dyn.tcp)
    np.testing.assert_allclose(np.linalg.norm(info["obstacle"]["center"] - c0), 0.4 * dyn.dt, rtol=1e-9)
    assert dyn.normalized_speed == pytest.approx(0.4 / 0.8) and dyn.max_speed == pytest.approx(0.8)
    # a crossing obstacle moves across the start->goal direction, an oncoming one against it
    onc = ReachObstacleEnv("oncoming", obstacle_speed=0.4)
    for env, want in ((dyn, (-0.3, 0.3)), (onc, (-1.0, -0.9))):
        _, info = env.reset(seed=3)
        u = (env.goal - env.tcp) / np.linalg.norm(env.goal - env.tcp)
        cos = float(info["obstacle"]["velocity"] @ u) / 0.4
        assert want[0] <= cos <= want[1], (env.kind, cos)


def test_truncation_and_bad_input():
    env = ReachObstacleEnv("none", max_episode_steps=3)
    env.reset(seed=0)
    hold = env.tcp
    flags = [env.step(hold)[3] for _ in range(3)]
    assert flags == [False, False, True]
    with pytest.raises(gym.error.ResetNeeded, match="reset"):
        env.step(hold)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"\(3,\)"):
        env.step(np.zeros(4))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([np.nan, 0, 0]))
    for kw, match in [({"obstacle": "wall"}, "obstacle must be one of"), ({"obstacle_speed": -1.0}, "obstacle_speed"),
                      ({"obstacle_radius": 0.0}, "obstacle_radius"), ({"max_episode_steps": 501}, "max_episode_steps")]:
        with pytest.raises(ValueError, match=match):
            ReachObstacleEnv(**kw)


def test_render_shows_a_frame():
    env = ReachObstacleEnv("static", render_mode="rgb_array", render_size=(64, 64))
    env.reset(seed=0)
    frame = env.render()
    env.close()
    assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8 and frame.std() > 0
