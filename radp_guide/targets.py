"""Target terms: pass through waypoints, stay inside a workspace box or inside joint ranges."""

from __future__ import annotations

import torch

from radp_guide._checks import as_data, integer, nonnegative, positive
from radp_guide.algebra import Term
from radp_guide.geometry import dist, squared_hinge

__all__ = ["Waypoint", "WorkspaceBox", "JointLimits"]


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
        self.dim = integer(dim, "dim")
        self.tol = nonnegative(tol, "tol", "metres")
        self.temperature = positive(temperature, "temperature", "dimensionless")
        self.scale = positive(scale, "scale", "metres")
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
        p = as_data(value, "points")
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
        d = dist(traj.unsqueeze(1), p.unsqueeze(2))  # (B, P, H)
        c = squared_hinge(d - self.tol, self.scale)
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



class WorkspaceBox(Term):
    """Keep points inside the box ``[lo, hi]``: ``sum_d ((relu(lo - x) + relu(x - hi)) / scale)^2``.

    Args:
        lo, hi: (D,) in trajectory units with lo < hi (slots ``lo``, ``hi``); scale: units (1 cm default).
    """

    slots = ("lo", "hi")

    def __init__(self, lo, hi, scale: float = 0.01, name: str | None = None):
        super().__init__(name)
        lo, hi = as_data(lo, "lo").reshape(-1), as_data(hi, "hi").reshape(-1)
        if lo.shape != hi.shape or not (lo < hi).all():
            raise ValueError(f"lo and hi must be (D,) with lo < hi, got lo={lo.tolist()} hi={hi.tolist()}")
        self.lo, self.hi, self.dim = lo, hi, lo.numel()
        self.scale = positive(scale, "scale", "trajectory units")

    def _set(self, key, value):
        v = as_data(value, key).reshape(-1)
        if v.numel() != self.dim:
            raise ValueError(f"{key} must have shape ({self.dim},), got {tuple(v.shape)}")
        setattr(self, key, v)

    def _cost(self, traj):
        lo, hi = self.lo.to(traj), self.hi.to(traj)
        out = torch.relu(lo - traj) + torch.relu(traj - hi)
        return (out / self.scale).pow(2).sum(-1)




class JointLimits(WorkspaceBox):
    """Keep every joint ``margin`` inside its range: :class:`WorkspaceBox` on ``[low + margin, high - margin]``.

    Args:
        low, high: (J,) radians (or metres for prismatic joints), low + 2 margin < high; margin: same units
        (default 0.05); scale: the hinge's unit (default 0.05).
    """

    def __init__(self, low, high, margin: float = 0.05, scale: float = 0.05, name: str | None = None):
        m = nonnegative(margin, "margin", "joint units (rad)")
        lo, hi = as_data(low, "low").reshape(-1), as_data(high, "high").reshape(-1)
        if lo.shape != hi.shape or not (lo + 2 * m < hi).all():
            raise ValueError(f"low and high must be (J,) joint ranges wider than 2 * margin = {2 * m}, got "
                             f"low={lo.tolist()} high={hi.tolist()}")
        super().__init__(lo + m, hi - m, scale=scale, name=name or "joint_limits")
