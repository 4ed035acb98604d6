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

__all__ = ["BodyShapes"]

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


def _shape(model, g: int) -> Shape | None:
    t, size, name = int(model.geom_type[g]), model.geom_size[g].astype(np.float64), model.geom(g).name or f"geom{g}"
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


class BodyShapes:
    """The geoms of a body subtree of a MuJoCo model, for exact clearance checks.

    Args:
        model: ``mujoco.MjModel``; root: name of the subtree's root body (e.g. the Sawyer's ``"right_l0"``).

    Attributes:
        geom_ids: (G,) model geom ids; names: their names; shapes: the :class:`RigidShapes`.
    """

    def __init__(self, model, root: str):
        bodies = set(_subtree(model, model.body(root).id))
        ids, shapes = [], []
        for g in range(model.ngeom):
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
