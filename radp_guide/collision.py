"""Exact distance checks with python-fcl, for evaluation and optional safety checks (never for gradients).

fcl gives unsigned distances between convex shapes (0 with ``collision=True`` when they overlap) and has
known crashes in some queries upstream, so every public function here catches fcl errors and reports them
in the result instead of raising: a check may fail, the control loop must not.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Clearance", "sphere_sphere", "capsule_sphere", "arm_clearance", "point_clearance"]


@dataclass
class Clearance:
    """distance: metres between the closest pair (0 when in collision, nan when the check failed);
    collision: any overlap; pair: (index into the first set, index into obstacles) of the closest pair;
    error: fcl's error message when the check failed, else ''."""

    distance: float
    collision: bool
    pair: tuple[int, int] = (-1, -1)
    error: str = ""


def _fcl():
    import fcl

    return fcl


def _sphere(center, radius):
    fcl = _fcl()
    return fcl.CollisionObject(fcl.Sphere(float(radius)), fcl.Transform(np.asarray(center, dtype=np.float64)))


def _capsule(p0, p1, radius):
    """fcl capsules lie along their local z axis, centred at the origin."""
    fcl = _fcl()
    p0, p1 = np.asarray(p0, np.float64), np.asarray(p1, np.float64)
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    z = axis / length if length > 1e-12 else np.array([0.0, 0.0, 1.0])
    # rotation taking e_z to z (Rodrigues; the antiparallel case is a half turn about x)
    v, c = np.cross([0.0, 0.0, 1.0], z), float(z[2])
    if c < -1 + 1e-12:
        R = np.diag([1.0, -1.0, -1.0])
    else:
        vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
        R = np.eye(3) + vx + vx @ vx / (1 + c)
    return fcl.CollisionObject(fcl.Capsule(float(radius), length), fcl.Transform(R, (p0 + p1) / 2))


def _pair(o1, o2) -> tuple[float, bool]:
    fcl = _fcl()
    if fcl.collide(o1, o2, fcl.CollisionRequest(), fcl.CollisionResult()):
        return 0.0, True
    return float(fcl.distance(o1, o2, fcl.DistanceRequest(), fcl.DistanceResult())), False


def _min_over(objects, centers, radii) -> Clearance:
    centers = np.asarray(centers, np.float64).reshape(-1, 3)
    radii = np.broadcast_to(np.asarray(radii, np.float64).reshape(-1), (len(centers),))
    best = Clearance(float("inf"), False)
    try:
        obstacles = [_sphere(c, r) for c, r in zip(centers, radii, strict=True)]
        for i, o in enumerate(objects):
            for j, ob in enumerate(obstacles):
                d, hit = _pair(o, ob)
                if d < best.distance or (hit and not best.collision):
                    best = Clearance(d, hit or best.collision, (i, j))
        return best
    except Exception as e:  # noqa: BLE001 - fcl failures must never reach the control loop
        return Clearance(float("nan"), False, error=f"{type(e).__name__}: {e}")


def sphere_sphere(c1, r1, c2, r2) -> Clearance:
    """Distance between two spheres (centres (3,) metres, radii metres)."""
    try:
        return _min_over([_sphere(c1, r1)], c2, r2)
    except Exception as e:  # noqa: BLE001
        return Clearance(float("nan"), False, error=f"{type(e).__name__}: {e}")


def capsule_sphere(p0, p1, radius, center, r) -> Clearance:
    """Distance between the capsule of ``radius`` around segment p0-p1 and a sphere (metres)."""
    try:
        return _min_over([_capsule(p0, p1, radius)], center, r)
    except Exception as e:  # noqa: BLE001
        return Clearance(float("nan"), False, error=f"{type(e).__name__}: {e}")


def arm_clearance(frame_points, segment_radii, centers, radii) -> Clearance:
    """Clearance between an arm made of capsules and obstacle spheres.

    Args:
        frame_points: (S+1, 3) metres, consecutive frame origins (segment i joins points i and i+1).
        segment_radii: (S,) metres. centers: (M, 3) metres; radii: (M,) metres.
    """
    try:
        pts = np.asarray(frame_points, np.float64)
        caps = [_capsule(pts[i], pts[i + 1], r) for i, r in enumerate(np.asarray(segment_radii).reshape(-1))]
        return _min_over(caps, centers, radii)
    except Exception as e:  # noqa: BLE001
        return Clearance(float("nan"), False, error=f"{type(e).__name__}: {e}")


def point_clearance(point, centers, radii, point_radius: float = 1e-4) -> Clearance:
    """Clearance of an end-effector point (a tiny sphere of ``point_radius`` m) from obstacle spheres."""
    try:
        return _min_over([_sphere(point, point_radius)], centers, radii)
    except Exception as e:  # noqa: BLE001
        return Clearance(float("nan"), False, error=f"{type(e).__name__}: {e}")
