"""Obstacles of any shape (issue #30): point sets, boxes, capsules. gradcheck in float64, sympy references of the
signed distances and their gradients, the hinge's support, masking and slot names."""

import math

import numpy as np
import pytest
import sympy as sp
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from radp_guide import Repel, Spheres, Waypoint
from radp_guide.shapes import RepelBoxes, RepelCapsules, RepelPoints, box_sdf

D64 = torch.float64


def _traj(B=2, H=5, seed=0, scale=0.1):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B, H, 3, generator=g, dtype=D64) * scale).requires_grad_(True)


def _rot(axis, angle):
    a = torch.tensor(axis, dtype=D64) / torch.tensor(axis, dtype=D64).norm()
    K = torch.tensor([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]], dtype=D64)
    return torch.eye(3, dtype=D64) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def _terms():
    g = torch.Generator().manual_seed(3)
    pts = torch.randn(2, 7, 3, generator=g, dtype=D64) * 0.08
    valid = torch.ones(2, 7, dtype=torch.bool)
    valid[1, 4:] = False
    return {
        "points": RepelPoints(pts, valid, radius=0.01, margin=0.1, softness=0.01),
        # a gripper's body points around each trajectory point, moving points, an anchor in one environment
        "points_body": RepelPoints(pts, valid, radius=0.01, margin=0.1, softness=0.01,
                                   velocities=torch.randn(2, 7, 3, generator=g, dtype=D64) * 0.2, dt=0.05,
                                   body=[[0.0, 0.0, 0.0], [0.0, 0.03, -0.02], [0.02, -0.03, 0.04]],
                                   anchor=torch.tensor([[0.1, 0.1, 0.1], [float("nan")] * 3], dtype=D64)),
        "boxes": RepelBoxes(torch.tensor([[0.0, 0.05, 0.0], [0.1, -0.1, 0.05]], dtype=D64),
                            torch.tensor([[0.05, 0.02, 0.08], [0.03, 0.03, 0.03]], dtype=D64),
                            torch.stack([_rot([0, 0, 1], 0.4), _rot([1, 1, 0], 1.1)]), margin=0.1),
        "capsules": RepelCapsules(torch.tensor([[0.0, 0.0, -0.1], [0.1, 0.0, 0.0]], dtype=D64),
                                  torch.tensor([[0.0, 0.0, 0.1], [0.1, 0.1, 0.0]], dtype=D64),
                                  torch.tensor([0.03, 0.02], dtype=D64), margin=0.1),
    }


@pytest.mark.parametrize("name", ["points", "points_body", "boxes", "capsules"])
def test_gradcheck_float64(name):
    term = _terms()[name]
    x = _traj()
    assert torch.autograd.gradcheck(lambda t: term.per_step(t), (x,), eps=1e-6, atol=1e-5)
    assert term(x).shape == (2,) and (term(x) > 0).all()  # the data sits in the trajectory's reach


def _sympy_check(term, expr, x):
    """cost and gradient of ``term`` on x (1, H, 3) against a sympy expression of the (H, 3) symbols."""
    H = x.shape[1]
    X = sp.Matrix(H, 3, lambda i, j: sp.Symbol(f"x_{i}_{j}", real=True))
    f = expr(X)
    fn = sp.lambdify(list(X), [f, *[sp.diff(f, X[i, j]) for i in range(H) for j in range(3)]], "math")
    out = fn(*x.detach()[0].reshape(-1).tolist())
    cost = term(x)
    (g,) = torch.autograd.grad(cost.sum(), x)
    assert math.isclose(float(cost.detach()), out[0], rel_tol=1e-9, abs_tol=1e-12)
    np.testing.assert_allclose(g[0].numpy(), np.array(out[1:]).reshape(H, 3), rtol=1e-7, atol=1e-10)


def _norm(v, eps=1e-6):
    return sp.sqrt(sum(c**2 for c in v) + eps**2)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rotated_box_matches_sympy(seed):
    c, h, m = [0.01, 0.02, -0.01], [0.04, 0.02, 0.06], 0.2
    R = _rot([1, 2, 3], 0.7)
    term = RepelBoxes(torch.tensor([c], dtype=D64), torch.tensor([h], dtype=D64), R[None], margin=m)
    Rs = sp.Matrix(R.tolist())
    x = _traj(B=1, H=4, seed=seed)  # random points: inside and outside, at a face, an edge or a corner
    xn = x.detach()[0].numpy()

    def expr(X):  # |.|, relu, max and the hinge written as the piece that is active at xn (no kink within 1e-9)
        out = 0
        for i in range(X.rows):
            rel = Rs.T * sp.Matrix([X[i, j] - c[j] for j in range(3)])
            reln = R.numpy().T @ (xn[i] - np.array(c))
            q = [sp.sign(reln[j]) * rel[j] - h[j] for j in range(3)]
            qn = np.abs(reln) - np.array(h)
            assert np.abs(qn).min() > 1e-9
            s = _norm([q[j] for j in range(3) if qn[j] > 0]) - 1e-6 + (q[int(np.argmax(qn))] if qn.max() < 0 else 0)
            sn = float(s.subs({X[i, j]: xn[i, j] for j in range(3)}))
            out += (m - s) ** 2 / m**2 if sn < m else 0
        return out

    _sympy_check(term, expr, x)


@pytest.mark.parametrize("seed", [0, 1])
def test_capsule_matches_sympy(seed):
    a, b, r, m = [0.0, -0.05, 0.0], [0.05, 0.05, 0.02], 0.03, 0.2
    term = RepelCapsules(torch.tensor([a], dtype=D64), torch.tensor([b], dtype=D64), torch.tensor([r], dtype=D64),
                         margin=m)
    x = _traj(B=1, H=4, seed=seed)
    xn = x.detach()[0].numpy()
    seg = [b[j] - a[j] for j in range(3)]
    L2 = sum(v**2 for v in seg) + 1e-12

    def expr(X):  # the clamp of t and the hinge as the pieces active at xn
        out = 0
        for i in range(X.rows):
            t = sum((X[i, j] - a[j]) * seg[j] for j in range(3)) / L2
            tn = float(np.dot(xn[i] - np.array(a), seg) / L2)
            t = 0 if tn <= 0 else 1 if tn >= 1 else t
            s = _norm([X[i, j] - (a[j] + t * seg[j]) for j in range(3)]) - r
            sn = float(s.subs({X[i, j]: xn[i, j] for j in range(3)}))
            out += (m - s) ** 2 / m**2 if sn < m else 0
        return out

    _sympy_check(term, expr, x)


def test_points_smooth_min_matches_sympy():
    P = [[0.02, 0.0, 0.01], [-0.03, 0.04, 0.0], [0.0, -0.05, 0.03]]
    rad, m, soft = 0.01, 0.2, 0.02
    term = RepelPoints(torch.tensor(P, dtype=D64), radius=rad, margin=m, softness=soft)

    def expr(X):
        out = 0
        for i in range(X.rows):
            d = [_norm([X[i, j] - p[j] for j in range(3)]) - rad for p in P]
            s = -soft * sp.log(sum(sp.exp(-dk / soft) for dk in d))
            out += (m - s) ** 2 / m**2  # every step lies within the margin here (checked below)
        return out

    x = _traj(B=1, H=4, seed=4, scale=0.05)
    assert (term.per_step(x) > 0).all()
    _sympy_check(term, expr, x)


def test_box_sdf_is_the_exact_distance():
    c, h = torch.zeros(1, 1, 3, dtype=D64), torch.tensor([[[0.1, 0.2, 0.3]]], dtype=D64)
    x = torch.tensor([[[0.3, 0.0, 0.0], [0.2, 0.3, 0.0], [0.0, 0.0, 0.0], [0.05, 0.1, 0.28]]], dtype=D64)
    want = [0.2, math.hypot(0.1, 0.1), -0.1, -0.02]
    np.testing.assert_allclose(box_sdf(x, c, h, None)[0, :, 0].numpy(), want, atol=2e-6)


@settings(max_examples=60, deadline=None)
@given(st.floats(0.0, 0.3), st.floats(0.01, 0.2))
def test_hinge_zero_beyond_the_margin_and_one_at_the_surface(gap, margin):
    # a point ``gap`` metres outside a wall's face, a capsule's surface, and a point set's sphere
    def t(v):
        return torch.tensor(v, dtype=D64)

    box = RepelBoxes(t([[0.0, 0.0, 0.0]]), t([[0.05, 1.0, 1.0]]), margin=margin)
    cap = RepelCapsules(t([[0.0, -1.0, 0.0]]), t([[0.0, 1.0, 0.0]]), t([0.05]), margin=margin)
    pts = RepelPoints(t([[0.0, 0.0, 0.0]]), radius=0.05, margin=margin, softness=1e-4)
    x = t([[[0.05 + gap, 0.0, 0.0]]])
    want = max(0.0, margin - gap) ** 2 / margin**2  # 1 at the surface, exactly 0 from the margin on
    for term in (box, cap, pts):
        c = float(term(x))
        assert c == pytest.approx(want, abs=2 * 2e-6 / margin)  # distances are exact to ~EPS = 1e-6 m
        if gap >= margin + 1e-5:
            assert c == 0.0


def test_masked_points_are_ignored_and_counts_may_differ_per_environment():
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(2, 6, 3, generator=g, dtype=D64) * 0.05
    valid = torch.ones(2, 6, dtype=torch.bool)
    valid[1, 2:] = False
    x = _traj(B=2, H=4, seed=1, scale=0.05).detach()
    both = RepelPoints(pts, valid, margin=0.1).per_step(x)
    alone = RepelPoints(pts[1, :2], margin=0.1).per_step(x[1:])
    torch.testing.assert_close(both[1:], alone)
    empty = RepelPoints(pts, torch.zeros(2, 6, dtype=torch.bool), margin=0.1)
    y = x.clone().requires_grad_(True)
    cost = empty(y).sum()
    (grad,) = torch.autograd.grad(cost, y)
    assert float(cost.detach()) == 0.0 and torch.isfinite(grad).all() and (grad == 0).all()


def test_a_step_down_the_gradient_leaves_the_box():
    box = RepelBoxes([[0.0, 0.0, 0.0]], [[0.1, 0.1, 0.1]], margin=0.05)
    x = torch.tensor([[[0.06, 0.01, -0.02]]], requires_grad=True)
    for _ in range(200):
        (g,) = torch.autograd.grad(box(x).sum(), x)
        x = (x - 0.002 * g / (g.norm() + 1e-12)).detach().requires_grad_(True)
    assert float(box_sdf(x.detach(), torch.zeros(1, 1, 3), torch.full((1, 1, 3), 0.1), None)) > 0.0
    assert x[0, 0, 0] > 0.1  # out through the nearest face


def test_body_points_and_an_anchor_match_sympy():
    """cost = sum over steps i and body points k of relu(h(s(x_i + b_k)) - h(s(anchor + b_k))), h the metric hinge,
    s the smooth distance to the points: here every pair costs more than at the anchor (checked below)."""
    P = [[0.02, 0.0, 0.01], [-0.03, 0.04, 0.0], [0.0, -0.05, 0.03]]
    body = [[0.0, 0.0, 0.0], [0.0, 0.03, -0.02], [0.02, -0.03, 0.04]]
    anchor = [0.12, 0.05, 0.08]
    rad, m, soft = 0.01, 0.2, 0.02
    term = RepelPoints(torch.tensor(P, dtype=D64), radius=rad, margin=m, softness=soft, body=body,
                       anchor=torch.tensor(anchor, dtype=D64))

    def hinge(q):
        d = [_norm([q[j] - p[j] for j in range(3)]) - rad for p in P]
        s_ = -soft * sp.log(sum(sp.exp(-dk / soft) for dk in d))
        return (m - s_) ** 2 / m**2

    free = [float(hinge([anchor[j] + b[j] for j in range(3)])) for b in body]

    def expr(X):
        pairs = list(zip(body, free, strict=True))
        return sum(hinge([X[i, j] + b[j] for j in range(3)]) - f for i in range(X.rows) for b, f in pairs)

    x = _traj(B=1, H=4, seed=4, scale=0.02)
    plain = RepelPoints(torch.tensor(P, dtype=D64), radius=rad, margin=m, softness=soft, body=body)
    per_pair = plain._hinge(plain._body_sdf(x, plain.body, plain.obstacle_points, None))
    assert (per_pair > torch.tensor(free, dtype=D64)).all()  # no pair clipped by the relu
    _sympy_check(term, expr, x)


def test_body_points_are_the_sum_of_offset_terms_and_a_nan_anchor_is_none():
    from radp_bench.guides import Offset

    term = _terms()["points_body"]
    x = _traj()
    body = term.body.tolist()
    pts, valid, vel = term.obstacle_points, term.obstacle_valid, term.obstacle_velocities
    parts = [RepelPoints(pts, valid, radius=0.01, margin=0.1, softness=0.01, velocities=vel, dt=0.05)
             .through(Offset(o)) for o in body]
    summed = sum(parts[1:], parts[0])(x)
    cost = term(x)
    torch.testing.assert_close(cost[1], summed[1], rtol=1e-6, atol=1e-9)  # environment 1: NaN anchor = none
    assert cost[0] < summed[0]  # environment 0: what the anchor itself costs is free
    term.update(obstacle_anchor=None)
    torch.testing.assert_close(term(x), summed, rtol=1e-6, atol=1e-9)
    with pytest.raises(ValueError, match=r"obstacle_anchor must be a \(3,\) or \(B, 3\) point"):
        term.update(obstacle_anchor=torch.zeros(2, 2))
    with pytest.raises(ValueError, match="body must be finite"):
        RepelPoints(pts, body=[[0.0, 0.0, 5.0]])


def test_slots_carry_their_terms_prefix():
    sph = Repel(Spheres(torch.zeros(1, 3), torch.tensor([0.05])))
    pts = RepelPoints(torch.zeros(3, 3))
    guide = sph + pts + Waypoint(torch.zeros(1, 3)) + RepelBoxes([[0, 0, 0]], [[0.1, 0.1, 0.1]])
    guide.update(obstacle_points=torch.ones(5, 3))  # changes P; the waypoint's points are untouched
    assert pts.obstacle_points.shape == (1, 5, 3) and sph.spheres.centers.shape[-2] == 1
    guide.update(box_centers=[[0.2, 0.0, 0.0]])
    with pytest.raises(ValueError, match="obstacle_valid must be"):
        guide.update(obstacle_valid=torch.ones(4, dtype=torch.bool))
    assert pts.obstacle_valid is None  # all or nothing


@pytest.mark.parametrize("make,match", [
    (lambda: RepelPoints(torch.zeros(4)), r"obstacle_points must have shape \(N, 3\)"),
    (lambda: RepelPoints(torch.zeros(2, 3), radius=3.0), "radii are in metres"),
    (lambda: RepelBoxes([[0, 0, 0]], [[0.1, -0.1, 0.1]]), "box_half_extents must be > 0"),
    (lambda: RepelBoxes([[0, 0, 0]], [[0.1, 0.1, 0.1]], rotations=[[[2.0, 0, 0], [0, 1, 0], [0, 0, 1]]]),
     "rotation matrices"),
    (lambda: RepelCapsules([[0, 0, 0]], [[0, 0, 1]], [0.0]), "capsule_radii must be in"),
    (lambda: RepelCapsules([[0, 0, 0]], [[0, 0, 1], [0, 1, 0]], [0.1]), "same N capsules"),
    (lambda: RepelPoints(torch.tensor([[0.0, float("nan"), 0.0]])), "NaN"),
])
def test_bad_data_names_the_slot_shape_and_units(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_data_for_another_batch_is_refused():
    term = RepelPoints(torch.zeros(3, 4, 3))
    with pytest.raises(ValueError, match="given for 3 environments, traj for 2"):
        term(torch.zeros(2, 5, 3))


def test_integrate_deltas_charges_the_positions_metaworld_actions_reach():
    from radp_guide import IntegrateDeltas

    f = IntegrateDeltas(0.01, current=torch.tensor([0.0, 0.6, 0.2], dtype=D64))
    a = torch.tensor([[[1.0, 0.0, 0.0, 0.3], [1.0, 2.0, 0.0, -1.0], [0.0, -0.5, 0.0, 0.0]]], dtype=D64)
    pos = f(a)
    np.testing.assert_allclose(pos[0].numpy(), [[0.01, 0.6, 0.2], [0.02, 0.61, 0.2], [0.02, 0.605, 0.2]])
    # a wall term through the map: gradcheck on the actions (away from the clamp's kink)
    wall = RepelBoxes(torch.tensor([[0.03, 0.6, 0.2]], dtype=D64), torch.tensor([[0.01, 0.2, 0.2]], dtype=D64),
                      margin=0.05).through(f)
    x = (torch.rand(2, 5, 4, dtype=D64) * 1.6 - 0.8).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: wall.per_step(t), (x,), eps=1e-6, atol=1e-5)
    with pytest.raises(ValueError, match="call set_state"):
        IntegrateDeltas(0.01)(x)
