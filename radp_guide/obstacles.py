"""Obstacle terms: repulsion of trajectory points, of swept segments and of the path from obstacle spheres.

The three terms share one :class:`SphereCost` (the cost of a point near a set of spheres, in the ``"metric"`` or
the paper's ``"sigmoid"`` form) and differ only in which point of the trajectory they charge: the planned point
itself (:class:`Repel`), the closest point of the segment from it to an anchor (:class:`RepelSwept`), or the
closest point of the path's own segments (:class:`RepelPath`). All read the obstacles from a
:class:`~radp_guide.geometry.Spheres` (slots ``centers``, ``radii``, ``velocities``).
"""

from __future__ import annotations

import torch

from radp_guide._checks import as_point, nonnegative, positive
from radp_guide.algebra import Term
from radp_guide.geometry import Spheres, closest_on_segment, dist, on_lane, squared_hinge

__all__ = ["SphereCost", "Repel", "RepelSwept", "RepelPath"]

_SPHERE_SLOTS = Spheres.SLOTS


class SphereCost:
    """Cost of points near spheres, summed over the spheres (see :class:`Repel` for the two forms).

    Args:
        form: ``"metric"`` or ``"sigmoid"``; margin: metres; omega: weight (default 1 metric, 100 sigmoid);
        lam: 1/m^2 (sigmoid only).
    """

    def __init__(self, form: str = "metric", margin: float = 0.05, omega: float | None = None, lam: float = 50.0):
        if form not in ("metric", "sigmoid"):
            raise ValueError(f"form must be 'metric' or 'sigmoid', got {form!r}")
        self.form = form
        self.margin = positive(margin, "margin", "metres")
        self.omega = positive(omega if omega is not None else (1.0 if form == "metric" else 100.0), "omega",
                              "dimensionless")
        self.lam = positive(lam, "lam", "1/m^2")

    def __call__(self, x: torch.Tensor, centers: torch.Tensor, radii: torch.Tensor) -> torch.Tensor:
        """x (..., 1, 3) against centres (..., M, 3), radii broadcastable to (..., M) -> (...) summed over M."""
        return self.omega * self.per_sphere(x, centers, radii).sum(-1)

    def per_sphere(self, x: torch.Tensor, centers: torch.Tensor, radii: torch.Tensor) -> torch.Tensor:
        """The unweighted cost of each sphere: x (..., 1 or M, 3), centres (..., M, 3) -> (..., M)."""
        if self.form == "metric":
            return squared_hinge(self.margin - (dist(x, centers) - radii), self.margin)
        d2 = (x - centers).pow(2).sum(-1)
        return torch.sigmoid(-self.lam * (d2 - radii.pow(2)))


class _SphereTerm(Term):
    """A term on a :class:`Spheres` set with a :class:`SphereCost` and optional point slots of its own."""

    dim = 3
    slots = _SPHERE_SLOTS
    _point_slots: tuple[str, ...] = ()  # (3,) or (B, 3) metres, held on the term

    def __init__(self, spheres: Spheres, form: str, margin: float, omega: float | None, lam: float,
                 name: str | None):
        super().__init__(name)
        if not isinstance(spheres, Spheres):
            raise ValueError(f"{type(self).__name__} needs a Spheres obstacle set, got {type(spheres).__name__}")
        self.spheres = spheres
        self.sphere_cost = SphereCost(form, margin, omega, lam)
        for key in self._point_slots:
            setattr(self, key, None)

    # the cost's parameters, readable as before (``Repel(...).margin``)
    form = property(lambda self: self.sphere_cost.form)
    margin = property(lambda self: self.sphere_cost.margin)
    omega = property(lambda self: self.sphere_cost.omega)
    lam = property(lambda self: self.sphere_cost.lam)

    def _set_many(self, values):
        sphere = {k: v for k, v in values.items() if k in _SPHERE_SLOTS}
        if sphere:  # validated together: the number of spheres or environments may change in one update
            self.spheres.set(**sphere)
        for k, v in values.items():
            if k not in _SPHERE_SLOTS:
                self._set(k, v)

    def _snapshot(self):
        mine, spheres = super()._snapshot(), self.spheres.snapshot()
        return lambda: (mine(), spheres())

    def _slot_values(self):
        return {**self.spheres.fields(), **{k: getattr(self, k) for k in self._point_slots}}

    def _set(self, key, value):
        if key in _SPHERE_SLOTS:
            self.spheres.set(**{key: value})
            return
        setattr(self, key, as_point(value, key))

    def _spheres(self, traj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B, H, _ = traj.shape
        centers, radii = self.spheres.predicted(H, traj)  # (b, H, M, 3), (b, 1, M)
        if centers.shape[0] not in (1, B):
            raise ValueError(f"{self.name}: obstacles are given for {centers.shape[0]} environments, traj for {B}")
        return centers, radii

    def _segment_cost(self, a: torch.Tensor, b: torch.Tensor, centers: torch.Tensor, radii: torch.Tensor):
        """Segments a (B, H, 1, 3) -> b (B, H, 1 or M, 3) against spheres -> (B, H)."""
        return self.sphere_cost(closest_on_segment(a, b, centers), centers, radii)


class Repel(_SphereTerm):
    """Repulsion of trajectory points (B, H, 3) metres from obstacle spheres.

    Forms (summed over spheres):

    - ``"metric"`` (default): on the signed distance to the sphere surface ``s = ||x - c|| - r``,
      ``omega * (relu(margin - s) / margin)^2``: exactly zero beyond ``margin`` metres from the surface
      (compact support), 1 at the surface, growing inside.
    - ``"sigmoid"`` (the paper, Sec. IV-B): ``omega * sigmoid(-lam * (||x - c||^2 - r^2))`` with the paper's
      ``lam = 50`` and ``omega = 100``. The paper writes ``- r``; we compare squared distance with ``r^2`` so
      the transition sits at the sphere surface whatever the units. Its tail never reaches zero, see
      :mod:`radp_guide.step` for what that does to the Polyak step.

    With ``lane`` (seconds, > 0) a moving sphere stands for its lane: the segment from where it is at step h to
    where it will be ``lane`` seconds later, and step h is charged by its distance to that segment. A point
    repulsion from a sphere heading at the trajectory pushes it straight ahead of the sphere, so a plan keeps
    fleeing along the sphere's motion; the lane's gradient is perpendicular to the motion and steps out of the
    way. A still sphere's lane is the sphere itself.

    Args:
        spheres: :class:`Spheres`; slots ``centers``, ``radii``, ``velocities`` update it.
        form, margin (metres), omega, lam (1/m^2); lane: seconds, 0 (default): the spheres themselves.
    """

    def __init__(self, spheres: Spheres, form: str = "metric", margin: float = 0.05, omega: float | None = None,
                 lam: float = 50.0, name: str | None = None, lane: float = 0.0):
        super().__init__(spheres, form, margin, omega, lam, name)
        self.lane = nonnegative(lane, "lane", "seconds, 0: off")

    def _cost(self, traj):
        centers, radii = self._spheres(traj)
        x = traj.unsqueeze(2)
        if self.lane > 0:
            centers = on_lane(centers, self.spheres.lane_offset(self.lane, traj), x)
        return self.sphere_cost(x, centers, radii)


class RepelSwept(_SphereTerm):
    """Repulsion of straight segments swept from the trajectory: a continuous (swept-volume) clearance cost.

    At step h the cost is :class:`Repel`'s cost at the point of a segment ``[a, x_h]`` closest to each sphere's
    centre (``t* = clip((c - a).(x_h - a) / ||x_h - a||^2, 0, 1)``), where the other end ``a`` is

    - ``anchor=None``: the first action ``x_0`` (the fan of segments from the next action to every later one);
    - ``anchor`` given ((3,) or (B, 3) metres, slot ``anchor``): that fixed point, e.g. the goal. The segment
      from a planned point to the goal is the motion a goal-reaching policy makes from there; the cost says
      "keep the line of sight to the goal clear of the obstacle". With ``anchor_speed`` (m/s) the segment is
      travelled at that speed from step h on, and a moving sphere moves on meanwhile: the clearance is the
      closest approach of the two constant-velocity motions (the segment seen from the sphere's frame). Without
      it the sphere is frozen at its step-h position, which overstates a sphere that is about to cross and
      leave the line.

      With ``beyond_anchor=True`` each sphere charges only what the segment costs beyond what the anchor itself
      costs, ``relu(cost(segment) - cost(anchor))``: a goal within ``margin`` of a sphere (a sphere next to the
      goal) otherwise gives every segment a cost that no plan can remove, and the Polyak step, which sizes the
      step as if the cost could reach zero (``eta * f / ||g||``), then pushes the plan away on every tick.

      With ``reach`` (metres) the segment stops ``reach`` metres from x_h towards the anchor (where the anchor is
      nearer, at the anchor): "keep the next ``reach`` metres of the way to the goal clear". The whole line
      charges a sphere next to a distant goal from anywhere on the approach side, and with ``anchor_speed`` a
      longer way means a later arrival, so moving back from the goal lowers the cost of a sphere that is about
      to cross; a bounded segment has neither pull.

    A point-wise repulsion pushes each action radially away from the sphere, which for a path heading straight
    at an obstacle is straight back: the classic potential-field deadlock. The gradient of a segment's clearance
    is perpendicular to the segment wherever its closest point is interior, so it steers sideways, around the
    obstacle. Same forms and arguments as :class:`Repel`; slots ``centers``, ``radii``, ``velocities``,
    ``anchor``.
    """

    slots = (*_SPHERE_SLOTS, "anchor")
    _point_slots = ("anchor",)

    def __init__(self, spheres: Spheres, form: str = "metric", margin: float = 0.05, omega: float | None = None,
                 lam: float = 50.0, anchor=None, anchor_speed: float | None = None, name: str | None = None,
                 beyond_anchor: bool = False, reach: float | None = None):
        super().__init__(spheres, form, margin, omega, lam, name)
        self.anchor_speed = None if anchor_speed is None else positive(anchor_speed, "anchor_speed", "m/s")
        if not isinstance(beyond_anchor, bool):
            raise ValueError(f"beyond_anchor must be a bool, got {beyond_anchor!r}")
        if beyond_anchor and anchor is None:
            raise ValueError("beyond_anchor=True needs an anchor ((3,) or (B, 3) metres)")
        self.beyond_anchor = beyond_anchor
        self.reach = None if reach is None else positive(reach, "reach", "metres")
        if self.reach is not None and (anchor is None or beyond_anchor):
            raise ValueError("reach needs an anchor and cannot be combined with beyond_anchor (the cut segment does "
                             "not end at the anchor)")
        if anchor is not None:
            self._set("anchor", anchor)

    def _cost(self, traj):
        B, H, _ = traj.shape
        centers, radii = self._spheres(traj)
        if self.anchor is None:
            a = traj[:, :1].unsqueeze(2)  # (B, 1, 1, 3)
            return self._segment_cost(a.expand(B, H, 1, 3), traj.unsqueeze(2), centers, radii)
        x = traj.unsqueeze(2)  # (B, H, 1, 3)
        end = self.anchor.to(traj).expand(B, 3).view(B, 1, 1, 3)
        if self.reach is not None:  # the first `reach` metres of the way from x_h to the anchor
            way = end - x
            end = x + way * (self.reach / dist(end, x).clamp_min(self.reach)).unsqueeze(-1)  # (B, H, 1, 3)
        if self.anchor_speed is not None:
            # in the frame of each sphere: the sphere has moved by v * (travel time) when the anchor is reached
            v = self.spheres.velocities.to(traj)
            v = (v.unsqueeze(0) if v.ndim == 2 else v).unsqueeze(1)  # (b, 1, M, 3)
            travel = dist(end, x).unsqueeze(-1) / self.anchor_speed  # (B, H, 1, 1) seconds
            end = end - v * travel  # (B, H, M, 3)
        if not self.beyond_anchor:
            return self._segment_cost(x, end, centers, radii)
        cost = self.sphere_cost.per_sphere
        seg = cost(closest_on_segment(x, end, centers), centers, radii)  # (B, H, M)
        return self.sphere_cost.omega * (seg - cost(end, centers, radii)).clamp_min(0).sum(-1)


class RepelPath(_SphereTerm):
    """Repulsion of the path itself: the polyline ``current -> x_0 -> x_1 -> ... -> x_{H-1}``.

    At step h the cost is :class:`Repel`'s cost at the point of the segment ``[x_{h-1}, x_h]`` closest to each
    sphere's centre, with ``x_{-1}`` the slot ``current`` ((3,) or (B, 3) metres, the position now; if unset
    the first segment is the point ``x_0``). Point-wise repulsion only sees the waypoints: when consecutive
    targets are centimetres apart the straight motion between them can cut through a sphere that no waypoint
    touches. Same forms and arguments as :class:`Repel`; slots ``centers``, ``radii``, ``velocities``,
    ``current``.
    """

    slots = (*_SPHERE_SLOTS, "current")
    _point_slots = ("current",)

    def __init__(self, spheres: Spheres, form: str = "metric", margin: float = 0.05, omega: float | None = None,
                 lam: float = 50.0, current=None, name: str | None = None):
        super().__init__(spheres, form, margin, omega, lam, name)
        if current is not None:
            self._set("current", current)

    def _cost(self, traj):
        B, H, _ = traj.shape
        centers, radii = self._spheres(traj)
        start = traj[:, :1] if self.current is None else self.current.to(traj).expand(B, 3).unsqueeze(1)
        a = torch.cat([start, traj[:, :-1]], dim=1).unsqueeze(2)  # (B, H, 1, 3) segment starts
        return self._segment_cost(a, traj.unsqueeze(2), centers, radii)
