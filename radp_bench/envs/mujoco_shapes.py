"""A MuJoCo body subtree's geoms as python-fcl shapes (:class:`radp_guide.collision.RigidShapes`).

Every geom of the bodies under ``root`` (the root included) is taken with its real geometry: meshes as the convex
hull of the model's own vertices (in the geom's frame; what MuJoCo's collision detection uses for a mesh too, and
about 100x faster to query in fcl than the triangle mesh), boxes, cylinders, capsules and spheres as primitives.
Their world poses are MuJoCo's ``data.geom_xpos`` / ``data.geom_xmat`` after a step.
"""

from __future__ import annotations

import mujoco
import numpy as np
from scipy.spatial import ConvexHull

from radp_guide.collision import Clearance, RigidShapes, Shape

__all__ = ["BodyShapes", "enclosing_spheres", "fitted_spheres", "surface_points", "in_contact"]

_T = mujoco.mjtGeom


def _subtree(model, root: int) -> list[int]:
    out = [root]
    for b in range(model.nbody):
        p = b
        while p != 0 and p != root:
            p = int(model.body_parentid[p])
        if p == root and b != root:
            out.append(b)
    return out


def in_contact(data: mujoco.MjData, a: np.ndarray, b: np.ndarray) -> bool:
    """Whether MuJoCo's contact list holds a contact now between a geom of mask ``a`` and one of mask ``b`` (each
    (ngeom,) bool): the physical touch, which a colliding geom held at about zero depth shows where a distance
    may not."""
    g1, g2 = data.contact.geom1, data.contact.geom2
    return bool(np.any((a[g1] & b[g2]) | (a[g2] & b[g1])))


def _shape(model, g: int) -> Shape | None:
    t, size = int(model.geom_type[g]), model.geom_size[g].astype(np.float64)
    name = f"{model.body(int(model.geom_bodyid[g])).name}/{model.geom(g).name or g}"  # e.g. "right_l4/22"
    bound = float(model.geom_rbound[g])
    if t == _T.mjGEOM_MESH:
        mid = int(model.geom_dataid[g])
        va, vn = int(model.mesh_vertadr[mid]), int(model.mesh_vertnum[mid])
        verts = model.mesh_vert[va:va + vn].astype(np.float64)
        hull = ConvexHull(verts)
        verts = verts[hull.vertices]
        remap = np.full(vn, -1)
        remap[hull.vertices] = np.arange(len(hull.vertices))
        bound = max(bound, float(np.linalg.norm(verts, axis=1).max()))
        return Shape("convex", (verts, remap[hull.simplices]), bound, name)
    if t == _T.mjGEOM_BOX:
        return Shape("box", (size[:3].copy(),), bound, name)
    if t == _T.mjGEOM_CYLINDER:
        return Shape("cylinder", (size[0], size[1]), bound, name)
    if t == _T.mjGEOM_CAPSULE:
        return Shape("capsule", (size[0], size[1]), bound, name)
    if t == _T.mjGEOM_SPHERE:
        return Shape("sphere", (size[0],), bound, name)
    return None  # planes, height fields, ellipsoids: not part of an arm


def _extents(shape: Shape) -> tuple[np.ndarray, np.ndarray]:
    """(offset (3,), half extents (3,)) of a shape's box in its own frame."""
    p = shape.params
    if shape.kind in ("convex", "mesh"):
        v = np.asarray(p[0])
        lo, hi = v.min(0), v.max(0)
        return (lo + hi) / 2, (hi - lo) / 2
    if shape.kind == "box":
        return np.zeros(3), np.asarray(p[0], np.float64)
    if shape.kind in ("cylinder", "capsule"):
        r, h = float(p[0]), float(p[1])
        return np.zeros(3), np.array([r, r, h + (r if shape.kind == "capsule" else 0.0)])
    r = float(p[0])
    return np.zeros(3), np.array([r, r, r])


def enclosing_spheres(shape: Shape, max_per_shape: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Spheres that together enclose a shape: centres (n, 3) in its frame (m) and radii (n,) m.

    The shape's box is cut into n equal slabs along its longest axis (n ~ length / cross-section, at most
    ``max_per_shape``); each slab is enclosed by the sphere through its corners. Conservative: a point inside the
    shape is inside some sphere.
    """
    offset, half = _extents(shape)
    axis = int(np.argmax(half))
    long, cross = half[axis], float(np.linalg.norm(np.delete(half, axis)))
    n = int(np.clip(np.ceil(long / max(cross, 0.01)), 1, max_per_shape))
    s = long / n
    t = -long + s * (2 * np.arange(n) + 1)
    centres = np.tile(offset, (n, 1))
    centres[:, axis] += t
    return centres, np.full(n, float(np.hypot(cross, s)))


def surface_points(shape: Shape, per_triangle: int = 3) -> np.ndarray:
    """Points (N, 3) on a convex shape's surface in its frame: the hull's vertices, edge midpoints and
    ``per_triangle`` random barycentric points per triangle (seeded)."""
    if shape.kind not in ("convex", "mesh"):
        raise ValueError(f"surface_points needs a convex or mesh shape, got {shape.kind!r}")
    v, tri = np.asarray(shape.params[0]), np.asarray(shape.params[1])
    a, b, c = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
    w = np.random.default_rng(0).dirichlet(np.ones(3), size=(len(tri), per_triangle))  # (T, n, 3)
    inner = w[..., :1] * a[:, None] + w[..., 1:2] * b[:, None] + w[..., 2:] * c[:, None]
    return np.concatenate([v, (a + b) / 2, (b + c) / 2, (c + a) / 2, inner.reshape(-1, 3)])


def fitted_spheres(shape: Shape, n: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Spheres fitted to a convex shape: centres (n, 3) in its frame (m) and radii (n,) m.

    Tighter than :func:`enclosing_spheres` (which encloses the bounding box): ``n`` centres spread through the
    shape's volume (k-means of uniform points inside it, seeded); each surface point (:func:`surface_points`) is
    assigned to its nearest centre, and each sphere reaches its farthest assigned point. Every surface point, hence
    (the shape being convex and the spheres covering its boundary) essentially all of it, lies inside some sphere.
    A cylinder (radius r, half-length h) is cut into slabs along its axis, each enclosed by a sphere of radius
    ``hypot(r, slab half-length)`` (its bounding box's slabs would need ``hypot(sqrt(2) r, ...)``). Other shapes
    fall back to :func:`enclosing_spheres`.
    """
    from scipy.cluster.vq import kmeans2

    if shape.kind == "cylinder":
        r, h = (float(x) for x in shape.params)
        k = int(np.clip(np.ceil(h / r), 1, n))
        centres = np.zeros((k, 3))
        centres[:, 2] = -h + (h / k) * (2 * np.arange(k) + 1)
        return centres, np.full(k, float(np.hypot(r, h / k)))
    if shape.kind not in ("convex", "mesh"):
        return enclosing_spheres(shape, n)
    pts = surface_points(shape)
    v = np.asarray(shape.params[0])
    hull = ConvexHull(v)
    rng = np.random.default_rng(0)
    box = rng.uniform(v.min(0), v.max(0), size=(20000, 3))
    inside = box[(box @ hull.equations[:, :3].T + hull.equations[:, 3] <= 0).all(1)]
    centres, _ = kmeans2(inside, n, seed=0, minit="++")
    label = np.argmin(np.linalg.norm(pts[:, None] - centres[None], axis=-1), axis=1)
    keep = [k for k in range(len(centres)) if (label == k).any()]
    radii = np.array([np.linalg.norm(pts[label == k] - centres[k], axis=1).max() for k in keep])
    return centres[keep], radii


class BodyShapes:
    """The geoms of a body subtree of a MuJoCo model, for exact clearance checks.

    Args:
        model: ``mujoco.MjModel``; root: name of the subtree's root body (e.g. the Sawyer's ``"right_l0"``);
        collision_only: only geoms that take part in collisions (``contype`` or ``conaffinity`` non-zero), leaving
            out visual-only meshes (the Franka model has both); the default takes every geom.

    Attributes:
        geom_ids: (G,) model geom ids; names: their names; shapes: the :class:`RigidShapes`.
    """

    def __init__(self, model, root: str, collision_only: bool = False):
        bodies = set(_subtree(model, model.body(root).id))
        ids, shapes = [], []
        for g in range(model.ngeom):
            if collision_only and not (model.geom_contype[g] or model.geom_conaffinity[g]):
                continue
            if int(model.geom_bodyid[g]) in bodies:
                s = _shape(model, g)
                if s is not None:
                    ids.append(g)
                    shapes.append(s)
        if not ids:
            raise ValueError(f"body {root!r} and its subtree have no geoms")
        self.geom_ids = np.array(ids)
        self.names = tuple(s.name for s in shapes)
        self.bodies = tuple(sorted(model.body(b).name for b in bodies))
        self.shapes = RigidShapes(shapes)

    def clearance(self, data, centers, radii, cutoff: float = 0.1) -> Clearance:
        """Clearance between the subtree in ``data``'s current pose and spheres (centers (M, 3) m, radii (M,) m)."""
        g = self.geom_ids
        return self.shapes.clearance(data.geom_xpos[g], data.geom_xmat[g].reshape(-1, 3, 3), centers, radii, cutoff)

    def clearance_to(self, data, other: BodyShapes, cutoff: float = 0.1) -> Clearance:
        """Clearance between this subtree and ``other``'s (e.g. the arm and a wall of the model), both in ``data``'s
        current pose (python-fcl on both sets of shapes; ``pair[1]`` indexes ``other``'s geoms)."""
        g, o = self.geom_ids, other.geom_ids
        return self.shapes.clearance_to(data.geom_xpos[g], data.geom_xmat[g].reshape(-1, 3, 3), other.shapes.shapes,
                                        data.geom_xpos[o], data.geom_xmat[o].reshape(-1, 3, 3), cutoff)
