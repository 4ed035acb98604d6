"""The control-barrier safety filter of the executed command (radp_guide.shield, issue #10)."""

import itertools
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from radp_guide import LinearizedArm, SafetyFilter, Spheres

warnings.filterwarnings("ignore")
D64 = torch.float64
DT = 0.0125


def _gap(p, sph):
    """Surface gap (m) of point p (3,) to the nearest sphere."""
    return float(((p - sph.centers.reshape(-1, 3)).norm(dim=-1) - sph.radii.reshape(-1)).min())


def test_a_safe_command_passes_through_untouched():
    sph = Spheres(torch.tensor([[0.0, 0.5, 0.0]], dtype=D64), torch.tensor([0.05], dtype=D64), dt=DT)
    f = SafetyFilter(sph, margin=0.01, gamma=0.3, max_step=0.01, current=torch.zeros(2, 3, dtype=D64))
    cmd = torch.tensor([[0.0, 0.02, 0.0], [0.01, -0.3, 0.2]], dtype=D64)
    assert f(cmd) is cmd and f.filtered == 0


def test_one_barrier_projects_onto_its_half_space_and_keeps_the_tangential_motion():
    # sphere ahead on +y; the point 5 mm outside the margin; a command 1 cm ahead and 5 mm sideways
    sph = Spheres(torch.tensor([[0.0, 0.1, 0.0]], dtype=D64), torch.tensor([0.05], dtype=D64), dt=DT)
    f = SafetyFilter(sph, margin=0.01, gamma=0.3, max_step=0.01, current=torch.tensor([[0.0, 0.035, 0.0]], dtype=D64))
    out = f(torch.tensor([[0.005, 0.045, 0.0]], dtype=D64))[0]
    # h = 0.005; the new gap may shrink to 0.7 h = 0.0035 -> y <= 0.0365; x untouched (tangential)
    torch.testing.assert_close(out, torch.tensor([0.005, 0.0365, 0.0], dtype=D64), atol=1e-6, rtol=0)
    assert f.filtered == 1 and f.infeasible == 0


def _qp_reference(A, b, d_cmd, s):
    """min ||d - d_cmd||^2 s.t. A d >= b, |d_i| <= s, by enumerating active sets (KKT), numpy float64."""
    G = np.concatenate([A, np.eye(3), -np.eye(3)])
    h = np.concatenate([b, -s * np.ones(3), -s * np.ones(3)])
    best, best_val = None, np.inf
    for k in range(4):
        for S in itertools.combinations(range(len(G)), k):
            Gs, hs = G[list(S)], h[list(S)]
            if k:
                try:
                    lam = np.linalg.solve(Gs @ Gs.T, hs - Gs @ d_cmd)
                except np.linalg.LinAlgError:
                    continue
                if (lam < -1e-12).any():
                    continue
                d = d_cmd + Gs.T @ lam
            else:
                d = d_cmd.copy()
            if (G @ d >= h - 1e-9).all() and np.sum((d - d_cmd) ** 2) < best_val:
                best, best_val = d, np.sum((d - d_cmd) ** 2)
    return best


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000))
def test_the_projection_is_the_qp_optimum_with_several_spheres(seed):
    rng = np.random.default_rng(seed)
    M = int(rng.integers(1, 4))
    centers = rng.uniform(-0.08, 0.08, (M, 3))
    radii = rng.uniform(0.02, 0.05, M)
    far = np.linalg.norm(centers, axis=1) - radii
    if far.min() < 0.012:  # the point must start outside every margin for a well-posed problem
        return
    sph = Spheres(torch.tensor(centers), torch.tensor(radii), torch.tensor(rng.uniform(-0.3, 0.3, (M, 3))), dt=DT)
    f = SafetyFilter(sph, margin=0.01, gamma=float(rng.uniform(0.1, 1.0)), max_step=0.01,
                     current=torch.zeros(1, 3, dtype=D64), rho=1e9, iters=50)
    cmd = torch.tensor(rng.uniform(-0.02, 0.02, (1, 3)))
    A, b, d_cmd = f.barriers(cmd)
    ref = _qp_reference(A[0].numpy(), b[0].numpy(), d_cmd[0].numpy(), 0.01)
    if ref is None:  # infeasible: the filter still returns a finite compromise
        assert torch.isfinite(f(cmd)).all()
        return
    executed = f(cmd)[0].clamp(-0.01, 0.01)  # the displacement the robot executes (from the origin)
    torch.testing.assert_close(executed, torch.tensor(ref), atol=1e-9, rtol=0)  # the exact projection


def test_a_point_driven_into_a_static_sphere_never_crosses_its_margin():
    sph = Spheres(torch.tensor([[0.0, 0.1, 0.0]], dtype=D64), torch.tensor([0.05], dtype=D64), dt=DT)
    x = torch.zeros(1, 3, dtype=D64)
    f = SafetyFilter(sph, margin=0.01, gamma=0.3, max_step=0.01, current=x)
    gaps = []
    for _ in range(40):  # the command pulls straight through the centre every step
        f.set(current=x)
        a = f(torch.tensor([[0.0, 0.2, 0.0]], dtype=D64))
        x = x + (a - x).clamp(-0.01, 0.01)  # the robot executes at most 1 cm per axis
        gaps.append(_gap(x[0], sph) - 0.01)
    assert min(gaps) >= -1e-6  # never inside the margin
    assert gaps[-1] < 1e-3  # and it did approach: not a filter that freezes everything
    assert all(g1 >= 0.7 * g0 - 1e-6 for g0, g1 in zip(gaps, gaps[1:], strict=False))  # shrinks by <= gamma


def test_a_point_at_rest_retreats_from_an_oncoming_sphere():
    v = torch.tensor([[0.0, -0.5, 0.0]], dtype=D64)  # 0.5 m/s towards the point: 6.25 mm per step < 1 cm
    sph = Spheres(torch.tensor([[0.0, 0.15, 0.0]], dtype=D64), torch.tensor([0.05], dtype=D64), v, dt=DT)
    x = torch.zeros(1, 3, dtype=D64)
    f = SafetyFilter(sph, margin=0.01, gamma=0.3, max_step=0.01, current=x)
    for _ in range(60):
        f.set(current=x)
        a = f(x.clone())  # the command: stay where you are
        x = x + (a - x).clamp(-0.01, 0.01)
        sph.set(centers=sph.centers + sph.velocities * DT)
        assert _gap(x[0], sph) >= 0.0
    assert float(x[0, 1]) < -0.2  # it moved out of the way


def test_body_points_are_protected_through_the_arm_map():
    # one arm sphere 10 cm below the tcp that moves half as far as the tcp (gain 0.5 I); the obstacle next to it
    arm = LinearizedArm(torch.tensor([[[0.0, 0.0, -0.1]]], dtype=D64), 0.5 * torch.eye(3, dtype=D64).expand(1, 1, 3, 3),
                        torch.zeros(1, 3, dtype=D64), torch.tensor([0.02], dtype=D64))
    sph = Spheres(torch.tensor([[0.0, 0.065, -0.1]], dtype=D64), torch.tensor([0.03], dtype=D64), dt=DT)
    f = SafetyFilter(sph, bodies=(arm,), point_radius=None, margin=0.01, gamma=1.0, max_step=0.02,
                     current=torch.zeros(1, 3, dtype=D64))
    out = f(torch.tensor([[0.0, 0.02, 0.0]], dtype=D64))[0]
    # the arm sphere's gap is 0.065 - 0.05 - 0.01 = 5 mm; gamma 1: it may close fully: it moves 5 mm, the tcp 10 mm
    torch.testing.assert_close(out, torch.tensor([0.0, 0.01, 0.0], dtype=D64), atol=1e-6, rtol=0)


def test_bad_arguments_are_value_errors_naming_them():
    sph = Spheres(torch.zeros(1, 3), torch.tensor([0.05]))
    with pytest.raises(ValueError, match="gamma"):
        SafetyFilter(sph, gamma=1.5)
    with pytest.raises(ValueError, match="margin"):
        SafetyFilter(sph, margin=-0.01)
    with pytest.raises(ValueError, match="protects nothing"):
        SafetyFilter(sph, point_radius=None)
    with pytest.raises(ValueError, match="Spheres"):
        SafetyFilter(object())
    with pytest.raises(ValueError, match="never set"):
        SafetyFilter(sph)(torch.zeros(1, 3))
    f = SafetyFilter(sph, current=torch.zeros(3))
    with pytest.raises(ValueError, match=r"command must be a tensor of shape \(B, 3\)"):
        f(torch.zeros(1, 2))
    with pytest.raises(ValueError, match="current"):
        f.set(current=torch.zeros(1, 4))
    for bad in (1.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="smoothing"):
            SafetyFilter(sph, smoothing=bad)


def test_smoothing_low_passes_the_executed_displacement_and_the_barriers_still_win():
    far = Spheres(torch.tensor([[0.0, 5.0, 0.0]], dtype=D64), torch.tensor([0.05], dtype=D64), dt=DT)
    x = torch.zeros(1, 3, dtype=D64)
    f = SafetyFilter(far, margin=0.01, gamma=0.3, max_step=0.01, current=x, smoothing=0.75)
    flip = torch.tensor([[0.008, 0.0, 0.0]], dtype=D64)
    d = []
    for t in range(12):  # a command whose displacement flips sign every step (the jitter smoothing is for)
        f.set(current=x)
        a = f(x + (flip if t % 2 == 0 else -flip))
        d.append(float((a - x)[0, 0]))
        x = a
    assert d[0] == pytest.approx(0.008)  # no previous displacement yet: passed through
    assert d[1] == pytest.approx(0.25 * -0.008 + 0.75 * 0.008)  # the blend of the formula
    # the alternation is damped towards its steady amplitude, 0.25 / 1.75 of the command's, but still follows it
    assert max(abs(v) for v in d[8:]) < 0.3 * 0.008
    assert 0.05 * 0.008 < abs(d[-1]) < 0.2 * 0.008 and d[-1] * d[-2] < 0
    f.reset()
    f.set(current=x)
    assert float((f(x + flip) - x)[0, 0]) == pytest.approx(0.008)  # a new episode starts from the command
    # next to a sphere the smoothed command is still projected: the point never crosses the margin
    sph = Spheres(torch.tensor([[0.0, 0.1, 0.0]], dtype=D64), torch.tensor([0.05], dtype=D64), dt=DT)
    x = torch.zeros(1, 3, dtype=D64)
    f = SafetyFilter(sph, margin=0.01, gamma=0.3, max_step=0.01, current=x, smoothing=0.9)
    for _ in range(40):
        f.set(current=x)
        x = x + (f(torch.tensor([[0.0, 0.2, 0.0]], dtype=D64)) - x).clamp(-0.01, 0.01)
        assert _gap(x[0], sph) - 0.01 >= -1e-6


def test_the_sampler_applies_the_filter_after_the_slew_limit_and_rejects_a_broken_one():
    from conftest import tiny_policy

    from radp_core import QueueSampler

    p = tiny_policy(action_low=(-1.0, -1.0), action_high=(1.0, 1.0))
    p.obs_normalizer.fit(torch.rand(50, 4))
    p.action_normalizer.fit(torch.rand(50, 2) * 2 - 1)
    obs = torch.full((3, 4), 0.5)
    seen = []

    def halve(a):
        seen.append(a.clone())
        return a / 2

    s = QueueSampler(p, seed=0, max_action_change=0.01, action_filter=halve)
    s.reset(obs)
    out = s.step(obs)
    torch.testing.assert_close(out, seen[0] / 2)
    s2 = QueueSampler(p, seed=0, action_filter=lambda a: a * float("nan"))
    s2.reset(obs)
    with pytest.raises(ValueError, match="action_filter"):
        s2.step(obs)
    with pytest.raises(ValueError, match="action_filter"):
        QueueSampler(p, action_filter=3)


def _point(**kw):
    """An unweighted point-repulsion guide with the given AvoidConfig parts."""
    from radp_bench.guides import GuideSpec
    from radp_guide import AvoidConfig

    return GuideSpec(avoid=AvoidConfig(sight=None, **kw), level_weight="none")


def test_the_scene_guide_builds_the_shield_on_its_own_spheres_and_arm():
    from radp_bench.guides import SceneGuide
    from radp_bench.task import get_task
    from radp_guide import ArmConfig, ShieldConfig

    task = get_task("reach-v3")
    envs = [task.make_env("static") for _ in range(2)]
    obs = np.stack([env.reset(seed=s)[0] for env, s in zip(envs, [0, 1], strict=True)])
    arms = lambda: [env.arm_linearization() for env in envs]  # noqa: E731
    spec = _point(arm=ArmConfig(), shield=ShieldConfig(margin=0.01, gamma=0.5))
    guide = SceneGuide(spec, task, [e.scene() for e in envs], envs[0].dt, envs[0].max_speed, arms=arms)
    guide.update([e.scene() for e in envs], obs)
    sh = guide.shield
    arm_term = next(t for t in guide.term.leaves() if t.name == "arm")
    for k in ("centers", "radii", "velocities"):  # its own spheres, refreshed with the term's by the same update
        assert sh.spheres is not arm_term.obstacles
        assert torch.equal(getattr(sh.spheres, k), getattr(arm_term.obstacles, k))
    assert torch.equal(sh.current, torch.tensor(task.part(obs, "ee"), dtype=torch.float32))
    assert sh.max_step == pytest.approx(envs[0].max_speed * envs[0].dt)
    assert len(sh.bodies) == 1 and sh.bodies[0] is next(t for t in guide.term.leaves() if t.name == "arm").arm
    assert sh.smoothing == 0.0
    smooth = _point(shield=ShieldConfig(smoothing=0.9))
    assert SceneGuide(smooth, task, [e.scene() for e in envs], envs[0].dt, envs[0].max_speed).shield.smoothing == 0.9
    with pytest.raises(ValueError, match="ShieldConfig.smoothing"):
        ShieldConfig(smoothing=1.0)
    # the tcp alone (no arm term): a command at the sphere's centre from right in front of it is cut; away passes
    spec = _point(shield=ShieldConfig(margin=0.01, gamma=0.5))
    sh = SceneGuide(spec, task, [e.scene() for e in envs], envs[0].dt, envs[0].max_speed).shield
    c = torch.tensor(np.stack([e.scene().centers[0] for e in envs]), dtype=torch.float32)
    r = float(envs[0].scene().radii[0])
    ee = c - torch.tensor([0.0, r + 0.015, 0.0])
    sh.set(current=ee)
    cut = sh(c.clone())
    assert bool(((cut - ee)[:, 1] < 0.006).all()) and sh.filtered == 2
    away = ee - torch.tensor([0.0, 0.01, 0.0])
    assert sh(away) is away or torch.equal(sh(away), away)
    assert SceneGuide(_point(), task, [e.scene() for e in envs], envs[0].dt, envs[0].max_speed).shield is None
    with pytest.raises(ValueError, match="ShieldConfig.gamma"):
        ShieldConfig(gamma=0.0)
    with pytest.raises(ValueError, match="ShieldConfig.margin"):
        ShieldConfig(margin=-1.0)


def test_an_evaluation_with_the_shield_counts_the_steps_it_changed():
    from conftest import tiny_policy

    from radp_bench.evaluate import run_episodes, summarize
    from radp_bench.methods import MethodConfig
    from radp_guide import ShieldConfig

    spec = _point(shield=ShieldConfig(margin=0.3, gamma=0.05))
    rs = run_episodes("radp", tiny_policy(obs_dim=6, action_dim=3), [0, 1], "static", MethodConfig(guide=spec))
    assert all(not r.failure.startswith("error") and r.steps > 0 for r in rs)
    # a 30 cm margin around a sphere on the path: the untrained policy's commands are changed on some steps
    assert sum(r.shield_steps for r in rs) > 0 and 0 < summarize(rs)["shield_step_fraction"] <= 1


def _weak_arm(gain):
    """One arm sphere 30 cm behind the tcp that moves ``gain`` times as far as the tcp (a shoulder-like link)."""
    g = gain * torch.eye(3, dtype=D64).expand(1, 1, 3, 3)
    return LinearizedArm(torch.tensor([[[0.0, -0.3, 0.0]]], dtype=D64), g, torch.zeros(1, 3, dtype=D64),
                         torch.tensor([0.05], dtype=D64))


def test_min_gain_drops_a_barrier_the_end_effector_cannot_meet():
    # an obstacle closing on the shoulder-like sphere along y, which the tcp can hardly move
    sph = Spheres(torch.tensor([[0.0, -0.2, 0.0]], dtype=D64), torch.tensor([0.04], dtype=D64),
                  torch.tensor([[0.0, -0.3, 0.0]], dtype=D64), dt=DT)
    cmd = torch.tensor([[0.0, 0.005, 0.0]], dtype=D64)  # towards the goal, 5 mm
    kw = dict(bodies=(_weak_arm(0.05),), margin=0.01, gamma=0.3, max_step=0.01)
    out = SafetyFilter(sph, current=torch.zeros(1, 3, dtype=D64), **kw)(cmd)
    # without it the command is thrown away: the least-violating compromise is the largest step back, every step
    torch.testing.assert_close(out, torch.tensor([[0.0, -0.01, 0.0]], dtype=D64), atol=5e-4, rtol=0)
    kept = SafetyFilter(sph, current=torch.zeros(1, 3, dtype=D64), min_gain=0.25, **kw)
    assert kept(cmd) is cmd and kept.filtered == 0
    # a body point the tcp moves one-to-one is still protected with the same min_gain
    kw["bodies"] = (_weak_arm(1.0),)
    strong = SafetyFilter(sph, current=torch.zeros(1, 3, dtype=D64), min_gain=0.25, **kw)
    assert float((strong(cmd) - cmd).norm()) > 5e-3
    with pytest.raises(ValueError, match="min_gain"):
        SafetyFilter(sph, min_gain=1.0)


def test_the_scene_guide_passes_min_gain_fitted_spheres_and_sight_beyond_goal_on():
    from radp_bench.guides import GuideSpec
    from radp_bench.task import get_task
    from radp_guide import ArmConfig, AvoidConfig, Repel, RepelConfig, RepelSwept, ShieldConfig, SightConfig

    ones = staticmethod(lambda levels: torch.ones_like(levels, dtype=torch.float32))
    task = get_task("reach-v3")
    envs = [task.make_env("scene") for _ in range(2)]
    obs = np.stack([env.reset(seed=s)[0] for env, s in zip(envs, [0, 1], strict=True)])

    def build(avoid):
        return task.guide(GuideSpec(avoid=avoid), envs, ones)

    guide = build(AvoidConfig(sight=SightConfig(beyond_goal=True), arm=ArmConfig(min_gain=0.4, spheres="fitted"),
                              shield=ShieldConfig(min_gain=0.4)))
    guide.update([e.scene() for e in envs], obs)
    arm = next(t for t in guide.term.leaves() if t.name == "arm")
    assert arm.min_gain == 0.4 and guide.shield.min_gain == 0.4
    assert arm.arm.base.shape[1] == len(envs[0].arm_linearization(spheres="fitted").radii) > 48
    assert next(t for t in guide.term.leaves() if isinstance(t, RepelSwept)).beyond_anchor
    cut = build(AvoidConfig(sight=SightConfig(reach=0.1)))
    assert next(t for t in cut.term.leaves() if isinstance(t, RepelSwept)).reach == 0.1
    near = build(AvoidConfig(sight=SightConfig(margin=0.01)))
    margins = {type(t).__name__: t.margin for t in near.term.leaves() if isinstance(t, (Repel, RepelSwept))}
    assert margins == {"Repel": 0.05, "RepelSwept": 0.01}
    assert next(t for t in cut.term.leaves() if isinstance(t, RepelSwept)).margin == 0.05  # None: the repulsion's
    laned = build(AvoidConfig(repel=RepelConfig(lane=0.4), arm=ArmConfig(lane=0.4)))
    assert {t.name: t.lane for t in laned.term.leaves() if hasattr(t, "lane")} == {"repel": 0.4, "arm": 0.4}
    for cls, bad, match in ((ArmConfig, dict(min_gain=1.0), "min_gain"), (ArmConfig, dict(min_gain=-0.1), "min_gain"),
                            (ArmConfig, dict(spheres="boxes"), "spheres"), (SightConfig, dict(reach=-0.1), "reach"),
                            (SightConfig, dict(reach=0.1, beyond_goal=True), "reach"),
                            (SightConfig, dict(margin=-0.01), "margin"),
                            (SightConfig, dict(margin=float("nan")), "margin"), (RepelConfig, dict(lane=-0.1), "lane"),
                            (RepelConfig, dict(lane=float("inf")), "lane")):
        with pytest.raises(ValueError, match=f"{cls.__name__}.{match}"):
            cls(**bad)




def _projector(max_step, rho):
    sph = Spheres(torch.tensor([[1.0, 0.0, 0.0]]), torch.tensor([0.05]))
    return SafetyFilter(sph, current=torch.zeros(3), max_step=float(max_step), rho=float(rho))


def test_the_projection_reaches_the_minimum_where_undamped_newton_cycled():
    """Four projections recorded on the reach scenes (benchmarks/filtered_tick.py, seed 70000) where the undamped
    active-set Newton of radp <= 0.4 stopped in a two-cycle, 0.03-3192 times the minimum's objective (a barrier
    violated by up to 3 cm where a command violating none existed). Damped, the gradient of the convex objective
    vanishes: the minimum."""
    data = np.load(Path(__file__).with_name("data_shield_cycles.npz"))
    f = _projector(data["max_step"], data["rho"])
    for i in range(4):
        A, b, dc = data[f"A{i}"][None], data[f"b{i}"][None], data[f"d{i}"][None]
        d = f._project(A, b, dc)
        value, grad, viol, _ = f._penalty(A, b, dc, d)
        assert np.abs(grad).max() < 1e-6 * (1 + f.rho * np.abs(viol).max()), i
        rng = np.random.default_rng(i)  # and no nearby point is lower
        probes = d + rng.normal(0, 1e-4, (200, 3))
        v = f._penalty(np.repeat(A, 200, 0), np.repeat(b, 200, 0), np.repeat(dc, 200, 0), probes)[0]
        assert value[0] <= v.min() + 1e-12


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), rows=st.integers(1, 40), step=st.floats(0.002, 0.05))
def test_the_projection_is_the_minimiser_of_its_penalty(seed, rows, step):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(2, rows, 3))
    b = rng.normal(0, step, (2, rows))
    dc = rng.uniform(-step, step, (2, 3))
    f = _projector(step, 1e6)
    d = f._project(A, b, dc)
    value, grad, viol, over = f._penalty(A, b, dc, d)
    scale = 1 + f.rho * (np.abs(viol).max() + np.abs(over).max())
    assert np.abs(grad).max() < 1e-6 * scale


def _lagging_run(momentum: float, steps: int = 60):
    """A point behind an integrating actuator (MetaWorld's mocap, in one dimension of three): each command moves
    the target by its displacement (clipped to 1 cm per axis), and the point closes 30 % of its lag to the target
    per step, so it keeps moving after a command stops. Driven at a static sphere through ShieldGuard with
    ``momentum``: the smallest gap (m) to the margin along the way, the last one, and the guard."""
    from radp_bench.guides import ShieldGuard
    from radp_bench.task import get_task

    sph = Spheres(torch.tensor([[0.0, 0.2, 0.0]], dtype=D64), torch.tensor([0.05], dtype=D64), dt=DT)
    f = SafetyFilter(sph, margin=0.01, gamma=0.3, max_step=0.01, current=torch.zeros(1, 3, dtype=D64))
    guard = ShieldGuard(f, get_task("reach-v3"), momentum=momentum)
    x, target, gaps = np.zeros(3), np.zeros(3), []
    for _ in range(steps):
        obs = np.concatenate([x, np.zeros(3)])[None]
        a = guard(np.array([[0.0, x[1] + 0.05, 0.0]]), obs)[0]  # full speed straight at the sphere
        target = target + np.clip(a - x, -0.01, 0.01)
        x = x + 0.3 * (target - x)
        gaps.append(_gap(torch.tensor(x), sph) - 0.01)
    return min(gaps), gaps[-1], guard


def test_momentum_keeps_a_lagging_actuator_outside_the_margin_where_the_one_step_model_overshoots():
    lo_plain, _, _ = _lagging_run(momentum=0.0)
    lo, last, guard = _lagging_run(momentum=3.0)
    assert lo_plain < -0.005  # the one-step model lets the trailing point run over 5 mm into the margin
    assert lo >= -1e-6 and last < 5e-3  # barriers ahead along the measured velocity: never inside, and it approached
    assert guard.shield.settle is not None
    guard.reset()
    assert guard.shield.settle is None and guard._prev_ee is None


def test_settle_puts_the_barriers_at_the_target_and_is_forgotten_at_reset():
    sph = Spheres(torch.tensor([[0.0, 0.1, 0.0]], dtype=D64), torch.tensor([0.05], dtype=D64), dt=DT)
    f = SafetyFilter(sph, margin=0.01, gamma=1.0, max_step=0.01, current=torch.zeros(1, 3, dtype=D64))
    cmd = torch.tensor([[0.0, 0.01, 0.0]], dtype=D64)
    assert f(cmd) is cmd  # no target set: the barriers are at the end-effector, 3 cm from the margin
    f.set(settle=torch.tensor([[0.0, 0.035, 0.0]], dtype=D64))  # the target already 5 mm from the margin
    out = f(cmd)[0]
    torch.testing.assert_close(out, torch.tensor([0.0, 0.005, 0.0], dtype=D64), atol=1e-6, rtol=0)
    f.reset()
    assert f.settle is None and f(cmd) is cmd
    with pytest.raises(ValueError, match=r"settle must have shape"):
        f.set(settle=torch.zeros(2, 2))


def test_the_exact_projection_solves_the_recorded_cases_and_leaves_infeasible_ones_to_the_compromise():
    """The active-set solve meets every barrier of the four recorded hard cases, with an objective no higher than
    the penalty minimiser's; a pair of opposite barriers no displacement can meet is reported unsolved, and the
    filter then returns the penalty form's compromise."""
    data = np.load(Path(__file__).with_name("data_shield_cycles.npz"))
    f = _projector(data["max_step"], data["rho"])
    for i in range(4):
        A, b, dc = data[f"A{i}"][None], data[f"b{i}"][None], data[f"d{i}"][None]
        d, solved = f._exact(A, b, dc)
        assert solved.all(), i
        assert ((A @ d[..., None])[..., 0] >= b - 1e-12).all() and (np.abs(d) <= f.max_step + 1e-12).all()
        d_pen = f._project(A, b, dc)
        assert ((d - dc) ** 2).sum() <= ((d_pen - dc) ** 2).sum() + 1e-9
    # d_x >= 0.005 and -d_x >= 0.005: infeasible
    A = np.array([[[1.0, 0, 0], [-1.0, 0, 0]]])
    b = np.array([[0.005, 0.005]])
    dc = np.array([[0.002, 0.001, 0.0]])
    d, solved = f._exact(A, b, dc)
    assert not solved.any() and np.array_equal(d, dc)
    comp = f._compromise(A, b, dc)
    assert abs(comp[0, 0]) < 1e-6 and abs(comp[0, 1] - 0.001) < 1e-9  # the violations balanced, y kept


def _barrier_reference(p0, jac, r, c, v, R, dt, margin, gamma, min_gain):
    """The CBF rows by their definition, pair by pair (float64 NumPy): A (B, K M, 3), b (B, K M)."""
    B, K, M = p0.shape[0], p0.shape[1], c.shape[1]
    A, b = np.zeros((B, K * M, 3)), np.zeros((B, K * M))
    for e, k, j in itertools.product(range(B), range(K), range(M)):
        s = e if c.shape[0] > 1 else 0
        gap = r[e, k] + R[s, j] + margin
        h_now = np.linalg.norm(p0[e, k] - c[s, j]) - gap
        rel = p0[e, k] - (c[s, j] + v[s, j] * dt)
        n = rel / np.linalg.norm(rel)
        row = n @ jac[e, k]
        bound = (1 - gamma) * h_now + gap - np.linalg.norm(rel)
        if min_gain > 0 and np.linalg.norm(row) < min_gain:
            row, bound = np.zeros(3), -1e9
        A[e, k * M + j], b[e, k * M + j] = row, bound
    return A, b


@pytest.mark.parametrize("shared", [True, False])
def test_the_compiled_barrier_rows_are_the_cbf_definition(shared):
    from radp_guide._kernels import barrier_rows

    rng = np.random.default_rng(3)
    B, K, M = 2, 5, 3
    b_s = 1 if shared else B
    p0, jac, r = rng.normal(0, 0.2, (B, K, 3)), rng.normal(0, 0.7, (B, K, 3, 3)), rng.uniform(0.01, 0.08, (B, K))
    c, v, R = rng.normal(0, 0.2, (b_s, M, 3)), rng.normal(0, 0.3, (b_s, M, 3)), rng.uniform(0.02, 0.1, (b_s, M))
    for min_gain in (0.0, 0.6):
        A, b = barrier_rows(p0, jac, r, c, v, R, DT, 0.01, 0.3, min_gain, -1e9)
        A_ref, b_ref = _barrier_reference(p0, jac, r, c, v, R, DT, 0.01, 0.3, min_gain)
        np.testing.assert_allclose(A, A_ref, atol=1e-12, rtol=0)
        np.testing.assert_allclose(b, b_ref, atol=1e-12, rtol=0)
        if min_gain:
            assert (b == -1e9).any() and (b > -1e9).any()  # some rows dropped, some kept


def test_filter_array_is_the_tensor_call_on_numpy_and_keeps_the_dtype():
    """The control loop's NumPy entry point gives the tensor call's numbers (float32 and float64), None where every
    command passes, and the same smoothing state; bad commands get the same errors."""
    sph = Spheres(torch.tensor([[0.0, 0.1, 0.0]]), torch.tensor([0.05]), dt=DT)
    for dtype, np_dtype in ((torch.float32, np.float32), (D64, np.float64)):
        for smoothing in (0.0, 0.5):
            f, g = (SafetyFilter(sph, margin=0.01, gamma=0.3, max_step=0.01, smoothing=smoothing,
                                 current=torch.tensor([[0.0, 0.035, 0.0]], dtype=dtype)) for _ in range(2))
            for cmd in ([[0.005, 0.045, 0.0]], [[0.0, 0.0, 0.01]], [[0.002, 0.05, -0.003]]):
                t = torch.tensor(cmd, dtype=dtype)
                out_t = f(t)
                out_a = g.filter_array(np.array(cmd, dtype=np_dtype))
                if out_a is None:
                    assert smoothing == 0 and out_t is t
                else:
                    assert out_a.dtype == np_dtype
                    np.testing.assert_array_equal(out_a, out_t.numpy())
                assert torch.equal(f.last_changed, g.last_changed)
            assert f.filtered == g.filtered > 0
    with pytest.raises(ValueError, match=r"command must be a tensor of shape \(B, 3\)"):
        g.filter_array(np.zeros((1, 2)))
    with pytest.raises(ValueError, match=r"command \(B, 3\) m contains NaN or inf in rows \[0\]"):
        g.filter_array(np.full((1, 3), np.nan))
    with pytest.raises(ValueError, match="current contains NaN"):
        g.set(current=np.full(3, np.inf))


def test_delta_shield_filters_the_hand_target_of_a_delta_action_and_keeps_the_gripper():
    """A MetaWorld-style action (delta x, y, z in units of ``scale`` metres, gripper last): the delta towards a sphere
    is cut to what the barrier allows, the fingertip offset point is protected too, the gripper passes untouched, and
    a safe action is returned as it came."""
    from radp_bench.guides import DeltaShield, OffsetPoints

    sph = Spheres(torch.tensor([[[0.05, 0.0, 0.0]]]), torch.tensor([[0.02]]), torch.zeros(1, 1, 3), dt=DT)
    tips = OffsetPoints([(0.0, 0.0, -0.045)], 0.01)
    p, jac, r = tips.linearize(np.zeros((2, 3)))
    assert p.shape == (2, 1, 3) and np.array_equal(jac[0, 0], np.eye(3)) and r.shape == (2, 1)
    pts, radii = tips(torch.zeros(1, 4, 3))
    assert pts.shape == (1, 4, 1, 3) and float(pts[0, 0, 0, 2]) == pytest.approx(-0.045)
    f = SafetyFilter(sph, bodies=(tips,), margin=0.01, gamma=0.3, max_step=0.01, current=torch.zeros(1, 3))
    shield = DeltaShield(f, scale=0.01)
    with pytest.raises(ValueError, match="set_hand"):
        shield(torch.zeros(1, 4))
    shield.set_hand(np.array([[0.012, 0.0, 0.0]]))  # 1.8 cm from the sphere's surface, 0.8 cm beyond the margin
    a = torch.tensor([[1.0, 0.5, 0.0, -0.7]])
    out = shield(a)
    # the gap 0.008 may shrink to 0.7 * 0.008: x advances at most 0.0024 m = 0.24 action units; y, gripper kept
    assert float(out[0, 0]) == pytest.approx(0.24, abs=1e-4) and float(out[0, 1]) == pytest.approx(0.5, abs=1e-5)
    assert out[0, 3] == a[0, 3] and bool(shield.last_changed[0])
    safe = torch.tensor([[-1.0, 0.0, 0.0, 1.0]])
    assert shield(safe) is safe


def test_delta_guard_filters_each_tick_from_that_ticks_measured_hand():
    """Under a latency the delta-action filter is the control loop's guard (``DeltaGuard``): it takes the hand from
    the tick's observation, not from whenever the policy call started, and ``radp eval --run.latency`` builds it."""
    from radp_bench.guides import DeltaGuard, DeltaShield

    class _Task:
        def part(self, obs, name):
            assert name == "ee"
            return np.asarray(obs)[:, :3]

    sph = Spheres(torch.tensor([[[0.05, 0.0, 0.0]]]), torch.tensor([[0.02]]), torch.zeros(1, 1, 3), dt=DT)
    f = SafetyFilter(sph, margin=0.01, gamma=0.3, max_step=0.01, current=torch.zeros(1, 3))
    guard = DeltaGuard(DeltaShield(f, scale=0.01), _Task())
    a = np.array([[1.0, 0.0, 0.0, -0.7]])
    far = guard(a, np.array([[-0.2, 0.0, 0.0, 9.0]]))  # 23 cm from the surface: the action passes
    np.testing.assert_allclose(far, a)
    near = guard(a, np.array([[0.012, 0.0, 0.0, 9.0]]))  # the same action at this tick's hand is cut
    assert near[0, 0] == pytest.approx(0.24, abs=1e-4) and near[0, 3] == a[0, 3]
    # whatever the projection asks, the guard's deltas stay in the action box: the control loop bypasses a guard
    # whose action leaves it (152 bypassed ticks in 8 pick-place-wall episodes before the clip, 0 after)
    guard.shield = lambda actions: actions * torch.tensor([1.3, -1.2, 0.5, 1.0], dtype=actions.dtype)
    guard.shield.set_hand = lambda ee: None
    np.testing.assert_allclose(guard(a, np.zeros((1, 4))), [[1.0, 0.0, 0.0, -0.7]])
    np.testing.assert_allclose(guard(np.array([[1.0, 1.0, 1.0, 1.0]]), np.zeros((1, 4))), [[1.0, -1.0, 0.5, 1.0]])

    from radp_bench.methods import Method, RunConfig, _build
    from radp_bench.presets import radp_pick
    from radp_bench.task import get_task

    task = get_task("pick-place-wall-v3")
    envs = [task.make_env("wall")]
    envs[0].reset(seed=0)
    from tests.conftest import tiny_policy

    pol = tiny_policy(obs_dim=39, action_dim=4)
    _, ctrl = _build(task, Method.RADP, pol, envs, radp_pick(), RunConfig(latency=2), guided=True)
    assert isinstance(ctrl.guard, DeltaGuard)  # in the loop, not inside the policy call
    _, sync = _build(task, Method.RADP, pol, envs, radp_pick(), RunConfig(latency=None), guided=True)
    assert getattr(sync, "guard", None) is None
