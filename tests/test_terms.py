"""Guidance terms: gradients (gradcheck, sympy references), algebra properties, data slots, bad input."""

import math

import numpy as np
import pytest
import sympy as sp
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from radp_guide import AccelLimit, Repel, RepelPath, RepelSwept, SpeedLimit, Spheres, Sum, Waypoint, WorkspaceBox

D64 = torch.float64


def _traj(B=2, H=5, seed=0, scale=0.1):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B, H, 3, generator=g, dtype=D64) * scale).requires_grad_(True)


def _terms():
    sph = Spheres(torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.05, 0.0]], dtype=D64), torch.tensor([0.05, 0.04]),
                  velocities=torch.tensor([[0.1, 0.0, 0.0], [0.0, 0.0, 0.0]]), dt=0.1)
    return {
        "repel_metric": Repel(sph, form="metric", margin=0.2),
        "repel_sigmoid": Repel(sph, form="sigmoid"),
        "repel_swept": RepelSwept(sph, margin=0.2),
        "repel_sight": RepelSwept(sph, margin=0.2, anchor=torch.tensor([0.3, 0.02, 0.01], dtype=D64)),
        "repel_sight_moving": RepelSwept(sph, margin=0.2, anchor=torch.tensor([0.3, 0.02, 0.01], dtype=D64),
                                         anchor_speed=0.8),
        "repel_sight_beyond": RepelSwept(sph, margin=0.2, anchor=torch.tensor([0.12, 0.02, 0.01], dtype=D64),
                                         anchor_speed=0.8, beyond_anchor=True),
        "repel_sight_reach": RepelSwept(sph, margin=0.2, anchor=torch.tensor([0.3, 0.02, 0.01], dtype=D64),
                                        anchor_speed=0.8, reach=0.1),
        "repel_lane": Repel(sph, form="metric", margin=0.2, lane=0.5),
        "repel_path": RepelPath(sph, margin=0.2, current=torch.tensor([-0.1, 0.0, 0.0], dtype=D64)),
        "waypoint_any": Waypoint(torch.tensor([[0.05, 0.0, 0.02]], dtype=D64), tol=0.01),
        "waypoint_steps": Waypoint(torch.tensor([[0.05, 0.0, 0.02], [0.0, 0.1, 0.0]], dtype=D64), steps=[1, 3]),
        "speed": SpeedLimit(v_max=0.3, dt=0.1, current=torch.zeros(3)),
        "speed_per_axis": SpeedLimit(v_max=[0.3, 0.2, 0.4], dt=0.1, current=torch.zeros(3), per_axis=True),
        "accel": AccelLimit(a_max=2.0, dt=0.1, current=torch.zeros(3), previous=torch.zeros(3)),
        "box": WorkspaceBox([-0.05, -0.05, -0.05], [0.05, 0.05, 0.05]),
    }


@pytest.mark.parametrize("name", list(_terms()))
def test_gradcheck_each_term(name):
    term = _terms()[name]
    x = _traj()
    assert torch.autograd.gradcheck(lambda t: term.per_step(t), (x,), eps=1e-6, atol=1e-5)
    assert term(x).shape == (2,) and term.per_step(x).shape == (2, 5)


def test_gradcheck_sums_and_scaled_sums():
    t = _terms()
    guide = t["repel_metric"] + 0.5 * t["waypoint_any"] + t["speed"] * 2.0 + sum([t["box"], t["accel"]])
    x = _traj()
    assert torch.autograd.gradcheck(lambda y: guide(y), (x,), eps=1e-6, atol=1e-5)


# ---------------------------------------------------------------------- sympy references
def _sympy_grad(expr_fn, x_np):
    """Symbolic gradient of a scalar expression of a (H, 3) trajectory, evaluated at x_np."""
    H = x_np.shape[0]
    X = sp.Matrix(H, 3, lambda i, j: sp.Symbol(f"x_{i}_{j}", real=True))
    f = expr_fn(X)
    grad = [sp.diff(f, X[i, j]) for i in range(H) for j in range(3)]
    fn = sp.lambdify(list(X), [f, *grad], "math")
    out = fn(*x_np.reshape(-1).tolist())
    return out[0], np.array(out[1:]).reshape(H, 3)


def _check_against_sympy(term, expr_fn, seed):
    x = _traj(B=1, H=4, seed=seed)
    cost = term(x)
    (g,) = torch.autograd.grad(cost.sum(), x)
    f_ref, g_ref = _sympy_grad(expr_fn, x.detach()[0].numpy())
    assert math.isclose(float(cost.detach()), f_ref, rel_tol=1e-9, abs_tol=1e-12)
    np.testing.assert_allclose(g[0].numpy(), g_ref, rtol=1e-7, atol=1e-10)


def _norm(v, eps=1e-6):
    return sp.sqrt(sum(c**2 for c in v) + eps**2)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_repel_metric_matches_sympy(seed):
    c, r, m = [0.02, -0.01, 0.0], 0.05, 0.3
    term = Repel(Spheres(torch.tensor([c], dtype=D64), torch.tensor([r], dtype=D64)), form="metric", margin=m)

    def expr(X):
        out = 0
        for i in range(X.rows):
            s = _norm([X[i, j] - c[j] for j in range(3)]) - r
            out += sp.Max(0, m - s) ** 2 / m**2
        return out

    _check_against_sympy(term, expr, seed)


@pytest.mark.parametrize("seed", [0, 1])
def test_repel_sigmoid_matches_sympy(seed):
    c, r, lam, om = [0.02, -0.01, 0.0], 0.05, 50.0, 100.0
    term = Repel(Spheres(torch.tensor([c], dtype=D64), torch.tensor([r], dtype=D64)), form="sigmoid")

    def expr(X):
        out = 0
        for i in range(X.rows):
            d2 = sum((X[i, j] - c[j]) ** 2 for j in range(3))
            out += om / (1 + sp.exp(lam * (d2 - r**2)))
        return out

    _check_against_sympy(term, expr, seed)


@pytest.mark.parametrize("seed", [0, 1])
def test_waypoint_softmin_matches_sympy(seed):
    p, tol, T, s = [0.05, 0.0, 0.02], 0.01, 1.0, 0.01
    term = Waypoint(torch.tensor([p], dtype=D64), tol=tol, temperature=T, scale=s)

    def expr(X):
        c = [sp.Max(0, _norm([X[i, j] - p[j] for j in range(3)]) - tol) ** 2 / s**2 for i in range(X.rows)]
        w = [sp.exp(-ci / T) for ci in c]
        return sum(wi * ci for wi, ci in zip(w, c, strict=True)) / sum(w)

    _check_against_sympy(term, expr, seed)


@pytest.mark.parametrize("seed", [0, 1])
def test_speed_limit_matches_sympy(seed):
    vmax, dt, cur = 0.3, 0.1, [0.01, 0.0, -0.02]
    term = SpeedLimit(v_max=vmax, dt=dt, current=torch.tensor(cur, dtype=D64))

    def expr(X):
        prev = cur
        out = 0
        for i in range(X.rows):
            v = _norm([X[i, j] - prev[j] for j in range(3)]) / dt
            out += sp.Max(0, v - vmax) ** 2 / vmax**2
            prev = [X[i, j] for j in range(3)]
        return out

    _check_against_sympy(term, expr, seed)


@pytest.mark.parametrize("seed", [0, 1])
def test_per_axis_speed_limit_matches_sympy(seed):
    vmax, dt, cur = [0.3, 0.2, 0.4], 0.1, [0.01, 0.0, -0.02]
    term = SpeedLimit(v_max=vmax, dt=dt, current=torch.tensor(cur, dtype=D64), per_axis=True)

    def expr(X):
        prev = cur
        out = 0
        for i in range(X.rows):
            for j in range(3):
                out += sp.Max(0, sp.Abs(X[i, j] - prev[j]) / dt - vmax[j]) ** 2 / vmax[j] ** 2
            prev = [X[i, j] for j in range(3)]
        return out

    _check_against_sympy(term, expr, seed)


def test_per_axis_speed_limit_is_a_box_not_a_ball():
    # 1 cm along each axis in one 0.0125 s step: 0.8 m/s per axis, 1.39 m/s Euclidean
    traj = torch.full((1, 1, 3), 0.01, dtype=D64)
    box = SpeedLimit(v_max=0.8, dt=0.0125, current=torch.zeros(3, dtype=D64), per_axis=True)
    ball = SpeedLimit(v_max=0.8, dt=0.0125, current=torch.zeros(3, dtype=D64))
    assert box(traj).item() == pytest.approx(0.0, abs=1e-12)
    scalar_tensor = SpeedLimit(v_max=torch.tensor(0.8), dt=0.0125, current=torch.zeros(3, dtype=D64), per_axis=True)
    assert scalar_tensor(traj).item() == pytest.approx(0.0, abs=1e-12)
    assert ball(traj).item() > 0.5
    with pytest.raises(ValueError, match="v_max"):
        SpeedLimit(v_max=[0.3, -1.0, 0.2], dt=0.1, per_axis=True)


# ---------------------------------------------------------------------- algebra properties
floats = st.floats(min_value=0.0, max_value=3.0, allow_nan=False)  # weights are >= 0: terms are costs


@settings(max_examples=50, deadline=None)
@given(w=st.floats(max_value=-1e-300, allow_nan=False, allow_infinity=False), nest=st.booleans())
def test_any_negative_weight_is_rejected(w, nest):
    t = _terms()
    with pytest.raises(ValueError, match="must be >= 0|NaN or inf"):  # w * 2 may overflow to -inf
        (w * (2.0 * t["repel_metric"])) if nest else w * t["waypoint_any"]


@settings(max_examples=25, deadline=None)
@given(a=floats, b=floats, seed=st.integers(0, 1000))
def test_linearity_of_values_and_gradients(a, b, seed):
    t = _terms()
    A, B = t["repel_metric"], t["waypoint_any"]
    x = _traj(seed=seed)
    lhs = (a * A + b * B)(x)
    rhs = a * A(x) + b * B(x)
    torch.testing.assert_close(lhs, rhs)
    (gl,) = torch.autograd.grad(lhs.sum(), x)
    (ga,) = torch.autograd.grad(A(x).sum(), x)
    (gb,) = torch.autograd.grad(B(x).sum(), x)
    scale = float((a * ga).abs().max() + (b * gb).abs().max()) + 1.0
    torch.testing.assert_close(gl, a * ga + b * gb, rtol=1e-10, atol=1e-10 * scale)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 1000))
def test_associativity_sum_builtin_and_flattening(seed):
    t = _terms()
    A, B, C = t["speed"], t["box"], t["waypoint_any"]
    x = _traj(seed=seed)
    torch.testing.assert_close(((A + B) + C)(x), (A + (B + C))(x))
    torch.testing.assert_close(sum([A, B, C])(x), (A + B + C)(x))
    assert len((A + B + C).terms) == 3 and isinstance(sum([A, B]), Sum)
    # breakdown names each leaf and sums to the total
    bd = (A + 2.0 * B + C).breakdown(x)
    assert set(bd) == {"speed_limit", "workspace_box", "waypoint"}
    torch.testing.assert_close(sum(bd.values()), (A + 2.0 * B + C)(x))


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 1000))
def test_batch_equals_per_item_loop(seed):
    guide = sum(_terms().values())
    x = _traj(B=4, seed=seed).detach()
    batched = guide(x)
    looped = torch.cat([guide(x[i : i + 1]) for i in range(4)])
    torch.testing.assert_close(batched, looped)


@settings(max_examples=10, deadline=None)
@given(cx=floats, cy=floats, seed=st.integers(0, 1000))
def test_update_equals_rebuilding(cx, cy, seed):
    new_c = torch.tensor([[cx * 0.05, cy * 0.05, 0.0]], dtype=D64)
    repel = Repel(Spheres(torch.zeros(1, 3, dtype=D64), torch.tensor([0.05])), margin=0.2)
    guide = repel + SpeedLimit(0.3, 0.1)
    guide.update(centers=new_c, current=torch.full((3,), 0.01))
    rebuilt = Repel(Spheres(new_c, torch.tensor([0.05])), margin=0.2) + SpeedLimit(
        0.3, 0.1, current=torch.full((3,), 0.01)
    )
    x = _traj(seed=seed)
    torch.testing.assert_close(guide(x), rebuilt(x))


def test_weights_tensor_and_noise_level_callable():
    t = _terms()["box"]
    x = _traj(H=4)
    w = torch.tensor([1.0, 0.0, 0.0, 2.0])
    torch.testing.assert_close((w * t).per_step(x), t.per_step(x) * w)
    levels = torch.tensor([[4, 8, 12, 16]] * 2)
    anneal = t * (lambda k: 1.0 / k.to(D64))
    torch.testing.assert_close(anneal.per_step(x, levels), t.per_step(x) / levels)
    with pytest.raises(ValueError, match="levels"):
        anneal(x)
    with pytest.raises(ValueError, match="broadcast"):
        (torch.ones(7) * t)(x)


def test_dynamic_obstacle_is_extrapolated_along_the_horizon():
    sph = Spheres(torch.zeros(1, 3), torch.tensor([0.05]), velocities=torch.tensor([[1.0, 0.0, 0.0]]), dt=0.1)
    term = Repel(sph, margin=0.01)
    H = 4
    # a trajectory that sits exactly where the obstacle will be at each step is penalised at every step
    traj = torch.stack([torch.tensor([0.1 * (h + 1), 0.0, 0.0]) for h in range(H)]).unsqueeze(0)
    assert (term.per_step(traj) > 0).all()
    assert (term.per_step(torch.zeros(1, H, 3))[0, 1:] == 0).all()


@pytest.mark.parametrize("make,match", [
    (lambda: Spheres(torch.zeros(1, 3), torch.tensor([-0.1])), "radii must be > 0"),
    (lambda: Spheres(torch.zeros(1, 3), torch.tensor([0.0])), "radii must be > 0"),
    (lambda: Spheres(torch.tensor([[float("nan"), 0, 0]]), torch.tensor([0.1])), "centers contains NaN"),
    (lambda: Spheres(torch.tensor([[float("inf"), 0, 0]]), torch.tensor([0.1])), "centers contains NaN or inf"),
    (lambda: Spheres(torch.zeros(1, 3), torch.tensor([50.0])), "millimetres"),
    (lambda: Spheres(torch.zeros(1, 2), torch.tensor([0.1])), r"\(M, 3\)"),
    (lambda: Waypoint(torch.zeros(1, 2)), r"\(P, 3\)"),
    (lambda: SpeedLimit(v_max=0.0, dt=0.1), "v_max must be"),
    (lambda: SpeedLimit(v_max=1.0, dt=-0.1), "dt must be"),
    (lambda: AccelLimit(a_max=1.0, dt=0.0), "dt must be"),
    (lambda: 0.5 * Repel(Spheres(torch.zeros(1, 3), torch.tensor([0.1]))) * float("nan"), "weight of repel contains"),
    (lambda: WorkspaceBox([0, 0, 0], [0, 1, 1]), "lo < hi"),
])
def test_bad_construction_raises(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_bad_trajectories_and_updates_raise():
    repel = Repel(Spheres(torch.zeros(1, 3), torch.tensor([0.1])))
    with pytest.raises(ValueError, match=r"D=3"):
        repel(torch.zeros(1, 4, 2))
    with pytest.raises(ValueError, match=r"\(B, H, D\)"):
        repel(torch.zeros(4, 3))
    with pytest.raises(ValueError, match="available slots"):
        repel.update(waypoints=torch.zeros(1, 3))
    with pytest.raises(ValueError, match="velocities must have the shape"):
        repel.update(velocities=torch.zeros(2, 3))
    with pytest.raises(ValueError, match="different trajectory dimensions"):
        repel + SpeedLimit(1.0, 0.1, dim=7)


def test_terms_sharing_spheres_check_one_update_once_and_still_reject_bad_data(monkeypatch):
    import radp_guide.geometry as geometry

    sph = Spheres(torch.zeros(2, 3), torch.tensor([0.1, 0.1]))
    term = Repel(sph) + RepelSwept(sph, anchor=torch.zeros(3))
    checked = []
    real = geometry.as_data
    monkeypatch.setattr(geometry, "as_data", lambda v, name, like=None: checked.append(name) or real(v, name, like))
    c, r = torch.tensor([[0.3, 0.0, 0.0], [0.0, 0.3, 0.0]]), torch.tensor([0.05, 0.07])
    term.update(centers=c, radii=r)  # both terms receive the same tensors: checked once
    assert checked.count("centers") == 1 and checked.count("radii") == 1
    assert sph.centers is c and torch.equal(sph.radii, r)
    with pytest.raises(ValueError, match="centers contains NaN"):  # a new tensor is checked again
        term.update(centers=torch.tensor([[float("nan"), 0.0, 0.0], [0.0, 0.3, 0.0]]))
    assert sph.centers is c  # all or nothing


def test_swept_repulsion_pushes_the_first_action_sideways():
    """A path heading straight through a sphere: the swept cost's gradient on x_0 has a sideways component."""
    sph = Spheres(torch.tensor([[0.2, 0.01, 0.0]], dtype=D64), torch.tensor([0.05], dtype=D64))
    traj = torch.stack([torch.tensor([0.02 * h, 0.0, 0.0], dtype=D64) for h in range(16)]).unsqueeze(0)
    traj.requires_grad_(True)
    (g_swept,) = torch.autograd.grad(RepelSwept(sph, margin=0.05)(traj).sum(), traj)
    assert abs(float(g_swept[0, 0, 1])) > 1e-3  # sideways (y) component on the first action
    assert abs(float(g_swept[0, 0, 1])) > abs(float(g_swept[0, 0, 0]))  # more sideways than backwards


@pytest.mark.parametrize("seed", [0, 1])
def test_line_of_sight_repulsion_matches_sympy(seed):
    c, r, m, goal = [0.02, -0.01, 0.0], 0.05, 0.3, [0.3, 0.05, -0.02]
    term = RepelSwept(Spheres(torch.tensor([c], dtype=D64), torch.tensor([r], dtype=D64)), margin=m,
                      anchor=torch.tensor(goal, dtype=D64))
    # sympy differentiates nested Min/Max slowly: pick each clamp's branch at the test point (the gradient is the
    # branch's gradient there), so the reference is a smooth expression
    x_num = _traj(B=1, H=4, seed=seed).detach()[0].numpy()

    def branch_t(i):
        seg = np.array(goal) - x_num[i]
        t = float((np.array(c) - x_num[i]) @ seg / (seg @ seg + 1e-12))
        return "lo" if t <= 0 else ("hi" if t >= 1 else "in")

    def expr(X):
        out = 0
        for i in range(X.rows):
            x = [X[i, j] for j in range(3)]
            seg = [goal[j] - x[j] for j in range(3)]
            t = {"lo": 0, "hi": 1}.get(branch_t(i))
            if t is None:
                t = sum((c[j] - x[j]) * seg[j] for j in range(3)) / (sum(s_**2 for s_ in seg) + 1e-12)
            s = _norm([x[j] + t * seg[j] - c[j] for j in range(3)]) - r
            out += sp.Max(0, m - s) ** 2 / m**2
        return out

    assert {branch_t(i) for i in range(4)} & {"in"}  # the interesting branch is exercised
    _check_against_sympy(term, expr, seed)


def test_line_of_sight_sees_through_a_sphere_that_will_have_moved_on():
    """Goal 0.3 m ahead, a sphere on the line moving sideways at 1 m/s: gone when the arm gets there."""
    goal = torch.tensor([0.3, 0.0, 0.0], dtype=D64)
    traj = torch.zeros(1, 1, 3, dtype=D64)
    c, r = torch.tensor([[0.15, 0.0, 0.0]], dtype=D64), torch.tensor([0.05], dtype=D64)
    v = torch.tensor([[0.0, 1.0, 0.0]], dtype=D64)
    frozen = RepelSwept(Spheres(c, r, velocities=v), margin=0.05, anchor=goal)
    moving = RepelSwept(Spheres(c, r, velocities=v), margin=0.05, anchor=goal, anchor_speed=0.8)
    static = RepelSwept(Spheres(c, r), margin=0.05, anchor=goal, anchor_speed=0.8)
    assert float(frozen(traj)) > 1.0  # the line passes through the (frozen) sphere
    assert float(moving(traj)) == 0.0  # at 0.8 m/s the arm reaches x = 0.15 after the sphere left (y > 0.18)
    assert float(static(traj)) == pytest.approx(float(RepelSwept(Spheres(c, r), margin=0.05, anchor=goal)(traj)))
    with pytest.raises(ValueError, match="anchor_speed"):
        RepelSwept(Spheres(c, r), anchor=goal, anchor_speed=0.0)
    with pytest.raises(ValueError, match=r"anchor must have shape \(3,\) or \(B, 3\)"):
        frozen.update(anchor=torch.zeros(2, 2))


def test_line_of_sight_beyond_the_anchor_charges_only_what_the_anchor_does_not():
    """A goal 3 cm from a sphere's surface, inside the 5 cm margin: every segment to it costs at least the goal's own
    cost, which no plan can remove; beyond_anchor charges the segments only for coming closer than the goal."""
    c, r = torch.tensor([[0.0, 0.0, 0.0]], dtype=D64), torch.tensor([0.05], dtype=D64)
    goal = torch.tensor([0.08, 0.0, 0.0], dtype=D64)
    sph = Spheres(c, r)
    plain = RepelSwept(sph, margin=0.05, anchor=goal)
    beyond = RepelSwept(sph, margin=0.05, anchor=goal, beyond_anchor=True)
    floor = float(Repel(sph, margin=0.05)(goal.view(1, 1, 3)))
    behind = torch.tensor([[[0.2, 0.0, 0.0], [0.15, 0.05, 0.0]]], dtype=D64)  # the goal: between them and the sphere
    across = torch.tensor([[[-0.1, 0.0, 0.0]]], dtype=D64)  # the segment passes through the sphere
    assert floor > 0.1
    assert float(plain(behind)) == pytest.approx(2 * floor)  # the floor, at both steps
    assert float(beyond(behind)) == 0.0
    assert float(beyond(across)) == pytest.approx(float(plain(across)) - floor)  # the rest is still charged
    assert float(beyond(across)) > 1.0
    with pytest.raises(ValueError, match="beyond_anchor"):
        RepelSwept(sph, beyond_anchor=True)


def test_line_of_sight_with_a_reach_keeps_only_the_next_metres_clear():
    sph = Spheres(torch.tensor([[0.2, 0.0, 0.0]], dtype=D64), torch.tensor([0.03], dtype=D64))
    goal = torch.tensor([0.4, 0.0, 0.0], dtype=D64)
    x = torch.tensor([[[0.0, 0.0, 0.0], [0.05, 0.01, 0.0]]], dtype=D64)
    full = RepelSwept(sph, margin=0.05, anchor=goal)
    cut = RepelSwept(sph, margin=0.05, anchor=goal, reach=0.06)
    assert float(full(x)) > 1.0 and float(cut(x)) == 0.0  # its margin starts beyond the first 6 cm
    # the cut line is the segment to the point `reach` metres along the way: the same cost as anchoring there
    x1 = x[:, 1:]
    stop = x1[0, 0] + 0.18 * (goal - x1[0, 0]) / (goal - x1[0, 0]).norm()
    near = RepelSwept(sph, margin=0.05, anchor=goal, reach=0.18)
    assert float(near(x1)) > 0.1
    assert float(near(x1)) == pytest.approx(float(RepelSwept(sph, margin=0.05, anchor=stop)(x1)), rel=1e-9)
    # nearer to the goal than the reach: the whole remaining line
    close = torch.tensor([[[0.35, 0.0, 0.0]]], dtype=D64)
    assert float(RepelSwept(sph, anchor=goal, reach=0.1)(close)) == float(RepelSwept(sph, anchor=goal)(close))
    for bad in (dict(reach=0.1), dict(reach=0.1, anchor=goal, beyond_anchor=True), dict(reach=-1.0, anchor=goal)):
        with pytest.raises(ValueError, match="reach"):
            RepelSwept(sph, **bad)


def test_line_of_sight_gradient_steers_sideways_from_head_on():
    """Planned points heading straight at a sphere 1 cm off the line to the goal: the sight cost pushes them
    sideways (away from the sphere's offset), not backwards."""
    sph = Spheres(torch.tensor([[0.15, 0.01, 0.0]], dtype=D64), torch.tensor([0.05], dtype=D64))
    traj = torch.stack([torch.tensor([0.01 * h, 0.0, 0.0], dtype=D64) for h in range(4)]).unsqueeze(0)
    traj.requires_grad_(True)
    term = RepelSwept(sph, margin=0.05, anchor=torch.tensor([0.3, 0.0, 0.0], dtype=D64))
    (g,) = torch.autograd.grad(term(traj).sum(), traj)
    # descent direction -g: towards -y (away from the sphere's +1 cm offset), hardly along x
    assert float(-g[0, 0, 1]) < 0 and abs(float(g[0, 0, 1])) > 3 * abs(float(g[0, 0, 0]))


def test_path_repulsion_charges_motion_between_points_outside_the_sphere():
    sph = Spheres(torch.tensor([[0.0, 0.0, 0.0]], dtype=D64), torch.tensor([0.05], dtype=D64))
    traj = torch.tensor([[[0.2, 0.0, 0.0]]], dtype=D64)  # one target 20 cm beyond the sphere
    cur = torch.tensor([-0.2, 0.0, 0.0], dtype=D64)  # the arm is 20 cm before it: the motion crosses it
    assert float(Repel(sph, margin=0.05)(traj)) == 0.0
    path = RepelPath(sph, margin=0.05, current=cur)
    assert float(path(traj)) > 1.0
    assert float(RepelPath(sph, margin=0.05)(traj)) == 0.0  # no current state: the first segment is a point
    with pytest.raises(ValueError, match="current must have shape"):
        path.update(current=torch.zeros(4))


def test_waypoint_active_mask_switches_points_off():
    wp = Waypoint(torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=D64))
    x = torch.zeros(1, 3, 3, dtype=D64)
    both = wp(x)
    wp.update(active=torch.tensor([True, False]))
    one = wp(x)
    wp.update(active=torch.tensor([False, False]))
    assert float(one) < float(both) and float(wp(x)) == 0.0
    with pytest.raises(ValueError, match="mask"):
        wp.update(active=torch.ones(3, dtype=torch.bool))


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_breakdown_names_the_leaves_whatever_the_nesting(data):
    """Random sums / weights / identity ``through`` maps over the same leaves in the same order: the breakdown
    always has the flat sum's keys and values."""
    x = torch.rand(2, 5, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 0.5
    leaves = [SpeedLimit(v_max=0.1, dt=0.1), WorkspaceBox([0.1] * 3, [0.3] * 3), WorkspaceBox([0.0] * 3, [0.2] * 3),
              Waypoint(torch.tensor([[0.2, 0.2, 0.2]], dtype=torch.float64))]

    def build(ts):
        if len(ts) == 1:
            t = ts[0]
            choice = data.draw(st.sampled_from(["leaf", "scaled", "through"]))
            return t if choice == "leaf" else (1.0 * t if choice == "scaled" else t.through(lambda q: q * 1.0))
        cut = data.draw(st.integers(1, len(ts) - 1))
        t = build(ts[:cut]) + build(ts[cut:])
        wrap = data.draw(st.sampled_from(["none", "scaled", "through"]))
        return t if wrap == "none" else (1.0 * t if wrap == "scaled" else t.through(lambda q: q * 1.0))

    nested = build(leaves)
    flat = sum(leaves)
    bd, ref = nested.breakdown(x), flat.breakdown(x)
    assert list(bd) == list(ref) == ["speed_limit", "workspace_box", "workspace_box_1", "waypoint"]
    for k in ref:
        torch.testing.assert_close(bd[k], ref[k])
    torch.testing.assert_close(sum(bd.values()), nested(x))


def test_servo_model_matches_its_recursion_steady_lag_and_gradcheck_float64():
    from radp_guide import ServoModel

    a = torch.tensor([0.1, 0.2, 0.05], dtype=torch.float64)
    b = torch.tensor([0.3, 0.0, 0.6], dtype=torch.float64)
    q0, qm1 = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64), torch.tensor([0.09, -0.2, 0.31], dtype=torch.float64)
    servo = ServoModel(a, b, measured=q0, previous=qm1)
    cmd = torch.randn(2, 6, 3, dtype=torch.float64)
    out = servo(cmd)
    q, p = q0.expand(2, 3).clone(), qm1.expand(2, 3).clone()  # the recursion written out
    for h in range(6):
        q, p = q + a * (cmd[:, h] - q) + b * (q - p), q
        assert torch.allclose(out[:, h], q)
    # a command ramp at v per step, from a start already moving at v: the arm trails by v (1 - b) / a
    v = 0.01
    lag = v * (1 - b) / a
    start = torch.zeros(3, dtype=torch.float64)
    steady = ServoModel(a, b, measured=start - lag, previous=start - lag - v)
    ramp = (torch.arange(1, 401, dtype=torch.float64) * v).view(1, -1, 1).expand(1, 400, 3) - v
    trail = ramp[0, -1] - steady(ramp)[0, -1]
    # the error before a command is the lag; the step it causes moves the arm v closer: lag - v behind after it
    assert torch.allclose(trail, lag - v, atol=1e-9)
    x = torch.randn(1, 5, 3, dtype=torch.float64, requires_grad=True)
    torch.autograd.gradcheck(servo, (x,))
    with pytest.raises(ValueError, match="a > 0"):
        ServoModel(torch.tensor([0.0]), torch.tensor([0.1]))
    with pytest.raises(ValueError, match="unstable"):
        ServoModel(torch.tensor([2.5]), torch.tensor([0.1]))
    with pytest.raises(ValueError, match="set_state"):
        ServoModel(a, b)(cmd)
    with pytest.raises(ValueError, match=r"measured must be \(3,\)"):
        servo.set_state(torch.zeros(4))


def test_accel_limit_free_start_charges_only_the_plans_own_second_differences():
    x = torch.randn(2, 7, 3, dtype=torch.float64, requires_grad=True)
    term = AccelLimit(0.5, 0.1, free_start=True)
    xd = x.detach()
    c = term.per_step(xd)
    acc = (xd[:, 2:] - 2 * xd[:, 1:-1] + xd[:, :-2]).norm(dim=-1) / 0.1**2
    want = torch.relu(acc - 0.5).div(0.5).pow(2)
    assert torch.allclose(c[:, 2:], want, atol=1e-9) and float(c[:, :2].abs().max()) == 0.0
    assert float(term(xd + torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)).sum()) == pytest.approx(
        float(term(xd).sum()))  # where the plan starts does not matter
    torch.autograd.gradcheck(lambda t: term(t), (x,))
    with pytest.raises(ValueError, match="free_start"):
        AccelLimit(0.5, 0.1, current=torch.zeros(3), free_start=True)


def test_lane_repulsion_steps_out_of_the_way_and_leaves_still_spheres_alone():
    """A sphere heading straight at a point: the point repulsion pushes the point ahead of the sphere (along its
    motion); the lane's gradient is perpendicular to the motion. A still sphere's lane is the sphere."""
    v = torch.tensor([[-0.5, 0.0, 0.0]], dtype=D64)
    moving = Spheres(torch.tensor([[0.2, 0.0, 0.0]], dtype=D64), torch.tensor([0.05], dtype=D64), velocities=v,
                     dt=0.0125)
    x = torch.tensor([[[0.0, 0.01, 0.0]]], dtype=D64, requires_grad=True)  # 1 cm off the sphere's line
    point, lane = Repel(moving, margin=0.1), Repel(moving, margin=0.1, lane=0.5)
    assert point(x).item() == 0.0 < lane(x).item()  # 15 cm away now, inside the lane the sphere sweeps
    (g,) = torch.autograd.grad(lane(x).sum(), x)
    assert abs(g[0, 0, 0].item()) < 1e-9 * g.norm().item() and g[0, 0, 1].item() < 0  # sideways, away from the line
    near = torch.tensor([[[0.1, 0.01, 0.0]]], dtype=D64, requires_grad=True)
    (gp,) = torch.autograd.grad(point(near).sum(), near)
    assert abs(gp[0, 0, 0].item()) > 3 * abs(gp[0, 0, 1].item())  # the point repulsion: mostly along the motion
    still = Spheres(torch.tensor([[0.05, 0.02, 0.0]], dtype=D64), torch.tensor([0.03], dtype=D64), dt=0.0125)
    y = torch.randn(3, 4, 3, dtype=D64) * 0.05
    torch.testing.assert_close(Repel(still, margin=0.1, lane=2.0)(y), Repel(still, margin=0.1)(y))
    with pytest.raises(ValueError, match="lane"):
        Repel(still, lane=-1.0)
