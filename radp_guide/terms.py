"""Composable differentiable guidance costs.

A :class:`Term` maps a trajectory ``traj`` (B, H, D) in environment units (metres, seconds, radians) to
per-step costs (B, H), dimensionless and >= 0. A term is a cost to *minimise*; the only place where a cost
becomes a correction is :func:`radp_guide.step.guidance_step`.

COMBINING::

    guide = Repel(Spheres(c, r)) + Waypoint(p) + 0.5 * SpeedLimit(v_max=0.5, dt=0.0125)
    guide(traj)            # (B,) total cost
    guide.per_step(traj)   # (B, H)
    guide.breakdown(traj)  # {"repel": (B,), "waypoint": (B,), "speed_limit": (B,)}, weighted, sums to total

``a + b`` and ``sum([a, b, c])`` build a flat :class:`Sum`; ``w * a`` / ``a * w`` build :class:`Scaled`. A
weight is a float, a tensor broadcastable to (B, H), or a callable ``w(levels) -> (B, H)`` of the per-action
noise levels (the samplers pass ``levels``), so guidance can be annealed along the queue.

DATA: time-varying inputs live in named slots and are replaced in place between ticks without rebuilding
the expression: ``guide.update(centers=new_centers)`` sets the slot on every term that has it (and raises if
none has), checking shapes. A :class:`Spheres` obstacle set may carry velocities; costs then use the
constant-velocity prediction ``c + v * dt * (h + 1)`` at horizon step h.

BACKPROP: every cost is smooth where it is non-zero (squared hinges, ``sqrt(d^2 + eps^2)`` distances), so
``torch.autograd.gradcheck`` holds away from hinge kinks; all work is batched, no Python loop over B or H.
"""

from __future__ import annotations

import copy
import math
import re
from collections.abc import Callable, Iterable

import torch

__all__ = [
    "Term", "Sum", "Scaled", "Spheres", "Repel", "RepelPath", "RepelSwept", "Waypoint", "SpeedLimit", "AccelLimit",
    "WorkspaceBox", "Through", "Weight",
]

Weight = float | torch.Tensor | Callable[[torch.Tensor], torch.Tensor]

_EPS = 1e-6  # metres: distances are sqrt(d^2 + eps^2), smooth at coincidence
_MAX_RADIUS = 2.0  # metres: larger than any arm workspace; bigger radii are almost surely millimetres


def _snake(name: str) -> str:
    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower()


def _as_tensor(value, name: str, like: torch.Tensor | None = None) -> torch.Tensor:
    if like is not None:
        dtype = like.dtype
    elif torch.is_tensor(value) and value.is_floating_point():
        dtype = value.dtype  # keep float64 data in float64
    else:
        dtype = torch.get_default_dtype()
    t = torch.as_tensor(value, dtype=dtype)
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} contains NaN or inf: {t}")
    return t


def _positive(value: float, name: str, units: str) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a finite number > 0 ({units}), got {value}")
    return v


def _dist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return ((a - b).pow(2).sum(-1) + _EPS**2).sqrt()


class Term:
    """Base class: subclasses implement ``_cost(traj (B, H, D)) -> (B, H)`` and set ``dim`` and ``slots``.

    Attributes:
        name: key in :meth:`breakdown` (default: the class name in snake_case).
        dim: expected last dimension D of ``traj`` (None = any).
        slots: names of data fields :meth:`update` may replace.
    """

    dim: int | None = None
    slots: tuple[str, ...] = ()

    def __init__(self, name: str | None = None):
        self.name = name or _snake(type(self).__name__)

    # ------------------------------------------------------------------ evaluation
    def _check(self, traj: torch.Tensor) -> None:
        if traj.ndim != 3:
            raise ValueError(f"{self.name}: traj must have shape (B, H, D), got {tuple(traj.shape)}")
        if self.dim is not None and traj.shape[-1] != self.dim:
            raise ValueError(
                f"{self.name}: traj last dimension must be D={self.dim} (this term's units and axes), "
                f"got traj of shape {tuple(traj.shape)}"
            )

    def _cost(self, traj: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def per_step(self, traj: torch.Tensor, levels: torch.Tensor | None = None) -> torch.Tensor:
        """traj (B, H, D) environment units -> (B, H) costs; ``levels`` (B, H) feeds callable weights."""
        self._check(traj)
        return self._cost(traj)

    def __call__(self, traj: torch.Tensor, levels: torch.Tensor | None = None) -> torch.Tensor:
        """traj (B, H, D) -> (B,) total cost."""
        return self.per_step(traj, levels).sum(-1)

    def breakdown(self, traj: torch.Tensor, levels: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """{name: (B,) weighted cost} for every leaf term; the values sum to ``self(traj)``."""
        return {self.name: self(traj, levels)}

    # ------------------------------------------------------------------ algebra
    def __add__(self, other: Term) -> Sum:
        if not isinstance(other, Term):
            return NotImplemented
        return Sum([self, other])

    def __radd__(self, other) -> Term:
        if isinstance(other, (int, float)) and other == 0:  # sum([...]) starts from 0
            return self
        return NotImplemented

    def __mul__(self, weight: Weight) -> Scaled:
        if isinstance(weight, Term):
            return NotImplemented
        return Scaled(self, weight)

    __rmul__ = __mul__

    def __truediv__(self, value: float) -> Scaled:
        return Scaled(self, 1.0 / float(value))

    def named(self, name: str) -> Term:
        """Return a shallow copy with another :attr:`name` (data slots stay shared)."""
        t = copy.copy(self)
        t.name = name
        return t

    def through(self, mapping: Callable[[torch.Tensor], torch.Tensor], in_dim: int | None = None) -> Through:
        """Apply this term to ``mapping(traj)``, e.g. a Cartesian cost on joint trajectories via FK."""
        return Through(self, mapping, in_dim=in_dim)

    # ------------------------------------------------------------------ data
    def leaves(self) -> list[Term]:
        return [self]

    def update(self, **data) -> Term:
        """Replace slot values in place on every term that has the slot; returns self.

        Raises ``ValueError`` for a slot no term has, or data whose shape does not fit (printing the shapes).
        """
        found = set()
        for leaf in self.leaves():
            for k, v in data.items():
                if k in leaf.slots:
                    leaf._set(k, v)
                    found.add(k)
        missing = set(data) - found
        if missing:
            have = sorted({s for leaf in self.leaves() for s in leaf.slots})
            raise ValueError(f"no term has slot(s) {sorted(missing)}; available slots: {have}")
        return self

    def _set(self, key: str, value) -> None:  # pragma: no cover - overridden where slots exist
        raise ValueError(f"{self.name} has no slot {key!r}")

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r})"


class Sum(Term):
    """Sum of terms (nested sums are flattened). Per-step costs add up."""

    def __init__(self, terms: Iterable[Term], name: str | None = None):
        super().__init__(name or "sum")
        flat: list[Term] = []
        for t in terms:
            if not isinstance(t, Term):
                raise ValueError(f"Sum takes Terms, got {type(t).__name__}")
            flat.extend(t.terms if isinstance(t, Sum) else [t])
        self.terms = flat
        dims = {t.dim for t in flat if t.dim is not None}
        if len(dims) > 1:
            raise ValueError(f"cannot add terms that expect different trajectory dimensions D: {sorted(dims)}")
        self.dim = dims.pop() if dims else None

    def __add__(self, other: Term) -> Sum:
        if not isinstance(other, Term):
            return NotImplemented
        return Sum([*self.terms, other])

    def per_step(self, traj, levels=None):
        self._check(traj)
        return torch.stack([t.per_step(traj, levels) for t in self.terms]).sum(0)

    def breakdown(self, traj, levels=None):
        self._check(traj)
        return {k: v.sum(-1) for k, v in _per_step_breakdown(self, traj, levels).items()}

    def leaves(self):
        return [leaf for t in self.terms for leaf in t.leaves()]

    def __repr__(self) -> str:
        return " + ".join(repr(t) for t in self.terms)


class Scaled(Term):
    """``weight * term``; weight: float, tensor broadcastable to (B, H), or callable ``levels -> (B, H)``."""

    def __init__(self, term: Term, weight: Weight, name: str | None = None):
        if not isinstance(term, Term):
            raise ValueError(f"Scaled needs a Term, got {type(term).__name__}")
        super().__init__(name or term.name)
        if isinstance(term, Scaled) and not callable(term.weight) and not callable(weight):
            weight, term = _mul_weights(weight, term.weight), term.term
        if not callable(weight):  # python numbers are kept in float64 and cast to the costs' dtype on use
            weight = _as_tensor(weight if torch.is_tensor(weight) else torch.tensor(weight, dtype=torch.float64),
                                "weight")
        self.term, self.weight, self.dim = term, weight, term.dim

    def _w(self, like: torch.Tensor, levels: torch.Tensor | None) -> torch.Tensor:
        if callable(self.weight):
            if levels is None:
                raise ValueError(f"{self.name}: this weight is a function of the noise levels; pass levels (B, H)")
            w = torch.as_tensor(self.weight(levels), dtype=like.dtype)
        else:
            w = self.weight.to(like)
        try:
            return torch.broadcast_to(w, like.shape)
        except RuntimeError:
            raise ValueError(
                f"{self.name}: weight of shape {tuple(w.shape)} does not broadcast to costs {tuple(like.shape)}"
            ) from None

    def per_step(self, traj, levels=None):
        c = self.term.per_step(traj, levels)
        return self._w(c, levels) * c

    def breakdown(self, traj, levels=None):
        return {k: v.sum(-1) for k, v in _per_step_breakdown(self, traj, levels).items()}

    def leaves(self):
        return self.term.leaves()

    def __repr__(self) -> str:
        w = "fn" if callable(self.weight) else (f"{float(self.weight):g}" if self.weight.numel() == 1 else "tensor")
        return f"{w} * {self.term!r}"


def _mul_weights(a, b):
    def t(w):
        return w if torch.is_tensor(w) else torch.tensor(w, dtype=torch.float64)

    return _as_tensor(t(a), "weight") * _as_tensor(t(b), "weight")


def _per_step_breakdown(term: Term, traj, levels) -> dict[str, torch.Tensor]:
    """{leaf name: (B, H) weighted per-step cost} (helper of Scaled.breakdown)."""
    if isinstance(term, Sum):
        out = {}
        for t in term.terms:
            for k, v in _per_step_breakdown(t, traj, levels).items():
                key, i = k, 1
                while key in out:
                    key, i = f"{k}_{i}", i + 1
                out[key] = v
        return out
    if isinstance(term, Scaled):
        return {k: term._w(v, levels) * v for k, v in _per_step_breakdown(term.term, traj, levels).items()}
    return {term.name: term.per_step(traj, levels)}


# ---------------------------------------------------------------------- obstacles
class Spheres:
    """A set of M spheres, optionally moving at constant velocity, optionally per environment.

    Args:
        centers: (M, 3) or (B, M, 3) metres.
        radii: (M,) or (B, M) metres, each in (0, 2].
        velocities: like ``centers``, m/s (default zero).
        dt: seconds between horizon steps, for the extrapolation ``c + v * dt * (h + 1)``.
    """

    def __init__(self, centers, radii, velocities=None, dt: float = 0.0125):
        self.dt = _positive(dt, "dt", "seconds per horizon step")
        self.centers = self.radii = self.velocities = None
        self.set(centers=centers, radii=radii, velocities=velocities)

    def set(self, centers=None, radii=None, velocities=None) -> None:
        """Replace any of the fields, validating shapes against the others."""
        c = self.centers if centers is None else _as_tensor(centers, "centers")
        if c.ndim not in (2, 3) or c.shape[-1] != 3:
            raise ValueError(f"centers must have shape (M, 3) or (B, M, 3) in metres, got {tuple(c.shape)}")
        r = self.radii if radii is None else _as_tensor(radii, "radii")
        if r.ndim == 0:
            r = r.reshape(1)
        if tuple(r.shape) != tuple(c.shape[:-1]) and tuple(r.shape) != (c.shape[-2],):
            raise ValueError(f"radii must have shape (M,) or (B, M) matching centers {tuple(c.shape)}, got "
                             f"{tuple(r.shape)}")
        if (r <= 0).any():
            raise ValueError(f"radii must be > 0 metres, got {r.tolist()}")
        if (r > _MAX_RADIUS).any():
            raise ValueError(f"radii {r.tolist()} exceed {_MAX_RADIUS} m, larger than any workspace: radii are in "
                             "metres (were millimetres passed?)")
        if velocities is not None:
            v = _as_tensor(velocities, "velocities")
        elif self.velocities is not None and self.velocities.shape == c.shape:
            v = self.velocities
        else:
            v = torch.zeros_like(c)
        if v.shape != c.shape:
            raise ValueError(f"velocities must have the shape of centers {tuple(c.shape)} (m/s), got {tuple(v.shape)}")
        self.centers, self.radii, self.velocities = c, r, v

    def predicted(self, H: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Centres (b, H, M, 3) at horizon steps 0..H-1 and radii (b, 1, M); b is 1 or B."""
        c, v = self.centers.to(like), self.velocities.to(like)
        if c.ndim == 2:
            c, v = c.unsqueeze(0), v.unsqueeze(0)
        key = (H, like.dtype, like.device)
        if getattr(self, "_t_key", None) != key:  # the horizon's time offsets, cached (hot path)
            self._t_key = key
            self._t = (self.dt * torch.arange(1, H + 1, dtype=like.dtype, device=like.device)).view(1, H, 1, 1)
        centers = c.unsqueeze(1) + v.unsqueeze(1) * self._t
        r = self.radii.to(like)
        r = r.unsqueeze(0) if r.ndim == 1 else r
        return centers, r.unsqueeze(1)


class Repel(Term):
    """Repulsion of trajectory points (B, H, 3) metres from obstacle spheres.

    Forms (summed over spheres):

    - ``"metric"`` (default): on the signed distance to the sphere surface ``s = ||x - c|| - r``,
      ``omega * (relu(margin - s) / margin)^2``: exactly zero beyond ``margin`` metres from the surface
      (compact support), 1 at the surface, growing inside.
    - ``"sigmoid"`` (the paper, Sec. IV-B): ``omega * sigmoid(-lam * (||x - c||^2 - r^2))`` with the paper's
      ``lam = 50`` and ``omega = 100``. The paper writes ``- r``; we compare squared distance with ``r^2`` so
      the transition sits at the sphere surface whatever the units. Its tail never reaches zero, see
      :mod:`radp_guide.step` for what that does to the Polyak step.

    Args:
        spheres: :class:`Spheres`; slots ``centers``, ``radii``, ``velocities`` update it.
        form, margin (metres), omega, lam (1/m^2).
    """

    dim = 3
    slots = ("centers", "radii", "velocities")

    def __init__(self, spheres: Spheres, form: str = "metric", margin: float = 0.05, omega: float | None = None,
                 lam: float = 50.0, name: str | None = None):
        super().__init__(name)
        if not isinstance(spheres, Spheres):
            raise ValueError(f"Repel needs a Spheres obstacle set, got {type(spheres).__name__}")
        if form not in ("metric", "sigmoid"):
            raise ValueError(f"form must be 'metric' or 'sigmoid', got {form!r}")
        self.spheres, self.form = spheres, form
        self.margin = _positive(margin, "margin", "metres")
        self.omega = _positive(omega if omega is not None else (1.0 if form == "metric" else 100.0), "omega",
                               "dimensionless")
        self.lam = _positive(lam, "lam", "1/m^2")

    def _set(self, key, value):
        self.spheres.set(**{key: value})

    def _cost(self, traj):
        B, H, _ = traj.shape
        centers, radii = self.spheres.predicted(H, traj)
        if centers.shape[0] not in (1, B):
            raise ValueError(f"{self.name}: obstacles are given for {centers.shape[0]} environments, traj for {B}")
        return self._sphere_cost(traj.unsqueeze(2), centers, radii)

    def _sphere_cost(self, x: torch.Tensor, centers: torch.Tensor, radii: torch.Tensor) -> torch.Tensor:
        """x (..., 1, 3) against centres (..., M, 3), radii broadcastable to (..., M) -> (...) summed over M."""
        if self.form == "metric":
            s = _dist(x, centers) - radii
            cost = (torch.relu(self.margin - s) / self.margin).pow(2)
        else:
            d2 = (x - centers).pow(2).sum(-1)
            cost = torch.sigmoid(-self.lam * (d2 - radii.pow(2)))
        return self.omega * cost.sum(-1)


class RepelSwept(Repel):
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

    A point-wise repulsion pushes each action radially away from the sphere, which for a path heading straight
    at an obstacle is straight back: the classic potential-field deadlock. The gradient of a segment's clearance
    is perpendicular to the segment wherever its closest point is interior, so it steers sideways, around the
    obstacle. Same forms and arguments as :class:`Repel`; slots ``centers``, ``radii``, ``velocities``,
    ``anchor``.
    """

    slots = ("centers", "radii", "velocities", "anchor")
    _point_slots = ("anchor",)  # (3,) or (B, 3) metres, held here (the others live on the Spheres)

    def __init__(self, spheres: Spheres, form: str = "metric", margin: float = 0.05, omega: float | None = None,
                 lam: float = 50.0, anchor=None, anchor_speed: float | None = None, name: str | None = None):
        super().__init__(spheres, form=form, margin=margin, omega=omega, lam=lam, name=name)
        self.anchor_speed = None if anchor_speed is None else _positive(anchor_speed, "anchor_speed", "m/s")
        self.anchor = None
        if anchor is not None:
            self._set("anchor", anchor)

    def _set(self, key, value):
        if key not in self._point_slots:
            return super()._set(key, value)
        v = _as_tensor(value, key)
        if v.shape[-1] != 3 or v.ndim not in (1, 2):
            raise ValueError(f"{key} must have shape (3,) or (B, 3) in metres, got {tuple(v.shape)}")
        setattr(self, key, v)

    def _segment_cost(self, a: torch.Tensor, b: torch.Tensor, centers: torch.Tensor, radii: torch.Tensor):
        """Segments a (B, H, 1, 3) -> b (B, H, 1, 3) against spheres -> (B, H)."""
        seg = b - a
        t = ((centers - a) * seg).sum(-1, keepdim=True) / (seg.pow(2).sum(-1, keepdim=True) + _EPS**2)
        return self._sphere_cost(a + t.clamp(0.0, 1.0) * seg, centers, radii)

    def _cost(self, traj):
        B, H, _ = traj.shape
        centers, radii = self.spheres.predicted(H, traj)  # (b, H, M, 3), (b, 1, M)
        if self.anchor is None:
            a = traj[:, :1].unsqueeze(2)  # (B, 1, 1, 3)
            return self._segment_cost(a.expand(B, H, 1, 3), traj.unsqueeze(2), centers, radii)
        x = traj.unsqueeze(2)  # (B, H, 1, 3)
        end = self.anchor.to(traj).expand(B, 3).view(B, 1, 1, 3)
        if self.anchor_speed is not None:
            # in the frame of each sphere: the sphere has moved by v * (travel time) when the anchor is reached
            v = self.spheres.velocities.to(traj)
            v = (v.unsqueeze(0) if v.ndim == 2 else v).unsqueeze(1)  # (b, 1, M, 3)
            travel = _dist(end, x).unsqueeze(-1) / self.anchor_speed  # (B, H, 1, 1) seconds
            end = end - v * travel  # (B, H, M, 3)
        return self._segment_cost(x, end, centers, radii)


class RepelPath(RepelSwept):
    """Repulsion of the path itself: the polyline ``current -> x_0 -> x_1 -> ... -> x_{H-1}``.

    At step h the cost is :class:`Repel`'s cost at the point of the segment ``[x_{h-1}, x_h]`` closest to each
    sphere's centre, with ``x_{-1}`` the slot ``current`` ((3,) or (B, 3) metres, the position now; if unset
    the first segment is the point ``x_0``). Point-wise repulsion only sees the waypoints: when consecutive
    targets are centimetres apart the straight motion between them can cut through a sphere that no waypoint
    touches. Same forms and arguments as :class:`Repel`; slots ``centers``, ``radii``, ``velocities``,
    ``current``.
    """

    slots = ("centers", "radii", "velocities", "current")
    _point_slots = ("current",)

    def __init__(self, spheres: Spheres, form: str = "metric", margin: float = 0.05, omega: float | None = None,
                 lam: float = 50.0, current=None, name: str | None = None):
        super().__init__(spheres, form=form, margin=margin, omega=omega, lam=lam, name=name)
        self.current = None
        if current is not None:
            self._set("current", current)

    def _cost(self, traj):
        B, H, _ = traj.shape
        centers, radii = self.spheres.predicted(H, traj)
        start = traj[:, :1] if self.current is None else self.current.to(traj).expand(B, 3).unsqueeze(1)
        a = torch.cat([start, traj[:, :-1]], dim=1).unsqueeze(2)  # (B, H, 1, 3) segment starts
        return self._segment_cost(a, traj.unsqueeze(2), centers, radii)


class Waypoint(Term):
    """Pass within ``tol`` metres of each of P points.

    Per point p the miss cost at step h is ``c_ph = (relu(||x_h - p|| - tol) / scale)^2`` (scale 1 cm).

    - ``steps`` given ((P,) ints in [0, H)): point p is charged ``c_p,steps[p]`` at that step.
    - ``steps=None``: anywhere along the horizon: a soft minimum over steps, ``sum_h softmax(-c_p/T)_h c_ph``
      with temperature ``T``, charged at the steps it weights.

    Args:
        points: (P, D) or (B, P, D) in the trajectory's units (slot ``points``).
        steps: optional (P,) horizon indices; tol: metres; temperature: dimensionless; scale: metres.

    Slot ``active``: (P,) or (B, P) bool mask; an inactive point (e.g. one already passed) costs nothing.
    """

    slots = ("points", "active")

    def __init__(self, points, steps=None, tol: float = 0.01, temperature: float = 1.0, scale: float = 0.01,
                 dim: int = 3, name: str | None = None):
        super().__init__(name)
        self.dim = int(dim)
        self.tol = float(tol)
        if not (math.isfinite(self.tol) and self.tol >= 0):
            raise ValueError(f"tol must be >= 0 metres, got {tol}")
        self.temperature = _positive(temperature, "temperature", "dimensionless")
        self.scale = _positive(scale, "scale", "metres")
        self.points = None
        self.active = None
        self._set("points", points)
        if steps is not None:
            s = torch.as_tensor(steps, dtype=torch.long).reshape(-1)
            if s.numel() != self.points.shape[-2] or (s < 0).any():
                raise ValueError(f"steps must be (P,)={self.points.shape[-2]} non-negative horizon indices, got {s}")
            steps = s
        self.steps = steps

    def _set(self, key, value):
        if key == "active":
            a = torch.as_tensor(value, dtype=torch.bool)
            if a.shape[-1] != self.points.shape[-2] or a.ndim not in (1, 2):
                raise ValueError(f"active must be a (P,) or (B, P) mask with P={self.points.shape[-2]}, "
                                 f"got {tuple(a.shape)}")
            self.active = a
            return
        p = _as_tensor(value, "points")
        if p.ndim == 1:
            p = p.unsqueeze(0)
        if p.ndim not in (2, 3) or p.shape[-1] != self.dim:
            raise ValueError(f"points must have shape (P, {self.dim}) or (B, P, {self.dim}), got {tuple(p.shape)}")
        fixed = getattr(self, "steps", None) is not None
        if fixed and p.shape[-2] != self.points.shape[-2]:
            raise ValueError(f"points must keep P={self.points.shape[-2]} (steps are fixed), got {tuple(p.shape)}")
        self.points = p

    def _cost(self, traj):
        B, H, _ = traj.shape
        p = self.points.to(traj)
        p = p.unsqueeze(0) if p.ndim == 2 else p  # (b, P, D)
        d = _dist(traj.unsqueeze(1), p.unsqueeze(2))  # (B, P, H)
        c = (torch.relu(d - self.tol) / self.scale).pow(2)
        if self.active is not None:
            c = c * self.active.to(device=traj.device).unsqueeze(-1)
        if self.steps is not None:
            if (self.steps >= H).any():
                raise ValueError(f"{self.name}: steps {self.steps.tolist()} outside the horizon H={H}")
            mask = torch.zeros(c.shape[1], H, dtype=traj.dtype, device=traj.device)
            mask[torch.arange(c.shape[1]), self.steps] = 1.0
            return (c * mask).sum(1)
        w = torch.softmax(-c / self.temperature, dim=-1)
        return (w * c).sum(1)


class _Differences(Term):
    """Shared machinery of SpeedLimit / AccelLimit: finite differences including the current state."""

    slots = ("current",)

    def __init__(self, dim: int, name: str | None):
        super().__init__(name)
        self.dim = int(dim)
        self.current = None

    def _state(self, value, name):
        if value is None:
            return None
        v = _as_tensor(value, name)
        if v.shape[-1] != self.dim or v.ndim not in (1, 2):
            raise ValueError(f"{name} must have shape ({self.dim},) or (B, {self.dim}) in trajectory units, "
                             f"got {tuple(v.shape)}")
        return v

    def _set(self, key, value):
        setattr(self, key, self._state(value, key))

    def _prepend(self, traj, *states):
        """[states..., traj] along the horizon, (B, H + len(states), D); missing states repeat traj[:, 0]."""
        B = traj.shape[0]
        parts = []
        for s in states:
            parts.append(traj[:, :1] if s is None else s.to(traj).expand(B, self.dim).unsqueeze(1))
        return torch.cat([*parts, traj], dim=1)


class SpeedLimit(_Differences):
    """Penalise finite-difference speed above ``v_max``.

    With ``x_{-1}`` the slot ``current`` (the state now; if unset the first step is free):

    - ``per_axis=False``: the Euclidean speed ``v_h = ||x_h - x_{h-1}|| / dt``, cost ``(relu(v_h - v_max) /
      v_max)^2``.
    - ``per_axis=True``: a box limit, each coordinate separately (joint velocity limits, or an end-effector
      whose controller clips each axis): ``sum_d (relu(|x_hd - x_{h-1,d}| / dt - v_max_d) / v_max_d)^2`` with
      ``v_max`` a scalar or (D,) per-axis limits.

    Args:
        v_max: units/s (> 0), scalar or, with ``per_axis``, (D,); dt: seconds per step (> 0); dim: D;
        current: optional (D,) or (B, D); per_axis: see above.
    """

    def __init__(self, v_max, dt: float, dim: int = 3, current=None, per_axis: bool = False,
                 name: str | None = None):
        super().__init__(dim, name)
        self.per_axis = bool(per_axis)
        if self.per_axis:  # (D,) float64 limits, cast to the trajectory's dtype in use
            vm = torch.as_tensor(v_max, dtype=torch.float64).reshape(-1)
            vm = vm.expand(self.dim).clone() if vm.numel() == 1 else vm
            if vm.shape != (self.dim,) or not (torch.isfinite(vm).all() and (vm > 0).all()):
                raise ValueError(f"v_max must be > 0 trajectory units per second, a scalar or ({self.dim},) per "
                                 f"axis, got {vm.tolist()}")
            self.v_max = vm
        else:
            self.v_max = _positive(v_max, "v_max", "trajectory units per second")
        self.dt = _positive(dt, "dt", "seconds per step")
        self.current = self._state(current, "current")

    def _cost(self, traj):
        x = self._prepend(traj, self.current)
        if self.per_axis:
            vm = self.v_max.to(traj)
            v = (x[:, 1:] - x[:, :-1]).abs() / self.dt
            return (torch.relu(v - vm) / vm).pow(2).sum(-1)
        v = _dist(x[:, 1:], x[:, :-1]) / self.dt
        return (torch.relu(v - self.v_max) / self.v_max).pow(2)


class AccelLimit(_Differences):
    """Penalise finite-difference acceleration above ``a_max``.

    ``a_h = ||x_h - 2 x_{h-1} + x_{h-2}|| / dt^2`` with ``x_{-1}`` = slot ``current`` and ``x_{-2}`` = slot
    ``previous`` (the state one step ago), cost ``(relu(a_h - a_max) / a_max)^2``.
    """

    slots = ("current", "previous")

    def __init__(self, a_max: float, dt: float, dim: int = 3, current=None, previous=None, name: str | None = None):
        super().__init__(dim, name)
        self.a_max = _positive(a_max, "a_max", "trajectory units per second^2")
        self.dt = _positive(dt, "dt", "seconds per step")
        self.current = self._state(current, "current")
        self.previous = self._state(previous, "previous")

    def _cost(self, traj):
        cur = self.current
        prev = self.previous if self.previous is not None else cur
        x = self._prepend(traj, prev, cur)
        acc = x[:, 2:] - 2 * x[:, 1:-1] + x[:, :-2]
        a = (acc.pow(2).sum(-1) + _EPS**2).sqrt() / self.dt**2
        return (torch.relu(a - self.a_max) / self.a_max).pow(2)


class WorkspaceBox(Term):
    """Keep points inside the box ``[lo, hi]``: ``sum_d ((relu(lo - x) + relu(x - hi)) / scale)^2``.

    Args:
        lo, hi: (D,) in trajectory units with lo < hi (slots ``lo``, ``hi``); scale: units (1 cm default).
    """

    slots = ("lo", "hi")

    def __init__(self, lo, hi, scale: float = 0.01, name: str | None = None):
        super().__init__(name)
        lo, hi = _as_tensor(lo, "lo").reshape(-1), _as_tensor(hi, "hi").reshape(-1)
        if lo.shape != hi.shape or not (lo < hi).all():
            raise ValueError(f"lo and hi must be (D,) with lo < hi, got lo={lo.tolist()} hi={hi.tolist()}")
        self.lo, self.hi, self.dim = lo, hi, lo.numel()
        self.scale = _positive(scale, "scale", "trajectory units")

    def _set(self, key, value):
        v = _as_tensor(value, key).reshape(-1)
        if v.numel() != self.dim:
            raise ValueError(f"{key} must have shape ({self.dim},), got {tuple(v.shape)}")
        setattr(self, key, v)

    def _cost(self, traj):
        lo, hi = self.lo.to(traj), self.hi.to(traj)
        out = torch.relu(lo - traj) + torch.relu(traj - hi)
        return (out / self.scale).pow(2).sum(-1)


class Through(Term):
    """``term`` applied to ``mapping(traj)``: e.g. a Cartesian cost on a joint trajectory through FK.

    Args:
        term: the inner cost (its slots stay reachable through :meth:`update`).
        mapping: callable (B, H, J) -> (B, H, D_term), differentiable.
        in_dim: J, the expected last dimension of the outer trajectory (default: ``mapping.in_dim`` if any).
    """

    def __init__(self, term: Term, mapping: Callable[[torch.Tensor], torch.Tensor], in_dim: int | None = None,
                 name: str | None = None):
        super().__init__(name or term.name)
        self.term, self.mapping = term, mapping
        self.dim = in_dim if in_dim is not None else getattr(mapping, "in_dim", None)

    def per_step(self, traj, levels=None):
        self._check(traj)
        return self.term.per_step(self.mapping(traj), levels)

    def breakdown(self, traj, levels=None):
        self._check(traj)
        return self.term.breakdown(self.mapping(traj), levels)

    def leaves(self):
        return self.term.leaves()
