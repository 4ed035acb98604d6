import numpy as np
import pytest

from radp_guide.collision import arm_clearance, capsule_sphere, point_clearance, sphere_sphere


def _seg_dist(p0, p1, c):
    d = p1 - p0
    t = np.clip(np.dot(c - p0, d) / np.dot(d, d), 0, 1)
    return np.linalg.norm(p0 + t * d - c)


@pytest.mark.parametrize("seed", range(5))
def test_fcl_matches_analytic_sphere_and_capsule_distances(seed):
    rng = np.random.default_rng(seed)
    c1, c2 = rng.normal(size=3), rng.normal(size=3) + 2
    r1, r2 = 0.1, 0.2
    res = sphere_sphere(c1, r1, c2, r2)
    assert not res.collision and res.error == ""
    assert res.distance == pytest.approx(np.linalg.norm(c1 - c2) - r1 - r2, abs=1e-6)
    p0, p1 = rng.normal(size=3), rng.normal(size=3)
    c = rng.normal(size=3) * 3 + 3
    res = capsule_sphere(p0, p1, 0.05, c, 0.1)
    assert res.distance == pytest.approx(_seg_dist(p0, p1, c) - 0.15, abs=1e-6)


def test_collisions_and_arm_clearance():
    assert sphere_sphere([0, 0, 0], 0.1, [0.15, 0, 0], 0.1).collision
    pts = np.array([[0, 0, 0], [0, 0, 1.0], [1.0, 0, 1.0]])
    res = arm_clearance(pts, [0.05, 0.05], np.array([[0.5, 0, 1.3], [3, 3, 3]]), [0.1, 0.1])
    assert res.pair == (1, 0) and res.distance == pytest.approx(0.3 - 0.15, abs=1e-6)
    assert point_clearance([0, 0, 0], [[0, 0, 0.04]], [0.05]).collision


def test_failures_are_reported_not_raised():
    # one frame point but one capsule radius: the capsule's second end is missing -> reported, not raised
    res = arm_clearance(np.zeros((1, 3)), [0.1], [[0, 0, 0]], [0.05])
    assert "IndexError" in res.error and np.isnan(res.distance) and not res.collision
    res = arm_clearance(np.zeros((2, 3)), [0.1], [[0, 0, 0]], [0.05])  # the same query, well formed
    assert res.error == "" and res.collision


def test_rigid_shapes_clearance_to_posed_boxes_matches_the_analytic_distance():
    from radp_guide.collision import RigidShapes, Shape

    rng = np.random.default_rng(0)
    ball = RigidShapes([Shape("sphere", (0.05,), 0.05, "ball")])
    half = np.array([0.12, 0.01, 0.06])
    wall = [Shape("box", (half,), float(np.linalg.norm(half)), "wall")]
    angle = 0.4
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1.0]])
    centre = np.array([0.1, 0.75, 0.06])
    for _ in range(20):
        p = centre + rng.uniform(-0.3, 0.3, 3)
        q = np.abs(rot.T @ (p - centre)) - half
        exact = np.linalg.norm(np.maximum(q, 0)) + min(q.max(), 0) - 0.05  # the ball's surface to the box
        res = ball.clearance_to(p[None], np.eye(3)[None], wall, centre[None], rot[None], cutoff=1.0)
        assert res.error == ""
        if exact < 0:
            assert res.collision and res.distance == 0.0
        else:
            assert not res.collision and res.distance == pytest.approx(exact, abs=1e-6) and res.pair == (0, 0)
    far = ball.clearance_to([[5.0, 5, 5]], np.eye(3)[None], wall, centre[None], rot[None], cutoff=0.1)
    assert not far.collision and far.distance >= 0.1  # screened out: a lower bound of at least the cutoff
    bad = ball.clearance_to(np.zeros((1, 3)), np.eye(3)[None], wall, np.zeros((2, 3)), rot[None])
    assert "ValueError" in bad.error and np.isnan(bad.distance)  # reported, not raised
