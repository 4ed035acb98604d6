"""Geometry shared by the terms: smooth distances, closest points on segments, the squared hinge, spheres.

Everything is batched with broadcasting; distances are ``sqrt(d^2 + EPS^2)`` so they are smooth where two
points coincide.
"""

from __future__ import annotations

import torch

from radp_guide._checks import as_data, host_array, positive

__all__ = ["EPS", "MAX_RADIUS", "dist", "closest_on_segment", "on_lane", "squared_hinge", "Spheres"]

EPS = 1e-6  #: metres: distances are sqrt(d^2 + EPS^2), smooth at coincidence
MAX_RADIUS = 2.0  #: metres: larger than any arm workspace; bigger radii are almost surely millimetres


def dist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Smooth Euclidean distance over the last dimension: (..., 3), (..., 3) -> (...)."""
    return ((a - b).pow(2).sum(-1) + EPS**2).sqrt()


def closest_on_segment(a: torch.Tensor, b: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Point of each segment ``[a, b]`` closest to ``c`` (all broadcast, (..., 3) metres) -> (..., 3).

    ``t* = clip((c - a).(b - a) / ||b - a||^2, 0, 1)``; a degenerate segment returns ``a``.
    """
    seg = b - a
    t = ((c - a) * seg).sum(-1, keepdim=True) / (seg.pow(2).sum(-1, keepdim=True) + EPS**2)
    return a + t.clamp(0.0, 1.0) * seg


def on_lane(centers: torch.Tensor, offset: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """The point of each sphere's lane closest to ``x``: the lane is the segment from the centre to the centre plus
    ``offset`` (where a moving sphere will be a while later); all broadcast, (..., 3) metres -> (..., 3). A
    sphere's distance to that point is its lane's: a cost on it pushes ``x`` out of the lane (sideways to the
    motion) rather than ahead of the sphere."""
    return closest_on_segment(centers, centers + offset, x)


def squared_hinge(excess: torch.Tensor, scale) -> torch.Tensor:
    """``(relu(excess) / scale)^2``: zero where the constraint holds (excess <= 0), smooth at the kink."""
    return (torch.relu(excess) / scale).pow(2)


def check_radii(r: torch.Tensor, name: str) -> torch.Tensor:
    """``r`` if every radius is in (0, :data:`MAX_RADIUS`] metres; else ``ValueError`` naming ``name`` (a radius
    above 2 m is almost surely millimetres)."""
    a = host_array(r)
    a = r if a is None else a
    if (a <= 0).any():
        raise ValueError(f"{name} must be > 0 metres, got {r.tolist()}")
    if (a > MAX_RADIUS).any():
        raise ValueError(f"{name} {r.tolist()} exceed {MAX_RADIUS} m, larger than any workspace: radii are in "
                         "metres (were millimetres passed?)")
    return r


class Spheres:
    """A set of M spheres, optionally moving at constant velocity, optionally per environment.

    Args:
        centers: (M, 3) or (B, M, 3) metres.
        radii: (M,) or (B, M) metres, each in (0, 2].
        velocities: like ``centers``, m/s (default zero).
        dt: seconds between horizon steps, for the extrapolation ``c + v * dt * (h + 1)``.
    """

    #: the fields :meth:`set` replaces: the slot names of every term that reads a Spheres
    SLOTS = ("centers", "radii", "velocities")

    def __init__(self, centers, radii, velocities=None, dt: float = 0.0125):
        self.dt = positive(dt, "dt", "seconds per horizon step")
        self.centers = self.radii = self.velocities = None
        self.set(centers=centers, radii=radii, velocities=velocities)

    def set(self, centers=None, radii=None, velocities=None) -> None:
        """Replace any of the fields, validating shapes against the others (fields given as the very tensors this
        set already holds are kept without a second check: the terms sharing one Spheres each pass it the same
        update)."""
        if all(v is None or v is getattr(self, k) for k, v in
               (("centers", centers), ("radii", radii), ("velocities", velocities))):
            return
        c = self.centers if centers is None else as_data(centers, "centers")
        if c.ndim not in (2, 3) or c.shape[-1] != 3:
            raise ValueError(f"centers must have shape (M, 3) or (B, M, 3) in metres, got {tuple(c.shape)}")
        r = self.radii if radii is None else as_data(radii, "radii")
        if r.ndim == 0:
            r = r.reshape(1)
        if tuple(r.shape) != tuple(c.shape[:-1]) and tuple(r.shape) != (c.shape[-2],):
            raise ValueError(f"radii must have shape (M,) or (B, M) matching centers {tuple(c.shape)}, got "
                             f"{tuple(r.shape)}")
        check_radii(r, "radii")
        if velocities is not None:
            v = as_data(velocities, "velocities")
        elif self.velocities is not None and self.velocities.shape == c.shape:
            v = self.velocities
        else:
            v = torch.zeros_like(c)
        if v.shape != c.shape:
            raise ValueError(f"velocities must have the shape of centers {tuple(c.shape)} (m/s), got {tuple(v.shape)}")
        self.centers, self.radii, self.velocities = c, r, v

    def snapshot(self):
        """A function restoring the current fields (for all-or-nothing updates)."""
        saved = (self.centers, self.radii, self.velocities)

        def restore() -> None:
            self.centers, self.radii, self.velocities = saved

        return restore

    def fields(self) -> dict[str, torch.Tensor]:
        return {k: getattr(self, k) for k in self.SLOTS}

    def lane_offset(self, lane: float, like: torch.Tensor) -> torch.Tensor:
        """(b, 1, M, 3) metres: how far each sphere moves in the next ``lane`` seconds (its velocity times lane)."""
        v = self.velocities.to(like)
        return (v.unsqueeze(0) if v.ndim == 2 else v).unsqueeze(1) * lane

    def predicted(self, H: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Centres (b, H, M, 3) at horizon steps 0..H-1 and radii (b, 1, M); b is 1 or B."""
        c, v = self.centers.to(like), self.velocities.to(like)
        if c.ndim == 2:
            c, v = c.unsqueeze(0), v.unsqueeze(0)
        key = (H, like.dtype, like.device)
        if getattr(self, "_t_key", None) == key:  # the horizon's time offsets, cached (hot path)
            t = self._t
        else:
            t = (self.dt * torch.arange(1, H + 1, dtype=like.dtype, device=like.device)).view(1, H, 1, 1)
            if not torch.compiler.is_compiling():  # traced into a graph: a constant there, no state to store
                self._t_key, self._t = key, t
        centers = c.unsqueeze(1) + v.unsqueeze(1) * t
        r = self.radii.to(like)
        r = r.unsqueeze(0) if r.ndim == 1 else r
        return centers, r.unsqueeze(1)

