"""The Franka Panda joint-space task: model, FK, the arm's sphere fit, the env's rules, the expert, the scenes and
the joint-space guide."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from radp_bench.envs.franka_reach import (
    CONTROL_DT,
    FRANKA_JOINTS,
    FRANKA_SERVO_A,
    FRANKA_SERVO_B,
    FRANKA_VMAX,
    READY,
    FrankaReachEnv,
    fit_servo,
    franka_chain,
    franka_expert,
    franka_ik,
    franka_link_spheres,
    franka_model,
    joint_ranges,
    servo_data,
)
from radp_bench.envs.mujoco_shapes import BodyShapes, fitted_spheres, surface_points
from radp_bench.guides import GuideSpec
from radp_bench.rollout import ExpertController, rollout
from radp_bench.task import get_task
from radp_guide import (
    AvoidConfig,
    ForwardKinematics,
    JointCollision,
    JointConfig,
    JointLimits,
    LinkSpheres,
    ServoModel,
    SmoothConfig,
    Spheres,
)


def _joint(**kw) -> GuideSpec:
    """An unweighted joint-space guide."""
    return GuideSpec(avoid=None, joint=JointConfig(**kw), level_weight="none")


@pytest.fixture(scope="module")
def env():
    return FrankaReachEnv("none")


def _random_q(rng, n):
    low, high = joint_ranges()
    return rng.uniform(low + 0.1, high - 0.1, size=(n, 7))


def test_chain_fk_matches_mujoco_to_1e6():
    import mujoco

    m = franka_model()
    d = mujoco.MjData(m)
    chain = franka_chain(torch.float64)
    assert tuple(chain.get_joint_parameter_names()) == FRANKA_JOINTS
    qs = _random_q(np.random.default_rng(0), 20)
    tf = chain.forward_kinematics(torch.tensor(qs), end_only=False)
    qadr = [m.jnt_qposadr[m.joint(j).id] for j in FRANKA_JOINTS]
    for i, q in enumerate(qs):
        d.qpos[:] = 0
        d.qpos[qadr] = q
        mujoco.mj_kinematics(m, d)
        for k in range(8):
            name = f"panda0_link{k}"
            err = np.abs(tf[name].get_matrix()[i, :3, 3].numpy() - d.body(name).xpos).max()
            assert err < 1e-6, (name, err)
            rot = np.abs(tf[name].get_matrix()[i, :3, :3].numpy() - d.body(name).xmat.reshape(3, 3)).max()
            assert rot < 1e-5, (name, rot)  # the MJCF round trip keeps quaternions to ~1e-6


def test_fitted_spheres_cover_a_convex_shape_and_are_tighter_than_its_box():
    m = franka_model()
    shapes = BodyShapes(m, "panda0_link1", collision_only=True)
    shape = shapes.shapes.shapes[0]
    c, r = fitted_spheres(shape)
    pts = surface_points(shape, per_triangle=10)
    inside = (np.linalg.norm(pts[:, None] - c[None], axis=-1) - r[None] <= 1e-9).any(1)
    assert inside.mean() > 0.995  # the fit's own points are all inside; fresh surface samples nearly all
    v = np.asarray(shape.params[0])
    half_diag = np.linalg.norm(v.max(0) - v.min(0)) / 2
    assert r.max() < 0.7 * half_diag  # far tighter than one sphere around the bounding box


def test_link_spheres_enclose_the_collision_meshes_in_any_pose():
    """Every surface point of every collision geom of link1..hand/fingers lies inside (or within 5 mm of) a sphere
    that FK puts there, in random poses: the guide's arm model is conservative."""
    import mujoco

    m = franka_model()
    d = mujoco.MjData(m)
    shapes = BodyShapes(m, "panda0_link1", collision_only=True)
    spheres = LinkSpheres(ForwardKinematics(franka_chain(torch.float64), link="panda0_link7"), franka_link_spheres())
    qadr = [m.jnt_qposadr[m.joint(j).id] for j in FRANKA_JOINTS]
    for q in _random_q(np.random.default_rng(1), 4):
        d.qpos[:] = 0
        d.qpos[qadr] = q
        mujoco.mj_kinematics(m, d)
        p, r = spheres(torch.tensor(q).view(1, 1, 7))
        p, r = p[0, 0].numpy(), r.reshape(-1).numpy()
        worst = 0.0
        for g, shape in zip(shapes.geom_ids, shapes.shapes.shapes, strict=True):
            if shape.kind != "convex":
                continue
            pts = surface_points(shape) @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g]
            outside = (np.linalg.norm(pts[:, None] - p[None], axis=-1) - r[None]).min(1)
            worst = max(worst, float(outside.max()))
        assert worst < 0.005, worst


def test_joint_collision_with_link_spheres_gradcheck_float64():
    fk = ForwardKinematics(franka_chain(torch.float64), link="panda0_link7")
    ls = {k: v for k, v in franka_link_spheres().items() if k in ("panda0_link4", "panda0_link7")}
    q0 = torch.tensor(READY, dtype=torch.float64)
    with torch.no_grad():
        centre = LinkSpheres(fk, ls)(q0.view(1, 1, 7))[0][0, 0, 0]  # a sphere of link4 at the ready pose
    obs = Spheres(centre.view(1, 3) + torch.tensor([[0.0, 0.0, 0.12]], dtype=torch.float64),
                  torch.tensor([0.05], dtype=torch.float64))
    term = JointCollision(obs, fk=fk, link_spheres=ls, margin=0.08)
    q = (q0 + 0.05 * torch.randn(1, 3, 7, dtype=torch.float64, generator=torch.Generator().manual_seed(0)))
    assert term(q).item() > 0  # the test exercises the active part of the hinge
    torch.autograd.gradcheck(lambda x: term(x), (q.requires_grad_(),))


def test_joint_limits_term():
    low, high = np.array([-1.0, -2.0]), np.array([1.0, 0.5])
    t = JointLimits(low, high, margin=0.1)
    inside = torch.tensor([[[0.0, 0.0], [0.85, -1.85]]])
    assert torch.equal(t(inside), torch.zeros(1))
    out = torch.tensor([[[0.95, 0.0]]])
    assert t(out).item() == pytest.approx(((0.95 - 0.9) / 0.05) ** 2)
    with pytest.raises(ValueError, match="wider than 2 \\* margin"):
        JointLimits(low, high, margin=1.3)


def test_env_spaces_clipping_and_bad_input(env):
    obs, info = env.reset(seed=3)
    assert obs.shape == (20,) and env.action_space.shape == (7,)
    np.testing.assert_allclose(obs[:7], obs[7:14])  # at rest at the start: q == command
    np.testing.assert_allclose(obs[14:17], env.hand)
    np.testing.assert_allclose(obs[17:], env.goal)
    start = obs[7:14].copy()
    obs, *_ = env.step(start + 1.0)  # far beyond one step's reach: limited by Franka's velocity limits
    np.testing.assert_allclose(obs[7:14], start + FRANKA_VMAX * CONTROL_DT)
    low, high = joint_ranges()
    for _ in range(200):  # push joint 4 against its upper limit: the command is clipped to the range
        obs, _, _, _, info = env.step(np.where(np.arange(7) == 3, 10.0, obs[7:14]))
        assert not info["limit_violation"]
    assert obs[10] == pytest.approx(high[3])
    with pytest.raises(ValueError, match="\\(7,\\) joint position targets in radians"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.full(7, np.nan))
    fresh = FrankaReachEnv()
    with pytest.raises(gym.error.ResetNeeded):
        fresh.step(READY)


def test_env_seeding_and_goal_override(env):
    a, _ = env.reset(seed=11)
    b, _ = FrankaReachEnv().reset(seed=11)
    np.testing.assert_array_equal(a, b)
    goal = np.array([0.5, 0.1, 0.4])
    c, _ = env.reset(seed=11, options={"goal": goal})
    np.testing.assert_array_equal(c[17:], goal)
    assert gym.make("radp/FrankaReach-v0").unwrapped.__class__ is FrankaReachEnv


def test_ik_and_expert_reach_every_goal_without_limit_violations():
    task = get_task("franka-reach")
    envs = [task.make_env("none") for _ in range(8)]
    res = rollout(task, envs, list(range(8)), ExpertController(task), method="expert")
    assert all(r.strict_success for r in res), [r.failure for r in res]
    assert max(r.steps for r in res) <= 150
    assert all(r.limit_violation_steps == 0 for r in res)
    q, err = franka_ik(np.array([0.5, -0.2, 0.3]))
    assert err < 1e-3
    q2, _ = franka_ik(np.array([0.5, 0.3, 0.3]))
    assert np.linalg.norm(q - q2) > 0.5  # goals left and right ask for different postures
    obs = np.concatenate([READY, READY, np.zeros(3), [0.5, -0.2, 0.3]])
    step = franka_expert(obs) - READY
    assert (np.abs(step) <= FRANKA_VMAX * CONTROL_DT + 1e-12).all()


@pytest.mark.parametrize("kind", ["static", "moving"])
def test_scenes_block_the_expert_but_leave_start_and_goal_clear(kind):
    task = get_task("franka-reach")
    envs = [task.make_env(kind) for _ in range(6)]
    res = rollout(task, envs, list(range(200, 206)), ExpertController(task), method="expert", obstacle=kind)
    assert sum(r.arm_collision_steps > 0 for r in res) >= 5  # the scenes lie on the expert's motion
    for s, e in zip(range(200, 206), envs, strict=True):
        e.reset(seed=s)
        assert 1 <= len(e.scene()) <= 3
        assert not e.arm_clearance().collision  # clear at the start
        assert np.all(np.linalg.norm(e.scene().centers - e.goal, axis=1) - e.scene().radii >= 0.03)


def test_joint_scene_guide_repels_and_updates(env):
    task = get_task("franka-reach")
    obs, _ = env.reset(seed=5, options={"goal": np.array([0.5, 0.0, 0.4])})
    hand = env.hand
    from radp_bench.task import SphereScene

    scene = SphereScene(hand[None] + [[0.0, 0.0, 0.06]], np.array([0.05]), np.zeros((1, 3)))
    g = task.joint_guide(_joint(), [scene])
    g.update([scene], obs[None])
    q = torch.tensor(np.tile(obs[:7], (1, 16, 1)), dtype=torch.float32, requires_grad=True)
    cost = g.term(q)
    assert cost.item() > 0
    (grad,) = torch.autograd.grad(cost.sum(), q)
    assert torch.isfinite(grad).all() and grad.abs().max() > 0
    far = SphereScene(np.array([[3.0, 3.0, 3.0]]), np.array([0.05]), np.zeros((1, 3)))
    g.update([far], obs[None])
    assert g.term(q.detach()).item() == 0.0  # compact support: nothing near, no cost (inside limits, slow)


def test_joint_collision_swept_charges_the_segment_from_the_measured_configuration():
    """Both end configurations clear, the straight joint-space segment between them through a sphere: only the swept
    check sees it (a lagging position-controlled arm passes there), and its gradient checks in float64."""
    fk = ForwardKinematics(franka_chain(torch.float64), link="panda0_link7")
    ls = franka_link_spheres()
    q0 = torch.tensor(READY, dtype=torch.float64)
    q1 = q0.clone()
    q1[0] += 1.0  # swing the base by 1 rad
    mid = q0.clone()
    mid[0] += 0.5
    with torch.no_grad():
        hand_mid = LinkSpheres(fk, ls)(mid.view(1, 1, 7))[0][0, 0, -1]  # a hand sphere half-way
    obs = Spheres(hand_mid.view(1, 3), torch.tensor([0.03], dtype=torch.float64))
    plain = JointCollision(obs, fk=fk, link_spheres=ls, margin=0.02)
    swept = JointCollision(obs, fk=fk, link_spheres=ls, margin=0.02, swept=1, swept_samples=3, measured=q0)
    traj = q1.view(1, 1, 7).repeat(1, 2, 1)
    assert plain(traj).item() == 0.0 and swept(traj).item() > 0
    swept.update(measured=q1)  # already there: nothing swept
    assert swept(traj).item() == 0.0
    with pytest.raises(ValueError, match="measured must be"):
        swept.update(measured=torch.zeros(3))
    swept.update(measured=q0)
    x = (q1 - 0.4 * (q1 - q0)).view(1, 1, 7).repeat(1, 2, 1).requires_grad_(True)
    assert swept(x).item() > 0
    torch.autograd.gradcheck(lambda t: swept(t), (x,))


def test_joint_collision_anchor_charges_only_beyond_the_anchor_configuration():
    """A sphere at the hand of configuration qa: with anchor qa every pair is charged only what it costs beyond its
    cost at qa (relu, pair by pair, against a plain term's pairs), the swept segments too; gradcheck in float64."""
    from radp_guide.geometry import squared_hinge

    fk = ForwardKinematics(franka_chain(torch.float64), link="panda0_link7")
    ls = franka_link_spheres()
    qa = torch.tensor(READY, dtype=torch.float64)
    with torch.no_grad():
        p_a, r_a = LinkSpheres(fk, ls)(qa.view(1, 1, 7))
    obs = Spheres(p_a[0, 0, -1].view(1, 3) + torch.tensor([0.0, 0.0, 0.04], dtype=torch.float64),
                  torch.tensor([0.03], dtype=torch.float64))
    plain = JointCollision(obs, fk=fk, link_spheres=ls, margin=0.03)
    anchored = JointCollision(obs, fk=fk, link_spheres=ls, margin=0.03, anchor=qa)
    at = qa.view(1, 1, 7).repeat(1, 3, 1)
    assert plain(at).item() > 0 and anchored(at).item() == 0.0  # the anchor's own cost is free
    q = qa.clone()
    q[1] += 0.08  # the arm leans on into the sphere: only the extra is charged
    traj = torch.stack([qa, q]).view(1, 2, 7)
    with torch.no_grad():
        p, r = LinkSpheres(fk, ls)(traj)
        c, R = obs.predicted(2, traj)

        def hinges(p, c):
            gap = (p.unsqueeze(3) - c.unsqueeze(2)).norm(dim=-1) - r.reshape(1, 1, -1, 1) - R.reshape(1, 1, 1, -1)
            return squared_hinge(0.03 - gap, 0.03)

        free = hinges(p_a, c[:, :1])
        want = torch.relu(hinges(p, c) - free).sum((-1, -2))
    got = anchored.per_step(traj)
    np.testing.assert_allclose(got.numpy(), want.numpy(), rtol=1e-9, atol=1e-12)
    assert 0 < got[0, 1] < plain.per_step(traj)[0, 1]
    swept = JointCollision(obs, fk=fk, link_spheres=ls, margin=0.03, swept=1, measured=qa, anchor=qa)
    assert swept(at).item() == 0.0  # the segments from the anchor to itself are free as well
    q2 = qa.clone()
    q2[1] += 0.04
    x = torch.stack([q2, q]).view(1, 2, 7).requires_grad_(True)  # off the anchor's kink (relu at exactly 0)
    assert swept(x).item() > 0
    torch.autograd.gradcheck(lambda t: swept(t), (x,))
    anchored.update(anchor=q.view(1, 7))
    assert anchored.per_step(traj)[0, 1].item() == 0.0
    with pytest.raises(ValueError, match="anchor must be a configuration"):
        anchored.update(anchor=torch.zeros(3))


def test_strict_success_fails_on_a_joint_limit_violation(monkeypatch):
    """An episode whose env reports a joint outside its range at any step is not a strict success, however it ends."""
    task = get_task("franka-reach")
    env = task.make_env("none")
    info_fn = env._info

    def violating():
        info = info_fn()
        info["limit_violation"] = env._steps == 3
        return info

    monkeypatch.setattr(env, "_info", violating)
    (r,) = rollout(task, [env], [4], ExpertController(task), method="expert")
    assert r.goal_reached and r.success and r.limit_violation_steps == 1
    assert not r.strict_success and r.strict_failure == "joint limit"
    assert task.guide(_joint(), [env], None).term is not None
    with pytest.raises(ValueError, match="is joint space"):  # a Cartesian avoidance is refused, not ignored
        task.guide(GuideSpec(), [env], None)
    reach = get_task("reach-v3")
    r_env = reach.make_env("static")
    r_env.reset(seed=0)
    with pytest.raises(ValueError, match="is Cartesian"):
        reach.guide(_joint(), [r_env], None)


def test_env_rejects_bad_options_and_arguments(env):
    with pytest.raises(ValueError, match="finite \\(3,\\) position in metres"):
        env.reset(seed=0, options={"goal": [0.5, 0.1]})
    with pytest.raises(ValueError, match="finite \\(3,\\) position in metres"):
        env.reset(seed=0, options={"goal": [0.5, np.nan, 0.3]})
    with pytest.raises(ValueError, match="millimetres"):
        env.reset(seed=0, options={"goal": [500.0, 100.0, 300.0]})
    with pytest.raises(ValueError, match="obstacle must be one of"):
        FrankaReachEnv("dynamic")
    with pytest.raises(ValueError, match="scene must be a SceneConfig"):
        FrankaReachEnv("static", scene={"n_max": 2})
    with pytest.raises(ValueError, match="max_episode_steps"):
        FrankaReachEnv(max_episode_steps=0)


def test_servo_model_of_the_panda_is_the_fit_and_predicts_where_the_arm_goes():
    """The shipped coefficients are the fit (rerun here); on other episodes the model predicts the configuration 16
    steps ahead from the commands to a small fraction of how far the commands are from it (the lag)."""
    a, b = fit_servo()  # the shipped numbers are this fit, rounded to 3 decimals
    assert np.abs(a - FRANKA_SERVO_A).max() < 6e-4 and np.abs(b - FRANKA_SERVO_B).max() < 6e-4
    q, c = servo_data(seeds=range(100, 104))
    servo = ServoModel(torch.tensor(FRANKA_SERVO_A), torch.tensor(FRANKA_SERVO_B))
    H, err_model, err_cmd = 16, [], []
    for t in range(1, len(q) - H - 1):
        if not (np.isfinite(q[t - 1 : t + H + 1]).all() and np.isfinite(c[t : t + H]).all()):
            continue
        servo.set_state(torch.tensor(q[t]), torch.tensor(q[t - 1]))
        pred = servo(torch.tensor(c[t : t + H])[None])[0].numpy()
        err_model.append(np.abs(pred - q[t + 1 : t + H + 1]).max())
        err_cmd.append(np.abs(c[t : t + H] - q[t + 1 : t + H + 1]).max())
    assert len(err_model) > 100
    assert np.mean(err_model) < 0.015 and np.mean(err_model) < 0.2 * np.mean(err_cmd)  # rad, worst joint


def test_joint_scene_guide_with_the_servo_charges_the_predicted_configurations(env):
    task = get_task("franka-reach")
    obs, _ = env.reset(seed=5, options={"goal": np.array([0.5, 0.0, 0.4])})
    from radp_bench.task import SphereScene

    scene = SphereScene(env.hand[None] + [[0.0, 0.0, 0.06]], np.array([0.05]), np.zeros((1, 3)))
    g = task.joint_guide(_joint(servo="replace", swept=0), [scene])
    g.update([scene], obs[None])
    q_now = torch.tensor(obs[:7], dtype=torch.float32)
    assert torch.equal(g.servo.measured[0], q_now) and torch.equal(g.servo.previous[0], q_now)  # at rest
    plain = task.joint_guide(_joint(swept=0), [scene])
    plain.update([scene], obs[None])
    away = q_now.clone()
    away[0] += 0.6  # a plan that jumps the base 0.6 rad away: the commands clear the sphere, the lagging arm not
    plan = away.view(1, 1, 7).repeat(1, 16, 1)
    collide = [t for t in plain.term.leaves() if t.name == "joint_collision"][0]  # the same sphere data
    assert float(collide(plan).sum()) == 0.0  # the commands are clear of the sphere ...
    mapped = float(collide(g.servo(plan)).sum())
    assert mapped > 0  # ... the configurations the arm passes on its way there are not
    diff = float(g.term(plan).sum() - plain.term(plan).sum())  # speed and joint-limit terms: the same in both
    assert diff == pytest.approx(mapped, rel=1e-5)
    obs2 = obs.copy()
    obs2[:7] += 0.01
    g.update([scene], obs2[None])  # the last step's position becomes previous
    assert torch.equal(g.servo.previous[0], q_now)
    both = task.joint_guide(_joint(servo="add", swept=0), [scene])
    both.update([scene], obs[None])
    assert float(both.term(plan).sum()) == pytest.approx(float(plain.term(plan).sum()) + mapped, rel=1e-5)
    with pytest.raises(ValueError, match="is joint space"):
        task.joint_guide(GuideSpec(avoid=AvoidConfig(smooth=SmoothConfig()), level_weight="none"), [scene])
    with pytest.raises(ValueError, match="JointConfig.servo"):
        JointConfig(servo="yes")
