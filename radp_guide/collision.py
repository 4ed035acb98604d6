"""Exact distance checks with python-fcl, for evaluation and optional safety checks (never for gradients).

fcl gives unsigned distances between convex shapes (0 with ``collision=True`` when they overlap) and has
known crashes in some queries upstream, so every public function here catches fcl errors and reports them
in the result instead of raising: a check may fail, the control loop must not.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Clearance", "sphere_sphere", "capsule_sphere", "arm_clearance", "point_clearance", "Shape", "RigidShapes"]


@dataclass
class Clearance:
    """distance: metres between the closest pair (0 when in collision, nan when the check failed);
    collision: any overlap; pair: (index into the first set, index into obstacles) of the closest pair;
    error: fcl's error message when the check failed, else ''; part: the name of the first set's shape in
    ``pair`` where it has one (:class:`RigidShapes`)."""

    distance: float
    collision: bool
    pair: tuple[int, int] = (-1, -1)
    error: str = ""
    part: str = ""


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


@dataclass(frozen=True)
class Shape:
    """One rigid shape in its own frame (metres): ``kind`` ``"mesh"`` (params: vertices (V, 3), faces (F, 3)
    triangles), ``"convex"`` (the same, of a convex polytope: much faster),
    ``"box"`` (half sizes (3,)), ``"cylinder"`` (radius, half length, along z), ``"capsule"`` (radius, half
    length), ``"sphere"`` (radius); ``bound``: radius of a sphere about the frame's origin enclosing it."""

    kind: str
    params: tuple
    bound: float
    name: str = ""


def _fcl_geometry(shape: Shape):
    fcl = _fcl()
    p = shape.params
    if shape.kind == "mesh":
        verts, faces = np.asarray(p[0], np.float64), np.asarray(p[1], np.int32)
        m = fcl.BVHModel()
        m.beginModel(len(verts), len(faces))
        m.addSubModel(verts, faces)
        m.endModel()
        return m
    if shape.kind == "convex":
        verts, faces = np.asarray(p[0], np.float64), np.asarray(p[1], np.int64).reshape(-1, 3)
        flat = np.concatenate([np.full((len(faces), 1), 3), faces], axis=1).ravel()
        return fcl.Convex(verts, len(faces), flat)
    if shape.kind == "box":
        return fcl.Box(*(2.0 * np.asarray(p[0], np.float64)))
    if shape.kind == "cylinder":
        return fcl.Cylinder(float(p[0]), 2.0 * float(p[1]))
    if shape.kind == "capsule":
        return fcl.Capsule(float(p[0]), 2.0 * float(p[1]))
    if shape.kind == "sphere":
        return fcl.Sphere(float(p[0]))
    raise ValueError(f"shape kind must be mesh, convex, box, cylinder, capsule or sphere, got {shape.kind!r}")


class RigidShapes:
    """A fixed set of G rigid shapes whose poses change (e.g. a robot's collision geometry): exact clearance to
    obstacle spheres with python-fcl.

    Pairs are screened by the shapes' bounding spheres first: only a pair whose bounding spheres come within
    ``cutoff`` metres is measured exactly, so :attr:`Clearance.distance` is exact below ``cutoff`` and otherwise a
    lower bound that is at least ``cutoff``. ``collision`` is exact (fcl's collide on every pair whose bounding
    spheres overlap).

    Args:
        shapes: the G :class:`Shape` s, each in its own frame.
    """

    def __init__(self, shapes):
        self.shapes = tuple(shapes)
        self._objects = None
        self.bounds = np.array([s.bound for s in self.shapes], dtype=np.float64)

    def _objs(self):
        if self._objects is None:  # built on first use (a BVH of a large mesh takes milliseconds)
            fcl = _fcl()
            self._objects = [fcl.CollisionObject(_fcl_geometry(s), fcl.Transform()) for s in self.shapes]
        return self._objects

    def clearance(self, positions, rotations, centers, radii, cutoff: float = 0.1) -> Clearance:
        """positions (G, 3) m and rotations (G, 3, 3) of the shapes' frames; centers (M, 3) m, radii (M,) m."""
        try:
            fcl = _fcl()
            centers = np.asarray(centers, np.float64).reshape(-1, 3)
            radii = np.broadcast_to(np.asarray(radii, np.float64).reshape(-1), (len(centers),))
            return self._closest(positions, rotations, centers, radii,
                                 lambda j: fcl.CollisionObject(fcl.Sphere(float(radii[j])), fcl.Transform(centers[j])),
                                 cutoff)
        except Exception as e:  # noqa: BLE001 - fcl failures must never reach the control loop
            return Clearance(float("nan"), False, error=f"{type(e).__name__}: {e}")

    def clearance_to(self, positions, rotations, obstacles, obstacle_positions, obstacle_rotations,
                     cutoff: float = 0.1) -> Clearance:
        """Clearance to posed obstacle shapes of any kind (a wall's box, a shelf's mesh): ``obstacles`` a sequence
        of M :class:`Shape` s, ``obstacle_positions`` (M, 3) m and ``obstacle_rotations`` (M, 3, 3) of their
        frames; positions (G, 3) m and rotations (G, 3, 3) of this set's shapes' frames. ``pair[1]`` indexes
        ``obstacles``."""
        try:
            fcl = _fcl()
            obstacles = tuple(obstacles)
            opos = np.asarray(obstacle_positions, np.float64).reshape(-1, 3)
            orot = np.asarray(obstacle_rotations, np.float64).reshape(-1, 3, 3)
            if not len(opos) == len(orot) == len(obstacles):
                raise ValueError(f"{len(obstacles)} obstacles need as many positions (M, 3) and rotations (M, 3, 3), "
                                 f"got {len(opos)} and {len(orot)}")
            bounds = np.array([o.bound for o in obstacles], np.float64)
            return self._closest(positions, rotations, opos, bounds,
                                 lambda j: fcl.CollisionObject(_fcl_geometry(obstacles[j]),
                                                               fcl.Transform(orot[j], opos[j])), cutoff)
        except Exception as e:  # noqa: BLE001 - fcl failures must never reach the control loop
            return Clearance(float("nan"), False, error=f"{type(e).__name__}: {e}")

    def _closest(self, positions, rotations, centers, bounds, obstacle, cutoff: float) -> Clearance:
        """The closest pair between this set posed at (positions, rotations) and M obstacles whose bounding spheres
        are (centers (M, 3), bounds (M,)); ``obstacle(j)`` builds obstacle j's fcl object (only when screened in)."""
        fcl = _fcl()
        pos = np.asarray(positions, np.float64).reshape(-1, 3)
        rot = np.asarray(rotations, np.float64).reshape(-1, 3, 3)
        if not len(centers):
            return Clearance(float("inf"), False)
        lower = np.linalg.norm(pos[:, None] - centers[None], axis=-1) - self.bounds[:, None] - bounds[None]  # (G, M)
        best = Clearance(float(max(lower.min(), cutoff)), False)
        objs = self._objs()
        placed, built = set(), {}
        for g, j in zip(*np.nonzero(lower < max(cutoff, 0.0)), strict=True):
            if g not in placed:
                objs[g].setTransform(fcl.Transform(rot[g], pos[g]))
                placed.add(g)
            if j not in built:
                built[j] = obstacle(j)
            d, hit = _pair(objs[g], built[j])
            if hit and not best.collision:
                best = Clearance(0.0, True, (int(g), int(j)), part=self.shapes[g].name)
            elif not best.collision and d < best.distance:
                best = Clearance(d, False, (int(g), int(j)), part=self.shapes[g].name)
        return best
