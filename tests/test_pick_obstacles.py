"""Grasp-and-lift among unseen obstacles (issue #30, the paper's Section IV-C on MetaWorld's pick-place)."""

import numpy as np
import pytest

from radp_bench.envs.obstacle_bodies import PARKED
from radp_bench.perception import DepthConfig, DepthSensor
from radp_bench.task import get_task


def _run_expert(env, task, seed):
    obs, _ = env.reset(seed=seed)
    contact, done, steps, info = 0, False, 0, {}
    while not done:
        obs, _, term, trunc, info = env.step(task.expert(obs[None])[0])
        contact += bool(info["collision"] or info["arm_collision"])
        done, steps = term or trunc, steps + 1
    return info["success"], contact, steps


def test_obstacles_stand_in_the_obstacle_free_experts_way():
    task = get_task("mw-pick-place-obstacles")
    env = task.make_env("static")
    results = [_run_expert(env, task, s) for s in range(4)]
    assert all(ok for ok, _, _ in results)  # it still lifts the puck to the goal ...
    assert all(c > 0 for _, c, _ in results)  # ... through the obstacles: strict success needs avoidance
    free = task.make_env("none")
    assert _run_expert(free, task, 0)[1] == 0


def test_scenes_are_seeded_and_the_kinds_time_their_obstacles():
    task = get_task("mw-pick-place-obstacles")
    a, b = task.make_env("mixed"), task.make_env("mixed")
    for s in (0, 5):
        oa, ob = a.reset(seed=s)[0], b.reset(seed=s)[0]
        np.testing.assert_array_equal(oa, ob)
        assert [o["shape"] for o in a._obstacles] == [o["shape"] for o in b._obstacles]
        np.testing.assert_array_equal(np.array([o["center"] for o in a._obstacles]),
                                      np.array([o["center"] for o in b._obstacles]))
    env = task.make_env("appear")
    obs, _ = env.reset(seed=1)
    start = min(o["start"] for o in env._obstacles)
    assert start > 0 and len(env.scene()) == 0
    m, d = env.mujoco_env.model, env.mujoco_env.data
    geoms = [int(m.body_geomadr[m.body(n).id]) for n in env.obstacle_bodies.body_names]
    assert all(np.array_equal(d.geom_xpos[g], PARKED) for g in geoms)  # none in the scene yet
    for _ in range(start):
        obs, *_ = env.step(task.expert(obs[None])[0])
    assert len(env.scene()) >= 1 and not all(np.array_equal(d.geom_xpos[g], PARKED) for g in geoms)
    env = task.make_env("vanish")
    obs, _ = env.reset(seed=1)
    stop = max(o["stop"] for o in env._obstacles)
    assert len(env.scene()) >= 1
    for _ in range(stop):
        obs, *_ = env.step(task.expert(obs[None])[0])
    assert len(env.scene()) == 0


def test_contact_is_exact_and_cameras_see_the_obstacles():
    task = get_task("mw-pick-place-obstacles")
    env = task.make_env("static")
    env.reset(seed=2)
    o = env._obstacles[0]
    hand = env.mujoco_env.data.geom("rightpad_geom").xpos.copy()
    o["center"] = hand.copy()  # onto a finger pad: a contact
    env._place()
    assert env._contact()["collision"] and env._contact()["clearance"] < 0
    o["center"] = hand + np.array([0.0, 0.0, 0.5])  # half a metre above it: clear, at the right distance
    env._place()
    c = env._contact()
    assert not c["collision"] and 0.1 < c["clearance"] <= 0.5
    o["center"] = np.array([0.0, 0.75, 0.15])
    env._place()
    sensor = DepthSensor(env.mujoco_env.model, env.mujoco_env.data,
                         DepthConfig(keep=env.obstacle_bodies.body_names, width=128, height=96, voxel=0.0,
                                     budget=10_000, skip_groups=(1,)))
    pts = sensor.read().points
    assert len(pts) > 10 and np.linalg.norm(pts - o["center"], axis=1).max() < 0.2
    m = env.mujoco_env.model
    assert not any(m.body(int(m.geom_bodyid[g])).name.startswith("obstacle") for g in env._near_geoms)


def test_bad_input():
    task = get_task("mw-pick-place-obstacles")
    with pytest.raises(ValueError, match="obstacle kinds"):
        task.make_env("scene-v2")
    env = task.make_env("static")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"\(4,\)"):
        env.step(np.zeros(3))


def test_the_guide_charges_planned_deltas_that_carry_the_hand_into_a_perceived_obstacle():
    import torch

    from radp_bench.guides import GuideSpec

    task = get_task("mw-pick-place-obstacles")
    envs = [task.make_env("static"), task.make_env("static")]
    obs = np.stack([env.reset(seed=s)[0] for env, s in zip(envs, (0, 2), strict=True)])
    for env in envs:  # an obstacle 8 cm straight ahead (+y) of the hand, where the cameras see it
        o = env._obstacles[0]
        o["center"] = env.mujoco_env.data.body("hand").xpos + np.array([0.0, 0.08, 0.0])
        env._place()
    guide = task.guide(GuideSpec(level_weight="none"), envs, None)
    guide.update(None, obs)
    assert int(guide.repel.obstacle_valid.sum(1).min()) > 5  # both clouds seen
    H = 16
    toward = torch.zeros(2, H, 4)
    toward[..., 1] = 0.9  # +y at nearly full speed: 14 cm in 16 steps, through the obstacle
    away = -toward
    c_toward, c_away = guide.term(toward), guide.term(away)
    assert (c_toward > 10 * c_away.clamp_min(1e-9)).all()  # away starts near it, then leaves the margin
    x = (0.4 * toward).requires_grad_(True)  # 6 cm on: up to the seen surface, not through it
    (g,) = torch.autograd.grad(guide.term(x).sum(), x)
    # descending the cost pulls the plan back in -y: its first actions, and the plan as a whole
    assert torch.isfinite(g).all() and (g[:, :4, 1] > 0).all() and (g[..., 1].sum(1) > 0).all()
    assert g[..., 3].abs().max() == 0  # the gripper command is not charged
