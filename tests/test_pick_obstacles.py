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
    # away starts near it (the +y finger 3.5 cm from it), then leaves the margin
    assert (c_toward > 5 * c_away.clamp_min(1e-9)).all()
    x = (0.4 * toward).requires_grad_(True)  # 6 cm on: up to the seen surface, not through it
    (g,) = torch.autograd.grad(guide.term(x).sum(), x)
    # descending the cost pulls the plan back in -y: its first actions, and the plan as a whole
    assert torch.isfinite(g).all() and (g[:, :4, 1] > 0).all() and (g[..., 1].sum(1) > 0).all()
    assert g[..., 3].abs().max() == 0  # the gripper command is not charged


def _surface(m, d, g):
    """Points on geom g's surface (world, metres): a mesh's vertices, a box's corners, a cylinder's rims."""
    R, c, t, s = d.geom_xmat[g].reshape(3, 3), d.geom_xpos[g], m.geom_type[g], m.geom_size[g]
    if t == 7:  # mesh
        a, n = m.mesh_vertadr[m.geom_dataid[g]], m.mesh_vertnum[m.geom_dataid[g]]
        return m.mesh_vert[a : a + n] @ R.T + c
    if t == 6:  # box
        return np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)]) * s @ R.T + c
    ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)  # cylinder
    ring = np.stack([s[0] * np.cos(ang), s[0] * np.sin(ang), np.zeros(16)], 1)
    return np.concatenate([ring + [0, 0, s[1]], ring - [0, 0, s[1]]]) @ R.T + c


def test_the_guided_body_points_cover_the_gripper_and_a_held_puck():
    """Every surface point of the fingers, pads, rail and held puck lies within 3.7 cm of a body point, the hand's
    within 5.5 cm, open (reaching) and closed on the puck (carrying), as the expert moves."""
    task = get_task("mw-pick-place-obstacles")
    body = np.array(task.GUIDED_OFFSETS)
    env = task.make_env("none", terminate_on_success=False)
    obs, _ = env.reset(seed=0)
    m, d = env.mujoco_env.model, env.mujoco_env.data
    worst = {}
    for _ in range(90):
        obs, *_ = env.step(task.expert(obs[None])[0])
        held = obs[6] > 0.03
        for g in range(m.ngeom):
            name = m.body(m.geom_bodyid[g]).name
            part = {"hand": "gripper", "rightclaw": "gripper", "leftclaw": "gripper", "rightpad": "gripper",
                    "leftpad": "gripper", "obj": "gripper" if held else None, "right_hand": "hand"}.get(name)
            if part is None:
                continue
            p = _surface(m, d, g) - obs[:3]
            gap = np.sqrt(((p[:, None] - body[None]) ** 2).sum(-1)).min(1).max()
            worst[part] = max(worst.get(part, 0.0), float(gap))
    assert held  # the expert carries the puck by now: its surface was checked
    assert worst["gripper"] < 0.037 and worst["hand"] < 0.055, worst


def test_the_grasp_is_left_to_the_policy_and_costs_only_beyond_the_grasp_and_the_goal():
    import torch

    from radp_bench.guides import GraspConfig, GuideSpec, SceneGuide

    task = get_task("mw-pick-place-obstacles")
    obs = np.zeros((3, 39))
    obs[:, 4:7] = [0.0, 0.7, 0.02]  # the puck resting
    obs[:, -3:] = [0.1, 0.85, 0.2]  # the goal
    obs[0, 0:3] = [0.03, 0.72, 0.1]  # 3.6 cm beside the puck: in a zone of 8 cm
    obs[1, 0:3] = [0.12, 0.7, 0.1]  # 12 cm away: outside
    obs[2, 0:3], obs[2, 4:7] = [0.0, 0.7, 0.1], [0.0, 0.7, 0.06]  # the puck lifted: never in the zone
    assert task.in_grasp_zone(obs, 0.08).tolist() == [True, False, False]
    assert task.in_grasp_zone(obs, 0.08, height=0.05).tolist() == [False, False, False]  # 8 cm above the puck
    assert task.in_grasp_zone(obs, 0.08, height=0.1).tolist() == [True, False, False]
    anchor = task.guide_anchor(obs)
    np.testing.assert_allclose(anchor[0], [0.0, 0.7, 0.055])  # the tcp at its grasp of the resting puck ...
    np.testing.assert_allclose(anchor[2], [0.1, 0.85, 0.235])  # ... and at the goal, the puck held

    envs = [task.make_env("static") for _ in range(2)]
    real = np.stack([env.reset(seed=s)[0] for env, s in zip(envs, (0, 2), strict=True)])
    for env in envs:  # an obstacle 8 cm beside the hand, where the cameras see it
        env._obstacles[0]["center"] = env.mujoco_env.data.body("hand").xpos + np.array([0.0, 0.08, 0.0])
        env._place()
    real[0, 4:7] = [*real[0, 0:2], 0.02]  # env 0: as if the hand were over the resting puck (in the zone) ...
    real[1, 4:7] = [real[1, 0] + 0.2, real[1, 1], 0.02]  # ... env 1: 20 cm from it
    guide = task.guide(GuideSpec(level_weight="none", grasp=GraspConfig(zone=0.08, anchor=False)), envs, None)
    guide.update(None, real)
    toward = torch.zeros(2, 16, 4)
    toward[..., 1] = 0.9
    cost = guide.term(toward)
    assert cost[0] == 0 and cost[1] > 0  # the zone charges nothing; elsewhere the obstacle does
    assert guide.shield is None or guide._spheres.centers[0].abs().max() < 10  # the filter still has the points
    with pytest.raises(ValueError, match="GraspConfig.zone must be None or in"):
        GraspConfig(zone=0.0)
    with pytest.raises(ValueError, match="GraspConfig.height must be None or in"):
        GraspConfig(height=-0.1)
    with pytest.raises(ValueError, match="GuideSpec.grasp is for tasks that grasp an object"):
        SceneGuide(GuideSpec(grasp=GraspConfig()), get_task("reach-v3"), [], 0.0125, 1.0)


def test_a_puck_held_in_the_closed_gripper_is_carried_even_on_the_table():
    task = get_task("mw-pick-place-obstacles")
    obs = np.zeros((4, 39))
    obs[:, 4:7] = [0.0, 0.7, 0.02]  # the puck on the table
    obs[:, 0:3] = [0.0, 0.7, 0.055]  # the tcp at its grasp
    obs[:, -3:] = [0.05, 0.88, 0.06]  # a low goal (behind a wall: the policy slides the puck there)
    obs[:, 3] = [1.0, 0.44, 0.44, 1.0]  # open / closed on it / closed / open
    obs[2, 0:3] = [0.0, 0.65, 0.055]  # closed, but 5 cm from the puck: not holding it
    obs[3, 4:7], obs[3, 0:3] = [0.0, 0.7, 0.06], [0.0, 0.7, 0.095]  # lifted (the gripper reads open): carried
    assert task.carries(obs).tolist() == [False, True, False, True]
    assert task.in_grasp_zone(obs, 0.08).tolist() == [True, False, True, False]
    anchor = task.guide_anchor(obs)
    np.testing.assert_allclose(anchor[0], [0.0, 0.7, 0.055])  # still the grasp ...
    np.testing.assert_allclose(anchor[1], [0.05, 0.88, 0.095])  # ... the goal once held


def test_the_line_of_sight_to_the_goal_steers_a_carried_puck_over_the_wall():
    import torch

    from radp_bench.guides import GuideSpec
    from radp_guide.recipe import AvoidConfig, RepelConfig, SightConfig

    task = get_task("pick-place-wall-v3")
    env = task.make_env("wall")
    obs, _ = env.reset(seed=0)
    obs = obs[None].copy()
    obs[0, 0:3], obs[0, 3] = [0.0, 0.62, 0.055], 0.44  # the puck held on the table, 12 cm before the wall
    obs[0, 4:7], obs[0, -3:] = [0.0, 0.62, 0.02], [0.0, 0.88, 0.06]  # the goal low behind it (top 0.12 m)
    costs, grads = {}, {}
    for name, sight in (("points", None), ("sight", SightConfig())):
        avoid = AvoidConfig(repel=RepelConfig(margin=0.025), sight=sight, arm=None, shield=None)
        spec = GuideSpec(level_weight="none", avoid=avoid)
        guide = task.guide(spec, [env], None)
        guide.update(None, obs)
        assert guide.repel.obstacle_valid.sum() > 5  # the wall is seen
        x = torch.zeros(1, 16, 4, requires_grad=True)  # the hand held where it is
        cost = guide.term(x)
        (g,) = torch.autograd.grad(cost.sum(), x)
        costs[name], grads[name] = float(cost.sum()), g
    assert costs["points"] == 0  # 12 cm from the wall: nothing within the repulsion's margin of the body points
    assert costs["sight"] > 0  # the line to the goal crosses the wall
    # descending the cost lifts the plan (the wall's top is nearer than its ends) and holds the gripper command
    assert grads["sight"][..., 2].sum() < 0 and grads["sight"][..., 3].abs().max() == 0
    assert torch.isfinite(grads["sight"]).all()


def test_pick_place_wall_is_metaworlds_wall_in_the_grasp_and_lifts_spaces():
    task = get_task("pick-place-wall-v3")
    assert task.checkpoint_task == "mw-pick-place-obstacles"  # evaluated with the wall-free task's policies
    assert task.obstacle_kinds == ("wall",)
    with pytest.raises(ValueError, match="obstacle"):
        task.make_env("static")
    env = task.make_env("wall")
    obs, info = env.reset(seed=3)
    assert obs.shape == (39,) and not info["collision"]
    # puck and goal inside pick-place-v3's ranges (the policy's training range)
    assert -0.1 <= obs[4] <= 0.1 and 0.6 <= obs[5] <= 0.7 and -0.1 <= obs[36] <= 0.1 and 0.8 <= obs[37] <= 0.9
    ok, contact, _ = _run_expert(env, task, 3)  # MetaWorld's wall expert lifts the puck over it
    assert ok and contact == 0
    # cameras see the wall: its points lie on its box (24 x 2 x 12 cm at (0.10, 0.75, 0.06))
    pts = DepthSensor(env.mujoco_env.model, env.mujoco_env.data,
                      DepthConfig(keep=env.obstacle_bodies.body_names, width=96, height=72, voxel=0.0,
                                  budget=10_000, skip_groups=(1,))).read().points
    assert len(pts) > 10
    assert np.all(np.abs(pts - [0.10, 0.75, 0.06]) <= np.array([0.12, 0.01, 0.06]) + 1e-3)


def _drive_into_the_wall(env) -> tuple[int, int, float]:
    """Seed 0 of pick-place-wall: the hand down to 8 cm, then straight on through the wall (y = 0.74-0.76, top
    0.12 m). Returns (steps the gripper touched it, steps the gripper or the arm did, the hand's largest y in m)."""
    obs, _ = env.reset(seed=0)
    gripper, any_part, y = 0, 0, []
    for t in range(120):
        target = np.array([0.05, obs[1], 0.08]) if t < 40 else np.array([0.05, 0.9, 0.08])
        obs, _, _, _, info = env.step(np.r_[np.clip(10 * (target - obs[:3]), -1, 1), -1.0])
        gripper += bool(info["collision"])
        any_part += bool(info["collision"] or info["arm_collision"])
        y.append(obs[1])
    return gripper, any_part, max(y)


def test_the_wall_collides_and_every_touch_is_counted():
    _, touches, y_max = _drive_into_the_wall(get_task("pick-place-wall-v3").make_env("wall"))
    assert touches > 10  # pressed against it, step after step
    assert y_max < 0.76  # and it held: the hand did not pass through


def test_button_press_wall_blocks_the_wall_free_expert_and_the_cameras_see_its_nested_geoms():
    task, free = get_task("button-press-wall-v3"), get_task("mw-button-press-v3")
    assert task.checkpoint_task == "mw-button-press-v3"
    env = task.make_env("wall")
    env.reset(seed=1)  # a button at x = 0.045, behind the wall (x 0-0.2 m)
    box = env.mujoco_env.obj_init_pos
    assert 0.0 < box[0] <= 0.05 and 0.85 <= box[1] <= 0.9  # inside button-press-v3's button range
    assert _run_expert(env, free, 1)[1] > 0  # the wall-free expert lowers the hand, then drives into the wall
    # the wall's geoms sit in an unnamed child of the body "wall": kept through the subtree
    pts = DepthSensor(env.mujoco_env.model, env.mujoco_env.data,
                      DepthConfig(keep=env.obstacle_bodies.body_names, cameras=("corner4", "corner"), width=96,
                                  height=72, voxel=0.0, budget=10_000, skip_groups=(1,))).read().points
    assert len(pts) > 10
    assert np.all(np.abs(pts - [0.10, 0.60, 0.075]) <= np.array([0.10, 0.01, 0.075]) + 1e-3)
    with pytest.raises(ValueError, match="grasp"):  # nothing to grasp: GuideSpec.grasp must be None
        from radp_bench.evaluate import preset

        task.guide(preset("pick-place").radp.guide, [env], None)


def test_a_passable_wall_still_counts_every_touch_and_the_press_feasibility_verdict():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from press_feasibility import press_clearance

    env = get_task("pick-place-wall-v3").make_env("wall")
    env.set_wall_collides(False)  # a reset keeps the setting: the same drive now passes, and every touch counts
    touches, _, y_max = _drive_into_the_wall(env)
    assert y_max > 0.8 and touches > 5
    env.set_wall_collides(True)
    assert _drive_into_the_wall(env)[2] < 0.76  # held again

    press = get_task("button-press-wall-v3").make_env("wall")
    press.set_wall_collides(False)
    ok_behind, c_behind = press_clearance(press, 1, 0.0)  # seed 1: the button at x = 0.045, behind the wall
    ok_beside, c_beside = press_clearance(press, 0, 0.0)
    assert press.reset(seed=0)[0][4] < -0.02  # seed 0's button is beside the wall's free end (x = 0)
    assert ok_behind and c_behind < 0  # pressed only through the wall: the policy's posture does not fit
    assert ok_beside and c_beside > 0.01


def test_the_wall_example_carries_the_puck_over_the_wall_from_the_cameras_alone():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
    import wall_pick

    ok, steps, contact = wall_pick.main(seed=10000)  # the episode of docs/img/wall_pick.gif
    assert ok and contact == 0 and 20 < steps < 500


def test_the_delta_tasks_model_of_the_next_observation_tracks_the_simulator():
    task = get_task("pick-place-wall-v3")
    env = task.make_env("wall")
    assert task.ACTION_SCALE == env.mujoco_env.action_scale  # MetaWorld's own metres per unit action
    obs, _ = env.reset(seed=0)
    a = np.array([0.5, -0.3, 0.8, 1.0])
    for _ in range(5):  # a steady motion: the hand moves about action_scale * a per tick
        obs, *_ = env.step(a)
    nxt, *_ = env.step(a)
    pred = task.predict_obs(obs[None], a[None])[0]
    assert np.allclose(pred[18:36], obs[0:18])  # the previous frame is the current one
    assert np.allclose(pred[3:], np.r_[obs[3:18], obs[0:18], obs[36:]])  # gripper, puck (not carried), goal stay
    err_model, err_still = np.linalg.norm(pred[:3] - nxt[:3]), np.linalg.norm(obs[:3] - nxt[:3])
    assert err_model < 0.3 * err_still  # far nearer the simulator's next hand than holding it still
    held = obs.copy()
    held[3], held[4:7] = 0.44, held[0:3] + [0.0, 0.0, -0.01]  # closed on a lifted puck: it is carried
    moved = task.predict_obs(held[None], a[None])[0]
    assert np.allclose(moved[4:7] - held[4:7], 0.01 * a[:3])
    press = get_task("button-press-wall-v3")  # nothing is carried there
    assert np.allclose(press.predict_obs(held[None], a[None])[0][4:7], held[4:7])
    with pytest.raises(ValueError, match="obs must be"):
        task.predict_obs(obs[None, :10], a[None])
