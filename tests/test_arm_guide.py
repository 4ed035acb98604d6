"""Arm-aware guidance for the Cartesian policy: ArmRepel through the linearised arm (issue #10)."""

import warnings

import numpy as np
import pytest
import torch

from radp_guide import ArmRepel, LinearizedArm, Repel, Spheres, dls_gains

warnings.filterwarnings("ignore")
D64 = torch.float64


def _arm(B=2, K=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(B, K, 3, generator=g, dtype=D64) * 0.2
    gains = torch.eye(3, dtype=D64).expand(B, K, 3, 3) + 0.3 * torch.randn(B, K, 3, 3, generator=g, dtype=D64)
    tcp = torch.rand(B, 3, generator=g, dtype=D64) * 0.1
    return LinearizedArm(base, gains, tcp, torch.full((K,), 0.03, dtype=D64))


def test_arm_repel_through_the_linearised_arm_passes_gradcheck():
    sph = Spheres(torch.tensor([[0.1, 0.1, 0.1], [0.05, 0.15, 0.0]], dtype=D64), torch.tensor([0.04, 0.05], dtype=D64))
    term = ArmRepel(sph, _arm(), margin=0.1)
    traj = (torch.rand(2, 4, 3, dtype=D64) * 0.2).requires_grad_(True)
    assert term(traj).gt(0).all()  # the test is not vacuous: the arm is inside the margin
    assert torch.autograd.gradcheck(lambda x: term(x), (traj,))


def test_arm_repel_equals_repel_of_each_arm_sphere():
    # with unit gains and a zero tcp, arm sphere k sits at traj + base_k: ArmRepel = sum_k Repel(traj + base_k)
    B, K = 1, 2
    base = torch.tensor([[[0.0, 0.0, 0.0], [0.02, 0.0, 0.0]]], dtype=D64)
    arm = LinearizedArm(base, torch.eye(3, dtype=D64).expand(B, K, 3, 3), torch.zeros(B, 3, dtype=D64),
                        torch.full((K,), 0.01, dtype=D64))
    sph = Spheres(torch.tensor([[0.05, 0.0, 0.0]], dtype=D64), torch.tensor([0.02], dtype=D64))
    traj = torch.rand(B, 3, 3, dtype=D64) * 0.05
    ref = sum(Repel(Spheres(sph.centers, sph.radii + 0.01), margin=0.05)(traj + base[0, k]) for k in range(K))
    torch.testing.assert_close(ArmRepel(sph, arm, margin=0.05)(traj), ref)


def test_arm_repel_lane_passes_gradcheck_and_equals_repel_lane_of_each_arm_sphere():
    sph = Spheres(torch.tensor([[0.1, 0.1, 0.1], [0.05, 0.15, 0.0]], dtype=D64), torch.tensor([0.04, 0.05], dtype=D64),
                  velocities=torch.tensor([[-0.4, 0.0, 0.1], [0.0, 0.0, 0.0]], dtype=D64))
    term = ArmRepel(sph, _arm(), margin=0.1, lane=0.3, min_gain=0.2)
    traj = (torch.rand(2, 4, 3, dtype=D64) * 0.2).requires_grad_(True)
    assert term(traj).gt(0).all()
    assert torch.autograd.gradcheck(lambda x: term(x), (traj,))
    B, K = 1, 2  # unit gains, zero tcp: ArmRepel(lane) = sum_k Repel(lane)(traj + base_k), as without a lane
    base = torch.tensor([[[0.0, 0.0, 0.0], [0.02, 0.0, 0.0]]], dtype=D64)
    arm = LinearizedArm(base, torch.eye(3, dtype=D64).expand(B, K, 3, 3), torch.zeros(B, 3, dtype=D64),
                        torch.full((K,), 0.01, dtype=D64))
    one = Spheres(torch.tensor([[0.12, 0.0, 0.0]], dtype=D64), torch.tensor([0.02], dtype=D64),
                  velocities=torch.tensor([[-0.3, 0.01, 0.0]], dtype=D64))
    x = torch.rand(B, 3, 3, dtype=D64) * 0.05
    grown = Spheres(one.centers, one.radii + 0.01, velocities=one.velocities)
    ref = sum(Repel(grown, margin=0.05, lane=0.2)(x + base[0, k]) for k in range(K))
    torch.testing.assert_close(ArmRepel(one, arm, margin=0.05, lane=0.2)(x), ref)
    assert ref.item() > ArmRepel(one, arm, margin=0.05)(x).item()  # the lane reaches further than the sphere


def test_dls_gains_are_the_identity_for_the_tcp_itself():
    J = torch.randn(1, 6, 7, dtype=D64)
    G = dls_gains(J[:, None, :3], J, damping=1e-6)
    torch.testing.assert_close(G[0, 0], torch.eye(3, dtype=D64), atol=1e-6, rtol=0)


def test_update_reaches_the_arm_slots_and_is_all_or_nothing():
    sph = Spheres(torch.zeros(1, 3), torch.tensor([0.05]))
    arm = LinearizedArm(torch.zeros(1, 2, 3), torch.eye(3).expand(1, 2, 3, 3), torch.zeros(1, 3), torch.ones(2) * 0.02)
    guide = Repel(sph) + ArmRepel(sph, arm)
    guide.update(base=torch.ones(1, 5, 3), gains=torch.eye(3).expand(1, 5, 3, 3), arm_radii=torch.ones(5) * 0.01)
    assert arm.base.shape == (1, 5, 3)  # K changed in one call
    with pytest.raises(ValueError, match="arm_radii"):
        guide.update(base=torch.zeros(1, 2, 3), gains=torch.eye(3).expand(1, 2, 3, 3), centers=torch.ones(1, 3))
    assert arm.base.shape == (1, 5, 3) and torch.equal(sph.centers, torch.zeros(1, 3))


def test_linearised_arm_predicts_mujoco_after_executing_the_targets():
    from radp_bench.envs import ReachObstacleEnv

    env = ReachObstacleEnv("none")
    env.reset(seed=0)
    before = env.arm_linearization()
    target = env.tcp + np.array([0.05, 0.08, 0.05])
    for _ in range(40):
        env.step(target)
    after = env.arm_linearization()
    moved = env.tcp - before.tcp
    arm = LinearizedArm(torch.tensor(before.centers)[None], torch.tensor(before.gains)[None],
                        torch.tensor(before.tcp)[None], torch.tensor(before.radii))
    pred = arm(torch.tensor(env.tcp)[None, None])[0][0, 0].numpy()
    err = np.linalg.norm(pred - after.centers, axis=1)
    still = np.linalg.norm(after.centers - before.centers, axis=1)  # the error of assuming the arm stays put
    m = env.mujoco_env.model
    hand_bodies = [m.body(n).id for n in ("hand", "rightclaw", "rightpad", "leftclaw", "leftpad")]
    hand = np.isin(m.geom_bodyid[env._arm_spheres["enclosing"][2]], hand_bodies)  # spheres of the hand and fingers
    assert hand.sum() >= 5
    assert np.linalg.norm(moved) > 0.08
    assert err[hand].max() < 0.005  # hand and fingers: translated with the tcp, to 5 mm
    assert err.max() < 0.25 * np.linalg.norm(moved) and err.max() < 0.2 * still.max()


def test_max_action_change_limits_the_command_slew_rate():
    from conftest import tiny_policy

    from radp_core import QueueSampler

    p = tiny_policy(action_low=(-1.0, -1.0), action_high=(1.0, 1.0))
    p.obs_normalizer.fit(torch.rand(50, 4))
    p.action_normalizer.fit(torch.rand(50, 2) * 2 - 1)
    free, limited = QueueSampler(p, seed=0), QueueSampler(p, seed=0, max_action_change=0.01)
    obs = torch.full((3, 4), 0.5)
    free.reset(obs)
    limited.reset(obs)
    a = [free.step(obs) for _ in range(12)]
    b = [limited.step(obs) for _ in range(12)]
    assert max((x - y).norm(dim=-1).max().item() for x, y in zip(a, a[1:], strict=False)) > 0.01  # not vacuous
    assert max((x - y).norm(dim=-1).max().item() for x, y in zip(b, b[1:], strict=False)) <= 0.01 + 1e-6
    assert limited.stats.limited_actions > 0
    with pytest.raises(ValueError, match="max_action_change"):
        QueueSampler(p, max_action_change=0.0)


def test_max_action_accel_limits_the_change_of_the_commands_change():
    from conftest import tiny_policy

    from radp_core import QueueSampler, SamplerConfig, make_sampler

    p = tiny_policy(action_low=(-1.0, -1.0), action_high=(1.0, 1.0))
    p.obs_normalizer.fit(torch.rand(50, 4))
    p.action_normalizer.fit(torch.rand(50, 2) * 2 - 1)
    obs = torch.full((3, 4), 0.5)

    def run(**kw):
        s = QueueSampler(p, seed=0, **kw)
        s.reset(obs)
        return torch.stack([s.step(obs) for _ in range(16)]), s

    def second_difference(a):
        return (a[2:] - 2 * a[1:-1] + a[:-2]).norm(dim=-1).max().item()

    free, _ = run()
    acc, s = run(max_action_accel=0.005)
    both, _ = run(max_action_accel=0.005, max_action_change=0.004)
    assert second_difference(free) > 0.005  # not vacuous
    assert second_difference(acc) <= 0.005 + 1e-6 and s.stats.limited_actions > 0
    assert (both[1:] - both[:-1]).norm(dim=-1).max().item() <= 0.004 + 1e-6  # the slew limit still holds
    assert bool((acc.abs() <= 1.0).all()) and bool(torch.isfinite(acc).all())
    s.reset(obs)
    assert s.output.last is None and s.output.before_last is None  # a new episode starts unconstrained
    g = make_sampler("dp", p, config=SamplerConfig(max_action_accel=0.01))
    assert g.output.max_accel == 0.01
    for bad in (0.0, -1.0, float("inf")):
        with pytest.raises(ValueError, match="max_action_accel"):
            QueueSampler(p, max_action_accel=bad)


def test_tiled_charges_each_candidate_with_its_environments_data():
    from radp_guide import Tiled, Waypoint

    pts = torch.tensor([[[0.0, 0.0, 0.0]], [[1.0, 1.0, 1.0]]], dtype=D64)  # one waypoint per environment (B = 2)
    term = Waypoint(pts)
    traj = torch.rand(2 * 3, 4, 3, dtype=D64)  # 3 candidates per environment, candidate j of env b at b * 3 + j
    got = Tiled(term, 3).per_step(traj)
    want = torch.stack([term.per_step(traj.view(2, 3, 4, 3)[:, j]) for j in range(3)], 1).reshape(6, 4)
    torch.testing.assert_close(got, want)
    assert set(Tiled(term, 3).breakdown(traj)) == {"waypoint"}
    with pytest.raises(ValueError, match="multiple of n=4"):
        Tiled(term, 4)(traj)


def test_candidate_queues_execute_the_cheapest_plan():
    from conftest import tiny_policy

    from radp_core import CandidatesConfig, QueueSampler, SamplerConfig, make_sampler

    p = tiny_policy(action_low=(-1.0, -1.0), action_high=(1.0, 1.0))
    p.obs_normalizer.fit(torch.rand(50, 4))
    p.action_normalizer.fit(torch.rand(50, 2) * 2 - 1)
    obs = torch.full((2, 4), 0.5)

    def guide(traj):  # prefers plans whose first action is far to the left
        return traj[:, 0, 0] + 10.0

    s = QueueSampler(p, guide=guide, seed=0, candidates=5)
    s.reset(obs)
    a = s.step(obs)
    assert a.shape == (2, 2) and s.batch_size == 2 and s.chosen.shape == (2,)
    cost = s.stats.last_cost.view(2, 5)
    assert torch.equal(s.chosen, cost.argmin(1))
    one, ref = QueueSampler(p, seed=3, candidates=1), QueueSampler(p, seed=3)
    one.reset(obs)
    ref.reset(obs)
    assert torch.equal(one.step(obs), ref.step(obs))  # n = 1 is the paper's sampler, bit for bit
    with pytest.raises(ValueError, match="candidates"):
        QueueSampler(p, candidates=0)
    with pytest.raises(ValueError, match="RA-DP queue sampler"):
        make_sampler("guided-dp", p, guide=guide, config=SamplerConfig(candidates=CandidatesConfig(n=2)))


def _candidate_setup():
    from conftest import tiny_policy

    p = tiny_policy(action_low=(-1.0, -1.0), action_high=(1.0, 1.0))
    p.obs_normalizer.fit(torch.rand(50, 4))
    p.action_normalizer.fit(torch.rand(50, 2) * 2 - 1)
    return p, torch.full((3, 4), 0.5)


def test_switch_margin_keeps_the_executed_candidate_until_another_is_clearly_cheaper():
    from radp_core import QueueSampler

    p, obs = _candidate_setup()

    def guide(traj):  # costs close to each other: the cheapest candidate changes from tick to tick
        return traj[:, :, 0].sum(1) + 100.0

    free, sticky = (QueueSampler(p, guide=guide, seed=1, candidates=4, switch_margin=m) for m in (0.0, 0.5))
    for s in (free, sticky):
        s.reset(obs)
    free_picks, sticky_picks = [], []
    for _ in range(12):
        free.step(obs)
        sticky.step(obs)
        c = sticky.stats.last_cost.view(3, 4)
        prev = sticky_picks[-1] if sticky_picks else None
        if prev is not None:  # switched only where the best was below half the executed one's cost
            rows = torch.arange(3)
            switched = sticky.chosen != prev
            assert bool((c[rows, sticky.chosen][switched] < 0.5 * c[rows, prev][switched]).all())
        free_picks.append(free.chosen.clone())
        sticky_picks.append(sticky.chosen.clone())
        assert torch.equal(free.chosen, free.stats.last_cost.view(3, 4).argmin(1))
    n_free = sum(int((a != b).sum()) for a, b in zip(free_picks, free_picks[1:], strict=False))
    n_sticky = sum(int((a != b).sum()) for a, b in zip(sticky_picks, sticky_picks[1:], strict=False))
    assert n_free > 0 and n_sticky == 0  # costs within 2 % of each other never pass a 50 % margin
    sticky.reset(obs)
    assert sticky.chosen is None  # a new episode chooses afresh


def test_resample_replaces_expensive_candidates_with_a_renoised_copy_of_the_executed_plan():
    from radp_core import CandidatesConfig, QueueSampler, SamplerConfig, make_sampler

    p, obs = _candidate_setup()
    n, H = 4, p.config.horizon

    def guide(traj):  # candidate quality is the plan's mean x: a spread-out set where most lose by far
        return (traj[:, :, 0].mean(1) + 1.0) ** 4

    s = QueueSampler(p, guide=guide, seed=2, candidates=n, resample=1.5)
    s.reset(obs)
    before = s.queue.clone()
    s.step(obs)
    cost = s.stats.last_cost.view(3, n)
    rows = torch.arange(3)
    worse = cost > 1.5 * cost[rows, s.chosen].unsqueeze(1) + 1e-6
    assert s.resampled == int(worse.sum()) > 0
    q = s.queue.view(3, n, H, -1)
    ref = QueueSampler(p, guide=guide, seed=2, candidates=n)  # the same ticks without resampling
    ref.reset(obs)
    torch.testing.assert_close(ref.queue, before)
    ref.step(obs)
    kept = ~worse
    torch.testing.assert_close(q[kept], ref.queue.view(3, n, H, -1)[kept])  # the others are untouched
    # the replacement itself: the executed plan's clean estimate, shifted by the stride, noised to the levels
    implied = torch.randn(3 * n, H, 2)
    cost = torch.tensor([[1.0, 5.0, 1.2, 9.0]] * 3)
    pick = torch.zeros(3, dtype=torch.long)
    s._noise = lambda *shape: torch.zeros(*shape)  # noise-free draw: the copy is sqrt(abar) * estimate
    out = s._resample(before, implied, cost, pick)
    abar = p.noise.alpha_bar[s.levels[0]].view(1, H, 1)
    win = implied.view(3, n, H, 2)[:, 0]
    want = (abar[:, :-1].sqrt() * win[:, 1:]).float()
    o = out.view(3, n, H, 2)
    for j, replaced in enumerate([False, True, False, True]):  # 5 and 9 > 1.5 x 1.0; 1.2 is not
        if replaced:
            torch.testing.assert_close(o[:, j, :-1], want)
            assert torch.equal(o[:, j, -1], torch.zeros(3, 2))  # the slot at level K: fresh noise
        else:
            assert torch.equal(o[:, j], before.view(3, n, H, 2)[:, j])
    for bad in ({"switch_margin": 1.0}, {"switch_margin": -0.1}, {"resample": 0.5}, {"resample": float("nan")}):
        with pytest.raises(ValueError, match="switch_margin|resample"):
            QueueSampler(p, candidates=2, **bad)
    with pytest.raises(ValueError, match="need candidates > 1"):
        QueueSampler(p, switch_margin=0.2)
    with pytest.raises(ValueError, match="RA-DP queue sampler"):
        make_sampler("guided-dp", p, guide=guide, config=SamplerConfig(candidates=CandidatesConfig(n=2, resample=2.0)))


def test_min_gain_leaves_out_the_pairs_the_tcp_cannot_separate():
    # arm sphere 0 moves one-to-one with the tcp, sphere 1 (a shoulder) hardly at all; one obstacle touches each
    B = 1
    base = torch.tensor([[[0.0, 0.0, 0.0], [0.0, -0.3, 0.0]]], dtype=D64)
    gains = torch.stack([torch.eye(3, dtype=D64), 0.05 * torch.eye(3, dtype=D64)]).expand(B, 2, 3, 3)
    arm = LinearizedArm(base, gains, torch.zeros(B, 3, dtype=D64), torch.full((2,), 0.02, dtype=D64))
    sph = Spheres(torch.tensor([[0.0, 0.05, 0.0], [0.0, -0.25, 0.0]], dtype=D64), torch.tensor([0.02, 0.02], dtype=D64))
    traj = torch.zeros(B, 2, 3, dtype=D64, requires_grad=True)
    full, masked = ArmRepel(sph, arm, margin=0.03), ArmRepel(sph, arm, margin=0.03, min_gain=0.25)
    only_tcp = ArmRepel(sph, LinearizedArm(base[:, :1], gains[:, :1], torch.zeros(B, 3, dtype=D64),
                                           torch.full((1,), 0.02, dtype=D64)), margin=0.03)
    torch.testing.assert_close(masked(traj), only_tcp(traj))  # the shoulder's pair is out, the hand's stays
    assert float(full(traj)) > float(masked(traj)) > 0
    assert torch.autograd.gradcheck(lambda x: masked(x), (traj,))
    with pytest.raises(ValueError, match="gains"):
        ArmRepel(sph, lambda x: (x.unsqueeze(2), torch.ones(1)), min_gain=0.1)


def test_fitted_arm_spheres_cover_every_sawyer_geom_and_are_tighter():
    """The "fitted" arm spheres: every surface point of every arm geom (meshes' hulls and cylinders sampled) lies
    inside a sphere of its own geom, and the spheres are smaller than the bounding-box ones."""
    from radp_bench.envs import ReachObstacleEnv
    from radp_bench.envs.mujoco_shapes import enclosing_spheres, fitted_spheres, surface_points

    env = ReachObstacleEnv("none")
    env.reset(seed=0)
    fit, box = env.arm_linearization(spheres="fitted"), env.arm_linearization()
    assert len(fit.radii) > len(box.radii) and fit.radii.max() < 0.6 * box.radii.max()
    theta = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    for shape in env._arm_shapes.shapes.shapes:
        c, r = fitted_spheres(shape, 6)
        if shape.kind == "cylinder":
            rad, h = shape.params
            z = np.linspace(-h, h, 15)
            pts = np.stack(np.broadcast_arrays(rad * np.cos(theta)[:, None], rad * np.sin(theta)[:, None],
                                               z[None]), -1).reshape(-1, 3)
            assert r.max() < np.hypot(np.sqrt(2) * rad, h / len(r))  # tighter than the box's slabs
        elif shape.kind == "convex":
            pts = surface_points(shape, per_triangle=5)
        else:
            assert np.allclose(r, enclosing_spheres(shape)[1])  # boxes: the box's own slabs
            continue
        inside = (np.linalg.norm(pts[:, None] - c[None], axis=-1) - r[None] <= 1e-9).any(1)
        assert inside.mean() > 0.995, shape.name
    with pytest.raises(ValueError, match="spheres"):
        env.arm_linearization(spheres="boxes")


def test_the_arm_refresh_equals_per_sphere_mj_jac_and_torch_dls_gains():
    """arm_linearization's vectorised Jacobians and NumPy gains against MuJoCo's own mj_jac per sphere and the
    torch dls_gains: the same numbers (to rounding)."""
    import mujoco

    from radp_bench.envs import ReachObstacleEnv

    env = ReachObstacleEnv("none")
    env.reset(seed=3)
    for _ in range(10):
        env.step(env.tcp + np.array([0.01, 0.01, -0.005]))
    lin = env.arm_linearization(spheres="fitted")
    m, d = env.mujoco_env.model, env.mujoco_env.data
    geoms = env._arm_spheres["fitted"][2]
    dofs = np.array([m.jnt_dofadr[m.joint(f"right_j{i}").id] for i in range(7)])
    jac = []
    for c, g in zip(lin.centers, geoms, strict=True):
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jac(m, d, jp, jr, c, int(m.geom_bodyid[g]))
        jac.append(jp[:, dofs])
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jac(m, d, jp, jr, lin.tcp, m.body("hand").id)
    J6 = np.concatenate([jp[:, dofs], jr[:, dofs]])
    ref = dls_gains(torch.tensor(np.array(jac))[None], torch.tensor(J6)[None], 0.01)[0].numpy()
    assert np.abs(ref).max() > 0.5
    np.testing.assert_allclose(lin.gains, ref, atol=1e-12, rtol=0)
    np.testing.assert_allclose(dls_gains(np.array(jac)[None], J6[None], 0.01)[0], ref, atol=1e-12, rtol=0)


@pytest.mark.parametrize("lane, min_gain, shared", [(0.0, 0.0, False), (0.3, 0.5, False), (0.3, 0.5, True)])
def test_the_near_pair_screen_changes_neither_the_cost_nor_its_gradient(monkeypatch, lane, min_gain, shared):
    # a perceived cloud (M = 120 points) against K = 40 arm spheres: screened (few pairs near) against dense (all)
    import radp_guide.arm as arm_mod

    g = torch.Generator().manual_seed(3)
    B, K, M, H = 3, 40, 120, 16
    base = torch.rand(B, K, 3, generator=g, dtype=D64) * torch.tensor([0.2, 0.6, 0.8], dtype=D64)
    gains = torch.eye(3, dtype=D64).expand(B, K, 3, 3) * torch.rand(B, K, 1, 1, generator=g, dtype=D64)
    arm = LinearizedArm(base, gains, torch.zeros(B, 3, dtype=D64), torch.full((K,), 0.03, dtype=D64))
    centres = torch.rand(1 if shared else B, M, 3, generator=g, dtype=D64) * 0.3
    vel = torch.randn(centres.shape, generator=g, dtype=D64) * 0.2
    sph = Spheres(centres[0] if shared else centres, torch.full((M,), 0.02, dtype=D64),
                  velocities=vel[0] if shared else vel)
    term = ArmRepel(sph, arm, margin=0.05, lane=lane, min_gain=min_gain)
    traj = (torch.rand(B, H, 3, generator=g, dtype=D64) * 0.05).requires_grad_(True)
    screened = term(traj)
    (g_screened,) = torch.autograd.grad(screened.sum(), traj)
    monkeypatch.setattr(arm_mod, "_SCREEN_PAIRS", 10**9)  # every pair charged
    dense = term(traj)
    (g_dense,) = torch.autograd.grad(dense.sum(), traj)
    assert dense.gt(0).all()  # not vacuous: every environment has pairs inside the margin
    torch.testing.assert_close(screened, dense, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(g_screened, g_dense, rtol=1e-12, atol=1e-12)
    monkeypatch.setattr(arm_mod, "_SCREEN_PAIRS", 0)
    far = ArmRepel(Spheres(torch.full((M, 3), 5.0, dtype=D64), torch.full((M,), 0.02, dtype=D64)), arm)
    out = far(traj)  # nothing near: zeros, still on the graph
    assert out.eq(0).all() and out.requires_grad


def test_the_screened_arm_repel_passes_gradcheck(monkeypatch):
    import radp_guide.arm as arm_mod

    monkeypatch.setattr(arm_mod, "_SCREEN_PAIRS", 0)
    sph = Spheres(torch.tensor([[0.1, 0.1, 0.1], [0.05, 0.15, 0.0], [3.0, 3.0, 3.0]], dtype=D64),
                  torch.tensor([0.04, 0.05, 0.05], dtype=D64),
                  velocities=torch.tensor([[-0.4, 0.0, 0.1], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=D64))
    term = ArmRepel(sph, _arm(), margin=0.1, lane=0.3, min_gain=0.2)
    traj = (torch.rand(2, 4, 3, dtype=D64) * 0.2).requires_grad_(True)
    assert term(traj).gt(0).all()
    assert torch.autograd.gradcheck(lambda x: term(x), (traj,))


def test_anchor_frees_what_the_arm_costs_at_the_goal():
    # unit gains, zero tcp: arm sphere k sits at x + base_k; one obstacle, so each step's pairs are the K spheres
    B, K = 1, 2
    base = torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.0, -0.02]]], dtype=D64)
    arm = LinearizedArm(base, torch.eye(3, dtype=D64).expand(B, K, 3, 3), torch.zeros(B, 3, dtype=D64),
                        torch.full((K,), 0.01, dtype=D64))
    sph = Spheres(torch.tensor([[0.1, 0.0, 0.0]], dtype=D64), torch.tensor([0.04], dtype=D64))
    goal = torch.tensor([[0.1, 0.0, 0.08]], dtype=D64)  # both arm spheres are within the margin there (3 and 1 cm)
    term = ArmRepel(sph, arm, margin=0.05, anchor=goal)
    grown = Repel(Spheres(sph.centers, sph.radii + 0.01), margin=0.05)
    at_goal = [grown.per_step(goal[:, None] + base[0, k]) for k in range(K)]  # (B, 1) each
    assert at_goal[0].item() > 0 and at_goal[1].item() > 0  # not vacuous: both are inside the margin at the goal
    traj = torch.tensor([[[0.1, -0.06, 0.06], [0.1, -0.02, 0.075], goal[0].tolist()]], dtype=D64)
    ref = sum(torch.relu(grown.per_step(traj + base[0, k]) - at_goal[k]) for k in range(K))
    torch.testing.assert_close(term.per_step(traj), ref)
    assert term.per_step(traj)[0, -1].item() == 0.0  # the plan at the goal costs nothing
    assert ArmRepel(sph, arm, margin=0.05).per_step(traj)[0, -1].item() > 0  # ... where it did without the anchor
    assert ref[0, 1].item() > 0  # closer than at the goal: still charged
    x = (traj + 0.003 * torch.randn(traj.shape, generator=torch.Generator().manual_seed(1), dtype=D64))
    assert torch.autograd.gradcheck(lambda t: term(t), (x.requires_grad_(True),))
    term.update(anchor=torch.tensor([0.5, 0.5, 0.5], dtype=D64))  # far away: nothing is free any more
    torch.testing.assert_close(term.per_step(traj), ArmRepel(sph, arm, margin=0.05).per_step(traj))
    with pytest.raises(ValueError, match=r"anchor must have shape \(3,\) or \(B, 3\)"):
        term.update(anchor=torch.zeros(2))
    with pytest.raises(ValueError, match="available slots"):
        ArmRepel(sph, arm).update(anchor=torch.zeros(3))  # without an anchor the term has no such slot


def test_the_near_pair_screen_keeps_the_anchor(monkeypatch):
    import radp_guide.arm as arm_mod

    g = torch.Generator().manual_seed(5)
    B, K, M, H = 2, 30, 90, 8
    base = torch.rand(B, K, 3, generator=g, dtype=D64) * 0.3
    arm = LinearizedArm(base, torch.eye(3, dtype=D64).expand(B, K, 3, 3), torch.zeros(B, 3, dtype=D64),
                        torch.full((K,), 0.03, dtype=D64))
    sph = Spheres(torch.rand(B, M, 3, generator=g, dtype=D64) * 0.3, torch.full((M,), 0.02, dtype=D64))
    term = ArmRepel(sph, arm, margin=0.05, min_gain=0.3, anchor=torch.rand(B, 3, generator=g, dtype=D64) * 0.05)
    traj = (torch.rand(B, H, 3, generator=g, dtype=D64) * 0.05).requires_grad_(True)
    screened = term(traj)
    (g_screened,) = torch.autograd.grad(screened.sum(), traj)
    monkeypatch.setattr(arm_mod, "_SCREEN_PAIRS", 10**9)
    dense = term(traj)
    (g_dense,) = torch.autograd.grad(dense.sum(), traj)
    assert dense.gt(0).all()
    torch.testing.assert_close(screened, dense, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(g_screened, g_dense, rtol=1e-12, atol=1e-12)


def test_arm_beyond_goal_reaches_the_arm_term_with_the_goal_every_tick():
    from dataclasses import replace

    from radp_guide import ArmConfig, SceneAvoidance, SphereScene, headline_avoidance
    from radp_guide.scene import ArmLinearization

    arm = ArmLinearization(centers=np.array([[0.0, 0.0, 0.05]]), radii=np.array([0.02]),
                           gains=np.eye(3)[None], tcp=np.zeros(3))
    scenes = [SphereScene(np.array([[0.0, 0.2, 0.0]]), np.array([0.05]), np.zeros((1, 3)))]
    for sight in (None, headline_avoidance().sight):
        config = replace(headline_avoidance(), sight=sight, shield=None,
                         arm=ArmConfig(margin=0.03, beyond_goal=True, spheres="fitted"))
        av = SceneAvoidance(config, scenes, dt=0.0125, max_speed=1.0, arms=[arm])
        av.update(scenes, np.zeros((1, 3)), np.array([[0.0, 0.3, 0.01]]), arms=[arm])
        (term,) = [t for t in av.term.leaves() if isinstance(t, ArmRepel)]
        assert term.anchor.tolist() == [[0.0, pytest.approx(0.3), pytest.approx(0.01)]]
    plain = SceneAvoidance(replace(headline_avoidance(), shield=None), scenes, dt=0.0125, max_speed=1.0, arms=[arm])
    assert all(t.anchor is None for t in plain.term.leaves() if isinstance(t, ArmRepel))
    with pytest.raises(ValueError, match="ArmConfig.beyond_goal must be true or false"):
        ArmConfig(beyond_goal=1)


def test_motion_dof_gains_is_dls_gains_of_the_dof_jacobians():
    """The compiled refresh equals :func:`dls_gains` of the point Jacobians built column by column
    (``chain (lin + ang x offset)``), on random dofs, chains and a random tcp Jacobian."""
    from radp_guide import motion_dof_gains

    rng = np.random.default_rng(0)
    K, n = 9, 7
    offsets, cdof = rng.normal(0, 0.3, (K, 3)), rng.normal(0, 1, (n, 6))
    chain = (rng.uniform(size=(K, n)) < 0.7).astype(float)
    J6 = rng.normal(0, 0.5, (6, n))
    jac = np.stack([np.stack([chain[k, i] * (cdof[i, 3:] + np.cross(cdof[i, :3], offsets[k])) for i in range(n)], 1)
                    for k in range(K)])  # (K, 3, n)
    ref = dls_gains(jac[None], J6[None], 0.01)[0]
    np.testing.assert_allclose(motion_dof_gains(offsets, cdof, chain, J6, 0.01), ref, atol=1e-12, rtol=0)
