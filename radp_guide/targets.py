"""Target terms: pass through waypoints, stay inside a workspace box or inside joint ranges, match a prefix."""

from __future__ import annotations

import math

import torch

from radp_guide._checks import as_data, integer, nonnegative, positive
from radp_guide.algebra import Term
from radp_guide.geometry import dist, squared_hinge

__all__ = ["Waypoint", "WorkspaceBox", "JointLimits", "MatchPrefix", "prefix_weights"]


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


def prefix_weights(horizon: int, delay: int, execute: int) -> torch.Tensor:
    """Real-time chunking's soft mask over a new chunk of ``horizon`` actions (Black et al., 2025, Eq. 5).

    ``w_i = 1`` for the ``delay`` actions that execute while the new chunk is computed; exponentially decaying,
    ``c_i (e^c_i - 1) / (e - 1)`` with ``c_i = (H - s - i) / (H - s - d + 1)``, over the rest of the previous
    chunk's overlap; 0 from ``H - s`` on (no previous action there), where ``s = execute`` is the number of
    actions executed per chunk.

    Args:
        horizon: H >= 1; delay: d in [0, H]; execute: s in [1, H] (ticks between chunk starts).

    Returns:
        (H,) float weights in [0, 1], non-increasing.
    """
    H = integer(horizon, "horizon")
    d = int(delay)
    s = int(execute)
    if not 0 <= d <= H or not 1 <= s <= H:
        raise ValueError(f"need 0 <= delay <= horizon={H} and 1 <= execute <= horizon, got delay={delay}, "
                         f"execute={execute} (control steps)")
    i = torch.arange(H, dtype=torch.float64)
    span = H - s - d + 1
    c = (H - s - i) / span if span > 0 else torch.zeros(H, dtype=torch.float64)
    w = torch.where(i < d, 1.0, c * torch.expm1(c) / math.expm1(1.0))
    return torch.where(i >= max(H - s, d), torch.where(i < d, 1.0, 0.0), w).clamp(0.0, 1.0)


class MatchPrefix(Term):
    """Stay on a previously committed plan: ``w_h (||x_h - p_h|| / scale)^2`` per step.

    The inpainting cost of real-time chunking written as a guidance term: ``prefix`` holds the actions already
    committed for the new plan's times, ``weights`` how much each step must keep them (:func:`prefix_weights`;
    0 where there is nothing to keep).

    Args:
        prefix: (B, H, D) in the trajectory's units (slot ``prefix``); weights: (H,) or (B, H), >= 0 (slot
            ``weights``); scale: trajectory units (1 cm default).
    """

    slots = ("prefix", "weights")

    def __init__(self, prefix, weights, scale: float = 0.01, name: str | None = None):
        super().__init__(name)
        self.scale = positive(scale, "scale", "trajectory units")
        self.prefix = self.weights = None
        self._set("prefix", prefix)
        self._set("weights", weights)

    def _set(self, key, value):
        v = as_data(value, key)
        if key == "prefix":
            if v.ndim != 3:
                raise ValueError(f"prefix must have shape (B, H, D) in trajectory units, got {tuple(v.shape)}")
            self.prefix, self.dim = v, v.shape[-1]
            return
        if v.ndim not in (1, 2) or v.shape[-1] != self.prefix.shape[1] or (v < 0).any():
            raise ValueError(f"weights must be (H,) or (B, H) >= 0 with H={self.prefix.shape[1]}, got "
                             f"{tuple(v.shape)}")
        self.weights = v

    def _cost(self, traj):
        p, w = self.prefix.to(traj), self.weights.to(traj)
        if p.shape[1] != traj.shape[1]:
            raise ValueError(f"{self.name}: prefix has H={p.shape[1]}, traj has H={traj.shape[1]}")
        return w * ((traj - p) / self.scale).pow(2).sum(-1)
