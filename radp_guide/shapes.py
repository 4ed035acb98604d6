"""Obstacles of any shape: repulsion from point sets (a depth camera's cloud), boxes and capsules.

Each term charges a trajectory point x (B, H, 3) metres by its signed distance ``s`` to the obstacle with the
metric form of :class:`~radp_guide.obstacles.Repel`: ``omega * (relu(margin - s) / margin)^2``, exactly zero beyond
``margin`` metres, 1 at the surface, growing inside.

- :class:`RepelPoints`: the obstacle is a set of P points, each a sphere of small ``radius`` (the paper's model of
  segmented depth points, Section IV-C). ``s`` is a smooth minimum over the points of ``||x - p|| - radius``,
  ``-softness * logsumexp(-d / softness)``: the nearest points decide, within ``softness * log(P)`` metres below the
  true minimum (a cloud reads slightly closer, never farther). Padded points are masked out (``obstacle_valid``),
  so every environment of a batch may hold its own number of points. Batched over (B, H, P), no Python loop.
- :class:`RepelBoxes`: N oriented boxes, the exact signed distance ``||relu(q)|| + min(max_k q_k, 0)`` with
  ``q = |R^T (x - c)| - half_extents`` (``R`` rotates box axes into the world).
- :class:`RepelCapsules`: N capsules (segment ``a``-``b`` swept by a ball of radius ``r``): ``s = ||x - closest(x,
  [a, b])|| - r``; a cylinder with round ends, what a link, a pole or a forearm is usually modelled as.

The slots carry their term's prefix (``obstacle_points``, ``box_centers``, ``capsule_a``, ...), so one
``guide.update(...)`` never sets a sphere term's ``centers`` or a waypoint's ``points`` by accident.
"""

from __future__ import annotations

import torch

from radp_guide._checks import as_data, positive
from radp_guide.algebra import Term
from radp_guide.geometry import EPS, MAX_RADIUS, closest_on_segment, dist, squared_hinge

__all__ = ["RepelPoints", "RepelBoxes", "RepelCapsules", "box_sdf", "capsule_sdf", "points_sdf"]

_FAR = 1e3  # metres: the distance given to a masked-out point (finite, so gradients stay finite)


def points_sdf(x: torch.Tensor, points: torch.Tensor, radius: float, softness: float,
               valid: torch.Tensor | None = None) -> torch.Tensor:
    """Smooth distance from x (B, H, 3) to the nearest of points (b, P, 3), or (b, H, P, 3) when they move, minus
    ``radius`` -> (B, H) metres; ``valid`` (b, P) bool masks padded points (none valid: ``_FAR``)."""
    d = dist(x.unsqueeze(2), points if points.ndim == 4 else points.unsqueeze(1)) - radius  # (B, H, P)
    if valid is not None:
        d = torch.where(valid.unsqueeze(1), d, torch.full_like(d, _FAR))
    return -softness * torch.logsumexp(-d / softness, dim=-1)


def box_sdf(x: torch.Tensor, centers: torch.Tensor, half: torch.Tensor, rot: torch.Tensor | None) -> torch.Tensor:
    """Signed distance from x (B, H, 3) to N boxes (centres (b, N, 3), half extents (b, N, 3), rotations
    (b, N, 3, 3) box -> world or None) -> (B, H, N) metres, negative inside."""
    rel = x.unsqueeze(2) - centers.unsqueeze(1)  # (B, H, N, 3)
    if rot is not None:
        rel = torch.einsum("bnji,bhnj->bhni", rot, rel)  # R^T rel: into each box's frame
    q = rel.abs() - half.unsqueeze(1)
    outside = (torch.relu(q).pow(2).sum(-1) + EPS**2).sqrt() - EPS
    inside = torch.clamp(q.max(-1).values, max=0.0)
    return outside + inside


def capsule_sdf(x: torch.Tensor, a: torch.Tensor, b: torch.Tensor, radii: torch.Tensor) -> torch.Tensor:
    """Signed distance from x (B, H, 3) to N capsules (ends a, b (b, N, 3), radii (b, N)) -> (B, H, N) metres."""
    xx = x.unsqueeze(2)
    aa, bb = a.unsqueeze(1), b.unsqueeze(1)
    return dist(xx, closest_on_segment(aa, bb, xx)) - radii.unsqueeze(1)


def _batched(v: torch.Tensor, name: str, tail: tuple[int, ...], units: str) -> torch.Tensor:
    """``v`` as (b, N, *tail): (N, *tail) gets a batch dimension of 1; other shapes raise, naming ``name``."""
    if v.ndim == 1 + len(tail) and tuple(v.shape[1:]) == tail:
        v = v.unsqueeze(0)
    if v.ndim != 2 + len(tail) or tuple(v.shape[2:]) != tail:
        want = ", ".join(str(t) for t in tail)
        raise ValueError(f"{name} must have shape (N, {want}) or (B, N, {want}) in {units}, got {tuple(v.shape)}"
                         if tail else f"{name} must have shape (N,) or (B, N) in {units}, got {tuple(v.shape)}")
    return v


class _ShapeTerm(Term):
    """Shared: the metric hinge on a signed distance, per-shape costs summed, data checked against traj."""

    dim = 3

    def __init__(self, margin: float, omega: float, name: str | None):
        super().__init__(name)
        self.margin = positive(margin, "margin", "metres")
        self.omega = positive(omega, "omega", "dimensionless")

    def _hinge(self, sdf: torch.Tensor) -> torch.Tensor:
        return self.omega * squared_hinge(self.margin - sdf, self.margin)

    def _fit(self, traj: torch.Tensor, *data: torch.Tensor) -> None:
        B = traj.shape[0]
        for v in data:
            if v is not None and v.shape[0] not in (1, B):
                raise ValueError(f"{self.name}: data is given for {v.shape[0]} environments, traj for {B}")

    def _expand(self, traj: torch.Tensor, v: torch.Tensor | None) -> torch.Tensor | None:
        if v is None:
            return None
        v = v.to(traj)
        return v.expand(traj.shape[0], *v.shape[1:]) if v.shape[0] == 1 else v


class RepelPoints(_ShapeTerm):
    """Repulsion of trajectory points (B, H, 3) metres from an obstacle point set (a segmented depth cloud).

    Args:
        points: (P, 3) or (B, P, 3) metres (slot ``obstacle_points``; an update may change P).
        valid: optional (P,) or (B, P) bool mask of real points among padded ones (slot ``obstacle_valid``; reset
            to all-valid when ``obstacle_points`` changes shape without it).
        velocities: optional, the points' velocities, same shape as ``points``, m/s (slot
            ``obstacle_velocities``, e.g. :class:`radp_bench.perception.CloudVelocity` from successive clouds):
            step h is charged against the points moved on to ``p + v dt (h + 1)``, as :class:`Spheres` extrapolate;
            dt: seconds per step (needed with velocities).
        radius: metres, each point's sphere (the paper models a point as a small sphere); margin: metres;
        omega: weight; softness: metres, the smooth minimum's temperature (smaller: closer to the true nearest).
        body: optional (K, 3) metres, points carried rigidly with each trajectory point (a gripper's fingers and
            hand around its tcp): each is charged, and the costs add up. The same as the sum over k of
            ``RepelPoints(...).through(Offset(body[k]))``, in one batched evaluation.
        anchor: optional (3,) or (B, 3) metres (slot ``obstacle_anchor``): a trajectory point whose own cost is
            free. Each body point at step h is charged only what it costs beyond its cost with the trajectory
            point at the anchor, ``relu(cost_hk(x_h) - cost_hk(anchor))``, against the same (moved-on) points. An
            anchor at the object to grasp lets the hand come as close to the obstacles as the grasp itself
            needs; at the goal, as close as the goal needs (:class:`~radp_guide.obstacles.RepelSwept`'s
            ``beyond_anchor`` for one sphere). A NaN row (an environment with no anchor now): no anchor there;
            an infinite entry is an error.
    """

    slots = ("obstacle_points", "obstacle_valid", "obstacle_velocities", "obstacle_anchor")

    def __init__(self, points, valid=None, radius: float = 0.01, margin: float = 0.05, omega: float = 1.0,
                 softness: float = 0.005, name: str | None = None, velocities=None, dt: float | None = None,
                 body=None, anchor=None):
        super().__init__(margin, omega, name)
        self.body = None
        if body is not None:
            b = torch.as_tensor(body, dtype=torch.float64).reshape(-1, 3)
            if len(b) == 0 or not torch.isfinite(b).all() or b.abs().max() > 1.0:
                raise ValueError(f"body must be finite (K, 3) offsets in metres (|offset| <= 1 m), got "
                                 f"{tuple(torch.as_tensor(body).shape)}")
            self.body = b
        self.dt = None if dt is None else positive(dt, "dt", "seconds per step")
        self.radius = positive(radius, "radius", "metres")
        if self.radius > MAX_RADIUS:
            raise ValueError(f"radius {self.radius} exceeds {MAX_RADIUS} m: radii are in metres")
        self.softness = positive(softness, "softness", "metres")
        self.obstacle_points = self.obstacle_valid = self.obstacle_velocities = self.obstacle_anchor = None
        self._set("obstacle_points", points)
        if valid is not None:
            self._set("obstacle_valid", valid)
        if velocities is not None:
            self._set("obstacle_velocities", velocities)
        if anchor is not None:
            self._set("obstacle_anchor", anchor)

    def _set_many(self, values):
        for key in self.slots:  # points first: the mask and the velocities are checked against them
            if key in values:
                self._set(key, values[key])

    def _set(self, key, value):
        if key == "obstacle_anchor":
            if value is None:
                self.obstacle_anchor = None
                return
            a = torch.as_tensor(value, dtype=torch.get_default_dtype() if not torch.is_tensor(value) else None)
            a = a.unsqueeze(0) if a.ndim == 1 else a
            if a.ndim != 2 or a.shape[1] != 3 or torch.isinf(a).any():
                raise ValueError(f"obstacle_anchor must be a (3,) or (B, 3) point in metres (NaN rows: no anchor), "
                                 f"got {tuple(torch.as_tensor(value).shape)}")
            self.obstacle_anchor = a
            return
        if key == "obstacle_velocities":
            if value is None:
                self.obstacle_velocities = None
                return
            if self.dt is None:
                raise ValueError("obstacle_velocities need dt (seconds per step) given to RepelPoints")
            v = _batched(as_data(value, "obstacle_velocities"), "obstacle_velocities", (3,), "m/s")
            if v.shape[1] != self.obstacle_points.shape[1] or v.shape[0] not in (1, self.obstacle_points.shape[0]):
                raise ValueError(f"obstacle_velocities must match obstacle_points {tuple(self.obstacle_points.shape)}"
                                 f", got {tuple(v.shape)}")
            self.obstacle_velocities = v
            return
        if key == "obstacle_valid":
            m = torch.as_tensor(value, dtype=torch.bool)
            m = m.unsqueeze(0) if m.ndim == 1 else m
            P = self.obstacle_points.shape
            if m.ndim != 2 or m.shape[1] != P[1] or not (m.shape[0] == 1 or P[0] == 1 or m.shape[0] == P[0]):
                raise ValueError(f"obstacle_valid must be a (P,) or (B, P) bool mask with P={P[1]}, got "
                                 f"{tuple(torch.as_tensor(value).shape)}")
            self.obstacle_valid = m
            return
        p = _batched(as_data(value, "obstacle_points"), "obstacle_points", (3,), "metres")
        if self.obstacle_points is None or p.shape[:2] != self.obstacle_points.shape[:2]:
            self.obstacle_valid = self.obstacle_velocities = None
        self.obstacle_points = p

    def _cost(self, traj):
        self._fit(traj, self.obstacle_points, self.obstacle_valid, self.obstacle_velocities, self.obstacle_anchor)
        if self.obstacle_points.shape[1] == 0:
            return traj.new_zeros(traj.shape[:2])
        pts = self._expand(traj, self.obstacle_points)
        if self.obstacle_velocities is not None:  # (B, H, P, 3): each step against the points moved on
            steps = torch.arange(1, traj.shape[1] + 1, dtype=traj.dtype, device=traj.device) * self.dt
            pts = pts.unsqueeze(1) + self._expand(traj, self.obstacle_velocities).unsqueeze(1) * steps[:, None, None]
        valid = None if self.obstacle_valid is None else self.obstacle_valid.to(traj.device).expand(pts.shape[0], -1)
        if self.body is None and self.obstacle_anchor is None:
            return self._hinge(points_sdf(traj, pts, self.radius, self.softness, valid))
        body = traj.new_zeros(1, 3) if self.body is None else self.body.to(traj)
        cost = self._hinge(self._body_sdf(traj, body, pts, valid))  # (B, H, K)
        if self.obstacle_anchor is not None:
            a = self._expand(traj, self.obstacle_anchor)  # (B, 3), NaN rows: no anchor
            has = torch.isfinite(a).all(-1)
            a = torch.where(has.unsqueeze(-1), a, torch.zeros_like(a))
            free = self._hinge(self._body_sdf(a.unsqueeze(1).expand_as(traj), body, pts, valid))
            cost = torch.where(has[:, None, None], torch.relu(cost - free), cost)
        return cost.sum(-1)

    def _body_sdf(self, x, body, pts, valid):
        """Smooth distance of each body point of x (B, H, 3) to the points -> (B, H, K) metres: :func:`points_sdf`
        on the (B, H K) body points, moving points repeated for each body point of their step."""
        B, H, K = x.shape[0], x.shape[1], body.shape[0]
        xb = (x.unsqueeze(2) + body).reshape(B, H * K, 3)
        p = pts if pts.ndim == 3 else pts.repeat_interleave(K, dim=1)  # (B, P, 3) or (B, H K, P, 3)
        return points_sdf(xb, p, self.radius, self.softness, valid).reshape(B, H, K)


class RepelBoxes(_ShapeTerm):
    """Repulsion of trajectory points (B, H, 3) metres from N oriented boxes (walls, tables, shelves).

    Args:
        centers: (N, 3) or (B, N, 3) metres (slot ``box_centers``); half_extents: same shape, metres, > 0
            (slot ``box_half_extents``); rotations: optional (N, 3, 3) or (B, N, 3, 3) rotation matrices, box
            axes -> world (slot ``box_rotations``; None: axis-aligned); margin: metres; omega: weight.
    """

    slots = ("box_centers", "box_half_extents", "box_rotations")

    def __init__(self, centers, half_extents, rotations=None, margin: float = 0.05, omega: float = 1.0,
                 name: str | None = None):
        super().__init__(margin, omega, name)
        self.box_centers = self.box_half_extents = self.box_rotations = None
        self._set_many({"box_centers": centers, "box_half_extents": half_extents, "box_rotations": rotations})

    def _set_many(self, values):
        new = {k: getattr(self, k) for k in self.slots} | values
        c = _batched(as_data(new["box_centers"], "box_centers"), "box_centers", (3,), "metres")
        h = _batched(as_data(new["box_half_extents"], "box_half_extents"), "box_half_extents", (3,), "metres")
        if h.shape[1] != c.shape[1] or (h <= 0).any():
            raise ValueError(f"box_half_extents must be > 0 metres, one (3,) row per box ({c.shape[1]}), got "
                             f"{tuple(h.shape)}")
        r = new["box_rotations"]
        if r is not None:
            r = _batched(as_data(r, "box_rotations"), "box_rotations", (3, 3), "a rotation matrix (box -> world)")
            if r.shape[1] != c.shape[1]:
                raise ValueError(f"box_rotations must hold one 3x3 matrix per box ({c.shape[1]}), got {tuple(r.shape)}")
            eye = torch.eye(3, dtype=r.dtype).expand_as(r)
            if not torch.allclose(r.transpose(-1, -2) @ r, eye, atol=1e-4):
                raise ValueError("box_rotations must be rotation matrices (R^T R = I)")
        self.box_centers, self.box_half_extents, self.box_rotations = c, h, r

    def _set(self, key, value):
        self._set_many({key: value})

    def _cost(self, traj):
        self._fit(traj, self.box_centers, self.box_half_extents, self.box_rotations)
        c, h = self._expand(traj, self.box_centers), self._expand(traj, self.box_half_extents)
        sdf = box_sdf(traj, c, h, self._expand(traj, self.box_rotations))
        return self._hinge(sdf).sum(-1)


class RepelCapsules(_ShapeTerm):
    """Repulsion of trajectory points (B, H, 3) metres from N capsules (segment a-b swept by a ball of radius r).

    Args:
        a, b: (N, 3) or (B, N, 3) metres, the segments' ends (slots ``capsule_a``, ``capsule_b``); radii: (N,) or
            (B, N) metres, > 0 (slot ``capsule_radii``); margin: metres; omega: weight.
    """

    slots = ("capsule_a", "capsule_b", "capsule_radii")

    def __init__(self, a, b, radii, margin: float = 0.05, omega: float = 1.0, name: str | None = None):
        super().__init__(margin, omega, name)
        self.capsule_a = self.capsule_b = self.capsule_radii = None
        self._set_many({"capsule_a": a, "capsule_b": b, "capsule_radii": radii})

    def _set_many(self, values):
        new = {k: getattr(self, k) for k in self.slots} | values
        a = _batched(as_data(new["capsule_a"], "capsule_a"), "capsule_a", (3,), "metres")
        b = _batched(as_data(new["capsule_b"], "capsule_b"), "capsule_b", (3,), "metres")
        r = _batched(as_data(new["capsule_radii"], "capsule_radii"), "capsule_radii", (), "metres")
        if b.shape != a.shape or r.shape[1] != a.shape[1]:
            raise ValueError(f"capsule_a {tuple(a.shape)}, capsule_b {tuple(b.shape)} and capsule_radii "
                             f"{tuple(r.shape)} must describe the same N capsules")
        if (r <= 0).any() or (r > MAX_RADIUS).any():
            raise ValueError(f"capsule_radii must be in (0, {MAX_RADIUS}] metres, got {r.tolist()}")
        self.capsule_a, self.capsule_b, self.capsule_radii = a, b, r

    def _set(self, key, value):
        self._set_many({key: value})

    def _cost(self, traj):
        self._fit(traj, self.capsule_a, self.capsule_b, self.capsule_radii)
        sdf = capsule_sdf(traj, self._expand(traj, self.capsule_a), self._expand(traj, self.capsule_b),
                          self._expand(traj, self.capsule_radii))
        return self._hinge(sdf).sum(-1)
