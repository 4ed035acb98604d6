"""radp/FrankaPick-v0: the Panda grasping a cube and lifting it, in joint space, with its scripted expert."""

import gymnasium as gym
import numpy as np
import pytest

import radp_bench  # noqa: F401 - registers the environments
from radp_bench.envs.franka_pick import (
    _R_DOWN,
    CUBE_HALF,
    FINGER_OPEN,
    FRANKA_PICK_PERCEPTION,
    GOAL_TOLERANCE,
    PICK_OBS_PARTS,
    FrankaPickEnv,
    franka_ik_down,
    franka_pick_expert,
)
from radp_bench.envs.pick_obstacles import PICK_KINDS
from radp_bench.task import get_task


def _run_expert(env, seed, steps=400, **options):
    obs, info = env.reset(seed=seed, options=options or None)
    trace = [obs]
    for _ in range(steps):
        obs, _, term, trunc, info = env.step(franka_pick_expert(obs))
        trace.append(obs)
        if term or trunc:
            break
    return np.stack(trace), info


def test_the_expert_grasps_the_cube_and_lifts_it_to_the_goal():
    env = gym.make("radp/FrankaPick-v0").unwrapped
    for seed in (0, 1, 2):
        trace, info = _run_expert(env, seed)
        assert info["success"] and info["lifted"], (seed, info)
        cube, goal = trace[-1, 20:23], trace[-1, 17:20]
        assert np.linalg.norm(cube - goal) <= GOAL_TOLERANCE
        # the cube rose with the fingers closed on it (opening about its 5 cm edge), not pushed along the floor
        assert trace[-1, 23] == pytest.approx(2 * CUBE_HALF, abs=0.006)
        assert trace[-1, 24] == 1.0
        assert trace[0, 22] == pytest.approx(CUBE_HALF, abs=1e-3) and trace[-1, 22] > 0.15


def test_without_closing_the_gripper_the_cube_stays_on_the_floor():
    env = FrankaPickEnv()
    obs, _ = env.reset(seed=0)
    for _ in range(400):
        a = franka_pick_expert(obs)
        a[7] = -1.0  # never close: the fingers cannot carry it
        obs, _, term, trunc, info = env.step(a)
        if term or trunc:
            break
    assert not info["success"]
    assert obs[22] == pytest.approx(CUBE_HALF, abs=5e-3)


def test_reset_is_seeded_and_options_place_the_cube_and_goal():
    a, b = FrankaPickEnv(), FrankaPickEnv()
    oa, _ = a.reset(seed=7)
    ob, _ = b.reset(seed=7)
    assert np.array_equal(oa, ob)
    assert not np.array_equal(oa, a.reset(seed=8)[0])
    o, _ = a.reset(seed=7, options={"cube": [0.55, -0.1], "goal": [0.4, 0.2, 0.3]})
    assert np.allclose(o[PICK_OBS_PARTS["cube"]], [0.55, -0.1, CUBE_HALF])
    assert np.allclose(o[PICK_OBS_PARTS["goal"]], [0.4, 0.2, 0.3])
    assert o[PICK_OBS_PARTS["opening"]][0] == pytest.approx(2 * FINGER_OPEN)
    assert o.shape == (31,) and a.observation_space.shape == (31,) and a.action_space.shape == (8,)
    assert np.allclose(o[PICK_OBS_PARTS["to_cube"]], o[PICK_OBS_PARTS["cube"]] - o[PICK_OBS_PARTS["ee"]])
    assert np.allclose(o[PICK_OBS_PARTS["to_goal"]], o[PICK_OBS_PARTS["goal"]] - o[PICK_OBS_PARTS["cube"]])


@pytest.mark.parametrize("options,match", [({"cube": [0.5, 0.0, 0.1]}, "cube"), ({"goal": [400, 0, 300]}, "goal"),
                                           ({"goal": [0.4, np.nan, 0.3]}, "goal"), ({"box": [0, 0]}, "box")])
def test_bad_options_are_refused_by_name(options, match):
    with pytest.raises(ValueError, match=match):
        FrankaPickEnv().reset(seed=0, options=options)


def test_bad_actions_and_arguments_are_refused():
    env = FrankaPickEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"\(8,\)"):
        env.step(np.zeros(7))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.full(8, np.nan))
    with pytest.raises(ValueError, match="obstacle"):
        FrankaPickEnv(obstacle="scene-v2")
    with pytest.raises(ValueError, match="max_episode_steps"):
        FrankaPickEnv(max_episode_steps=0)


def test_the_gripper_command_is_clipped_and_sets_the_fingers():
    env = FrankaPickEnv()
    obs, _ = env.reset(seed=0, options={"cube": [0.6, 0.2]})
    hold = obs[PICK_OBS_PARTS["command"]]
    for _ in range(60):  # close on nothing, with a command beyond the range
        obs, *_ = env.step(np.append(hold, 5.0))
    assert obs[24] == 1.0 and obs[23] < 0.005
    for _ in range(60):
        obs, *_ = env.step(np.append(hold, -1.0))
    assert obs[23] > 2 * FINGER_OPEN - 0.005


def test_top_down_ik_reaches_the_point_pointing_down():
    env = FrankaPickEnv()
    for p in ([0.45, 0.15, 0.045], [0.6, -0.2, 0.3]):
        q, err = franka_ik_down(p)
        assert err < 1e-3
        env.kin.set(q)
        site = env.model.site("end_effector").id
        assert np.allclose(env.kin.d.site_xpos[site], p, atol=1e-3)
        assert np.allclose(env.kin.d.site_xmat[site].reshape(3, 3), _R_DOWN, atol=1e-2)


def test_only_the_fingers_pads_and_the_floor_touch_the_cube():
    env = FrankaPickEnv()
    m = env.model
    cube = m.geom("cube").id
    touching = set()
    for g in range(m.ngeom):
        if g != cube and ((m.geom_contype[g] & m.geom_conaffinity[cube]) or
                          (m.geom_contype[cube] & m.geom_conaffinity[g])):
            touching.add(m.body(m.geom_bodyid[g]).name if m.geom(g).name != "floor" else "floor")
    assert touching == {"panda0_leftfinger", "panda0_rightfinger", "floor"}
    # the floor touches nothing of the arm
    floor = m.geom("floor").id
    for g in range(m.ngeom):
        if g not in (cube, floor):
            assert not ((m.geom_contype[g] & m.geom_conaffinity[floor]) or
                        (m.geom_contype[floor] & m.geom_conaffinity[g])), m.body(m.geom_bodyid[g]).name


def test_the_task_is_registered():
    task = get_task("franka-pick")
    env = task.make_env()
    obs, _ = env.reset(seed=3)
    assert task.expert(obs[None]).shape == (1, 8)
    assert task.part(obs, "cube").shape == (3,)
    assert task.obstacle_kinds == PICK_KINDS


def test_obstacles_stand_on_the_experts_carrying_path_and_are_timed_by_kind():
    env = FrankaPickEnv("static")
    env.reset(seed=5)
    path = env._expert_path(5)
    for o in env._obstacles:
        assert np.linalg.norm(path - o["center"], axis=1).min() < 0.04  # up to 2 cm off the path per axis
        assert np.linalg.norm(o["center"] - env.goal) > 0.06 and o["start"] == 0 and o["stop"] == np.inf
    a, b = FrankaPickEnv("mixed"), FrankaPickEnv("mixed")
    a.reset(seed=11)
    b.reset(seed=11)
    assert [o["shape"] for o in a._obstacles] == [o["shape"] for o in b._obstacles]
    assert all(np.array_equal(o["center"], p["center"]) for o, p in zip(a._obstacles, b._obstacles, strict=True))
    appear = FrankaPickEnv("appear")
    appear.reset(seed=2)
    first = min(o["start"] for o in appear._obstacles)
    assert first > 0 and appear.scene().centers.shape[0] == 0  # nothing there before it is put in the way
    obs = appear._obs()
    for _ in range(first):
        obs, *_ = appear.step(franka_pick_expert(obs))
    assert len(appear.scene().centers) >= 1
    none = FrankaPickEnv("none")
    none.reset(seed=2)
    assert none._obstacles == [] and none.scene().centers.shape[0] == 0


def test_obstacles_keep_the_top_down_grasp_clear_and_the_goal_aside():
    """The draw refuses places within GRASP_CLEARANCE of the open hand at the pre-grasp, half-way down and at the
    grasp (measured here independently, with each obstacle's own shape and orientation, which its bounding sphere
    contains), and goals above the cube; the first draw (grasp_clearance=None) had both."""
    from radp_bench.envs.franka_pick import GOAL_ASIDE, GRASP_CLEARANCE, GRASP_HEIGHT, PRE_GRASP

    def gaps(env):
        probe = FrankaPickEnv("none")
        grasp = env.cube_start + [0.0, 0.0, GRASP_HEIGHT]
        out = []
        for o in env._obstacles:
            probe._obstacles = [dict(o, start=0, stop=np.inf)]
            probe._steps = 0
            probe._place()
            for p in (grasp + [0.0, 0.0, PRE_GRASP], grasp + [0.0, 0.0, PRE_GRASP / 2], grasp):
                probe.data.qpos[probe.kin.qadr] = franka_ik_down(p)[0]
                probe.data.qpos[probe._fingers] = FINGER_OPEN
                probe._mj.mj_kinematics(probe.model, probe.data)
                out.append(probe._distance(probe._gripper_geoms))
        return out

    new, old = FrankaPickEnv("static"), FrankaPickEnv("static", grasp_clearance=None)
    new_gaps, old_gaps, placed = [], [], 0
    for seed in range(12):
        new.reset(seed=seed)
        old.reset(seed=seed)
        assert np.linalg.norm(new.goal[:2] - new.cube_start[:2]) >= GOAL_ASIDE
        placed += len(new._obstacles)
        new_gaps += gaps(new)
        old_gaps += gaps(old)
    assert placed >= 12 and min(new_gaps) >= GRASP_CLEARANCE
    assert min(old_gaps) < GRASP_CLEARANCE  # the first draw put obstacles into the hand's grasp poses
    with pytest.raises(ValueError, match="grasp_clearance"):
        FrankaPickEnv("static", grasp_clearance=1.0)


def test_contact_with_an_obstacle_is_exact_and_counted_for_the_cube_and_the_arm():
    env = FrankaPickEnv("static")
    _, info = env.reset(seed=5)
    assert not info["collision"] and info["clearance"] > 0
    o = env._obstacles[0]
    o["center"] = env.cube.copy()  # an obstacle where the cube is: the cube touches it
    env._place()
    info = env._info()
    assert info["collision"] and info["clearance"] < 0
    o["center"] = env.data.xpos[env.model.body("panda0_link4").id].copy()  # on the elbow: the arm touches it
    env._place()
    info = env._info()
    assert info["arm_collision"] and not info["collision"]


def test_the_cameras_see_the_obstacles_and_nothing_of_the_robot_or_the_cube():
    from radp_bench.perception import PerceivedScenes

    env = FrankaPickEnv("static")
    env.reset(seed=5)
    (scene,) = PerceivedScenes(FRANKA_PICK_PERCEPTION, [env])()
    assert 5 <= len(scene.centers) <= FRANKA_PICK_PERCEPTION.depth.budget
    # every point lies on an obstacle's surface: within its bounding sphere (plus the voxel), far from the cube
    truth = env.scene()
    gaps = np.linalg.norm(scene.centers[:, None] - truth.centers[None], axis=2) - truth.radii[None]
    assert (gaps.min(axis=1) < FRANKA_PICK_PERCEPTION.depth.voxel).all()
    assert np.linalg.norm(scene.centers - env.cube, axis=1).min() > CUBE_HALF


def test_the_guide_charges_the_joint_targets_only_and_a_held_cube_near_an_obstacle():
    import torch

    from radp_bench.presets import radp_franka_pick

    task = get_task("franka-pick")
    env = task.make_env("static")
    obs, _ = env.reset(seed=5)
    guide = task.guide(radp_franka_pick().guide, [env], None)
    guide.update(None, obs[None])
    hold = torch.tensor(np.repeat(obs[None, None, 7:15], 16, axis=1), dtype=torch.float32)
    hold[..., 7] = 1.0
    plan = hold.clone().requires_grad_(True)
    guide.term(plan).sum().backward()
    assert bool((plan.grad[..., 7] == 0).all())  # the gripper command is the policy's
    # the arm holding the cube where the first obstacle stands costs more than holding it in the clear
    q_at, _ = franka_ik_down(env._obstacles[0]["center"] + [0.0, 0.0, 0.02])
    into = hold.clone()
    into[..., :7] = torch.tensor(q_at, dtype=torch.float32)
    assert float(guide.term(into)) > float(guide.term(hold)) + 1.0


def test_the_held_cube_is_guided_only_while_carried_and_the_grasp_zone_silences_the_collisions():
    import dataclasses

    import torch

    from radp_bench.guides import GraspConfig
    from radp_bench.presets import radp_franka_pick

    task = get_task("franka-pick")
    env = task.make_env("static")
    obs, _ = env.reset(seed=5)
    spec = radp_franka_pick().guide
    # the hand's site 2 cm above the first obstacle's centre: a held cube would sit on it
    q_at, _ = franka_ik_down(env._obstacles[0]["center"] + [0.0, 0.0, 0.02])
    plan = torch.tensor(np.repeat(obs[None, None, 7:15], 16, axis=1), dtype=torch.float32)
    plan[..., :7] = torch.tensor(q_at, dtype=torch.float32)

    def cost(spec, obs, env=env):
        guide = task.guide(spec, [env], None)
        guide.update(None, obs[None])
        return float(guide.term(plan))

    lifted = obs.copy()
    lifted[22] = 0.2  # the cube off the floor: carried
    assert task.carries(lifted[None])[0] and not task.carries(obs[None])[0]
    assert cost(spec, lifted) > cost(spec, obs) + 1.0  # the cube's sphere charges only once it is in the hand
    # over the cube and not carrying it: the collision terms charge nothing (the limits stay), elsewhere they do
    clear = task.make_env("none")
    clear.reset(seed=5)
    zoned = dataclasses.replace(spec, grasp=GraspConfig(zone=0.08, anchor=False))
    over = obs.copy()
    over[14:16] = over[20:22] + 0.03
    assert task.in_grasp_zone(over[None], 0.08)[0] and not task.in_grasp_zone(lifted[None], 0.08)[0]
    high = over.copy()
    high[16] = over[22] + 0.12  # waiting at the pre-grasp: inside a zone of any height, not one 6 cm high
    assert task.in_grasp_zone(high[None], 0.08)[0] and not task.in_grasp_zone(high[None], 0.08, 0.06)[0]
    assert task.in_grasp_zone(over[None], 0.08, 0.5)[0]
    assert cost(zoned, over) == pytest.approx(cost(spec, over, clear), rel=1e-6)
    away = over.copy()
    away[14:16] = over[20:22] + 0.2
    assert cost(zoned, away) > cost(spec, away, clear) + 1.0
    # with the anchor, the grasp's own configuration is free: no collision cost holding it, even by an obstacle
    q_grasp = task.joint_anchor(obs[None])[0]
    assert np.linalg.norm(q_grasp - franka_ik_down(obs[20:23] + [0.0, 0.0, 0.02])[0]) < 1e-2
    assert np.allclose(task.joint_anchor(lifted[None])[0], franka_ik_down(np.round(obs[17:20] + [0, 0, 0.02], 3))[0])
    near = dict(env._obstacles[0], center=obs[20:23] + [0.0, 0.0, 0.1])
    env._obstacles = [near]  # an obstacle 10 cm above the cube: beside the hand at its grasp
    env._place()
    env._mj.mj_forward(env.model, env.data)
    at = torch.tensor(np.tile(np.append(q_grasp, -1.0), (1, 16, 1)), dtype=torch.float32)

    there = obs.copy()
    there[0:7] = there[7:14] = q_grasp  # the arm at the grasp (the servo model and the swept segments stay there)

    def collisions(grasp):
        guide = task.guide(dataclasses.replace(spec, grasp=grasp), [env], None)
        guide.update(None, there[None])
        parts = guide.term.breakdown(at)
        return sum(float(v.sum()) for k, v in parts.items() if "collision" in k)

    assert collisions(None) > 1.0 and collisions(GraspConfig(zone=None, anchor=True)) == 0.0
    with pytest.raises(ValueError, match="needs a task with an object to grasp"):
        get_task("franka-reach").guide(dataclasses.replace(spec, perception=None, grasp=GraspConfig()),
                                       [get_task("franka-reach").make_env("static")], None)


def test_render_draws_the_scene_from_its_own_camera():
    env = FrankaPickEnv(render_mode="rgb_array", render_size=(64, 64))
    env.reset(seed=0)
    img = env.render()
    assert img.shape == (64, 64, 3) and img.std() > 0
    assert env._camera.distance == pytest.approx(1.6)  # the pick's view, not the reach task's
    assert FrankaPickEnv().render() is None


def test_leading_keeps_the_first_values_of_each_action_with_their_gradient():
    import torch

    from radp_guide import Leading

    m = Leading(7, 8)
    x = torch.randn(2, 5, 8, dtype=torch.float64, requires_grad=True)
    assert torch.equal(m(x), x[..., :7])
    assert torch.autograd.gradcheck(lambda t: m(t).square().sum(), (x,))
    for bad in ((0, 8), (8, 8), (7, True)):
        with pytest.raises(ValueError):
            Leading(*bad)
    with pytest.raises(ValueError, match=r"\(B, H, 8\)"):
        m(torch.zeros(2, 5, 7))


def test_the_shipped_policy_grasps_and_lifts_in_the_example():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
    import franka_pick

    ok, steps = franka_pick.main(seed=30000, out_dir=None)  # the episode of docs/img/franka_pick.gif
    assert ok and 100 < steps < 400


def test_the_franka_reach_guide_refuses_perception_it_cannot_have():
    from radp_bench.guides import GuideSpec
    from radp_bench.perception import PerceptionConfig
    from radp_guide import JointConfig

    task = get_task("franka-reach")
    env = task.make_env("static")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="GuideSpec.perception"):
        task.guide(GuideSpec(avoid=None, joint=JointConfig(), perception=PerceptionConfig()), [env], None)
