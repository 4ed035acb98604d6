"""Motion terms: finite-difference speed and acceleration limits along the trajectory, and a servo model of where
a position-controlled arm goes given its commands (:class:`ServoModel`, a map for ``Through``).

Both may include the state now (slot ``current``, and for :class:`AccelLimit` also ``previous``, the state one
step ago) so the first planned step is limited relative to where the robot is.
"""

from __future__ import annotations

import torch

from radp_guide._checks import as_data, integer, positive
from radp_guide.algebra import Term
from radp_guide.geometry import EPS, dist, squared_hinge

__all__ = ["SpeedLimit", "AccelLimit", "ServoModel", "IntegrateDeltas"]


def _state(value, name: str, dim: int) -> torch.Tensor | None:
    """A (D,) or (B, D) state in trajectory units, or None."""
    if value is None:
        return None
    v = as_data(value, name)
    if v.shape[-1] != dim or v.ndim not in (1, 2):
        raise ValueError(f"{name} must have shape ({dim},) or (B, {dim}) in trajectory units, got {tuple(v.shape)}")
    return v


def _prepend(traj: torch.Tensor, *states: torch.Tensor | None) -> torch.Tensor:
    """[states..., traj] along the horizon, (B, H + len(states), D); missing states repeat traj[:, 0]."""
    B, _, D = traj.shape
    parts = [traj[:, :1] if s is None else s.to(traj).expand(B, D).unsqueeze(1) for s in states]
    return torch.cat([*parts, traj], dim=1)


class SpeedLimit(Term):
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
        super().__init__(name)
        self.dim = integer(dim, "dim")
        self.per_axis = bool(per_axis)
        if self.per_axis:  # (D,) float64 limits, cast to the trajectory's dtype in use
            vm = as_data(v_max, "v_max", like=torch.zeros((), dtype=torch.float64)).reshape(-1)
            vm = vm.expand(self.dim).clone() if vm.numel() == 1 else vm
            if vm.shape != (self.dim,) or not (torch.isfinite(vm).all() and (vm > 0).all()):
                raise ValueError(f"v_max must be > 0 trajectory units per second, a scalar or ({self.dim},) per "
                                 f"axis, got {vm.tolist()}")
            self.v_max = vm
        else:
            self.v_max = positive(v_max, "v_max", "trajectory units per second")
        self.dt = positive(dt, "dt", "seconds per step")
        self.current = _state(current, "current", self.dim)

    slots = ("current",)

    def _set(self, key, value):
        setattr(self, key, _state(value, key, self.dim))

    def _cost(self, traj):
        x = _prepend(traj, self.current)
        if self.per_axis:
            vm = self.v_max.to(traj)
            v = (x[:, 1:] - x[:, :-1]).abs() / self.dt
            return squared_hinge(v - vm, vm).sum(-1)
        v = dist(x[:, 1:], x[:, :-1]) / self.dt
        return squared_hinge(v - self.v_max, self.v_max)



class AccelLimit(Term):
    """Penalise finite-difference acceleration above ``a_max``.

    ``a_h = ||x_h - 2 x_{h-1} + x_{h-2}|| / dt^2`` with ``x_{-1}`` = slot ``current`` and ``x_{-2}`` = slot
    ``previous`` (the state one step ago), cost ``(relu(a_h - a_max) / a_max)^2``. Without those states the plan
    starts at rest at ``x_0``; with ``free_start=True`` (no states allowed) only the plan's own second differences
    are charged, ``h >= 2`` (the first two steps cost 0): a smoothness term that does not hold the plan to the
    robot's present motion.
    """

    slots = ("current", "previous")

    def __init__(self, a_max: float, dt: float, dim: int = 3, current=None, previous=None, name: str | None = None,
                 free_start: bool = False):
        super().__init__(name)
        self.dim = integer(dim, "dim")
        self.a_max = positive(a_max, "a_max", "trajectory units per second^2")
        self.dt = positive(dt, "dt", "seconds per step")
        self.current = _state(current, "current", self.dim)
        self.previous = _state(previous, "previous", self.dim)
        self.free_start = bool(free_start)
        if self.free_start:
            if current is not None or previous is not None:
                raise ValueError("AccelLimit(free_start=True) charges the plan alone: give no current / previous")
            self.slots = ()

    def _set(self, key, value):
        setattr(self, key, _state(value, key, self.dim))

    def _cost(self, traj):
        if self.free_start:
            acc = traj[:, 2:] - 2 * traj[:, 1:-1] + traj[:, :-2]
            a = (acc.pow(2).sum(-1) + EPS**2).sqrt() / self.dt**2
            return torch.nn.functional.pad(squared_hinge(a - self.a_max, self.a_max), (2, 0))
        cur = self.current
        prev = self.previous if self.previous is not None else cur
        x = _prepend(traj, prev, cur)
        acc = x[:, 2:] - 2 * x[:, 1:-1] + x[:, :-2]
        a = (acc.pow(2).sum(-1) + EPS**2).sqrt() / self.dt**2
        return squared_hinge(a - self.a_max, self.a_max)


class ServoModel:
    """Where a position-controlled arm will be, given the commands it is about to receive: a map for
    :class:`~radp_guide.algebra.Through` (``JointCollision(...).through(servo)`` charges the configurations the
    arm passes, not the commands it is sent).

    Per joint a second-order linear servo, ``q_{h+1} = q_h + a (c_h - q_h) + b (q_h - q_{h-1})``: ``a`` the
    fraction of the command error closed per step, ``b`` the share of the last step's motion carried on. At a
    constant command velocity v the arm trails its command by ``v (1 - b) / a`` (``(1 - b) / a`` steps). From the
    measured positions of this step and the last (``set_state(measured, previous)``, (J,) or (B, J), radians or
    the commands' units), commands (B, H, J) -> positions (B, H, J) at steps 1 .. H (the position reached after
    each command). Linear in the commands, so exact to differentiate; stable coefficients are required
    (``ValueError`` otherwise).

    Args:
        a: (J,) or scalar, 0 < a; b: (J,) or scalar, 0 <= b < 1 (dimensionless); the pair must be stable
            (both roots of ``z^2 - (1 - a + b) z + b`` inside the unit circle).
    """

    def __init__(self, a, b, measured=None, previous=None):
        self.a = as_data(a, "a").reshape(-1)
        self.b = as_data(b, "b").reshape(-1)
        if self.a.shape != self.b.shape and 1 not in (self.a.numel(), self.b.numel()):
            raise ValueError(f"a and b must have the same shape (J,) or be scalars, got {tuple(self.a.shape)} and "
                             f"{tuple(self.b.shape)}")
        if not bool((self.a > 0).all()) or not bool(((self.b >= 0) & (self.b < 1)).all()):
            raise ValueError(f"ServoModel needs a > 0 and 0 <= b < 1 (dimensionless), got a={self.a.tolist()}, "
                             f"b={self.b.tolist()}")
        if not bool(((1 - self.a + self.b).abs() < 1 + self.b).all()):
            raise ValueError(f"ServoModel coefficients are unstable (|1 - a + b| must be < 1 + b): "
                             f"a={self.a.tolist()}, b={self.b.tolist()}")
        J = max(self.a.numel(), self.b.numel())
        self.in_dim = J if J > 1 else None
        self.measured = self.previous = None
        if measured is not None:
            self.set_state(measured, previous)

    def set_state(self, measured, previous=None) -> None:
        """The measured positions now and one step ago ((J,) or (B, J); ``previous=None``: at rest)."""
        q = as_data(measured, "measured")
        p = q if previous is None else as_data(previous, "previous")
        J = self.in_dim or q.shape[-1]
        for name, v in (("measured", q), ("previous", p)):
            if v.ndim not in (1, 2) or v.shape[-1] != J:
                raise ValueError(f"{name} must be ({J},) or (B, {J}) joint positions, got {tuple(v.shape)}")
        if p.shape != q.shape:
            raise ValueError(f"previous {tuple(p.shape)} and measured {tuple(q.shape)} must have the same shape")
        self.measured, self.previous = q, p

    def __call__(self, cmd: torch.Tensor) -> torch.Tensor:
        if self.measured is None:
            raise ValueError("ServoModel: call set_state(measured, previous) before mapping a plan")
        B, H, J = cmd.shape
        a, b = self.a.to(cmd), self.b.to(cmd)
        q, q_prev = self.measured.to(cmd).expand(B, J), self.previous.to(cmd).expand(B, J)
        out = []
        for h in range(H):
            q, q_prev = q + a * (cmd[:, h] - q) + b * (q - q_prev), q
            out.append(q)
        return torch.stack(out, dim=1)


class IntegrateDeltas:
    """Where position-delta actions lead: a map for :class:`~radp_guide.algebra.Through`, so a Cartesian term
    charges the positions a MetaWorld-style plan reaches (``RepelPoints(...).through(IntegrateDeltas(0.01))``).

    Actions (B, H, A) whose first three values are a displacement command in [-1, 1] (MetaWorld: ``a[:3]``, the
    gripper in ``a[3]`` ignored) -> positions (B, H, 3) metres, ``p_h = current + scale * sum_{i <= h}
    clamp(a_i[:3], -1, 1)`` from the measured position ``current`` (slot-like: :meth:`set_state`, (3,) or (B, 3)
    metres). ``clamp`` is what the environment applies; its gradient is zero where a command saturates.

    Args:
        scale: metres per unit action per step (MetaWorld's ``action_scale``, 1/100).
        in_dim: A, the action dimension (MetaWorld: 4).
        current: optional initial measured position.
    """

    def __init__(self, scale: float, in_dim: int = 4, current=None):
        self.scale = positive(scale, "scale", "metres per unit action per step")
        if not isinstance(in_dim, int) or in_dim < 3:
            raise ValueError(f"in_dim must be an int >= 3 (the first three values: the displacement), got {in_dim!r}")
        self.in_dim = in_dim
        self.current = None
        if current is not None:
            self.set_state(current)

    def set_state(self, current) -> None:
        """The measured position now: (3,) or (B, 3) metres (the tcp MetaWorld observes in ``obs[:3]``)."""
        c = as_data(current, "current")
        if c.ndim not in (1, 2) or c.shape[-1] != 3:
            raise ValueError(f"current must be (3,) or (B, 3) metres, got {tuple(c.shape)}")
        self.current = c

    def __call__(self, actions: torch.Tensor) -> torch.Tensor:
        if self.current is None:
            raise ValueError("IntegrateDeltas: call set_state(current) before mapping a plan")
        B = actions.shape[0]
        c = self.current.to(actions)
        if c.ndim == 2 and c.shape[0] not in (1, B):
            raise ValueError(f"IntegrateDeltas: current is given for {c.shape[0]} environments, the plan for {B}")
        steps = self.scale * actions[..., :3].clamp(-1.0, 1.0)
        return c.reshape(-1, 1, 3) + torch.cumsum(steps, dim=1)


class Leading:
    """The first ``k`` values of every action: a map for :class:`~radp_guide.algebra.Through`, so a joint-space
    term charges the joint targets of an action that also carries a gripper command
    (``JointCollision(...).through(Leading(7, 8))`` on a Panda's (B, H, 8) plan of 7 joint targets and a gripper).

    Args:
        k: values kept (>= 1); in_dim: A, the action dimension (> k).
    """

    def __init__(self, k: int, in_dim: int):
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ValueError(f"k must be an int >= 1 (action values kept), got {k!r}")
        if isinstance(in_dim, bool) or not isinstance(in_dim, int) or in_dim <= k:
            raise ValueError(f"in_dim must be an int > k={k} (the action dimension), got {in_dim!r}")
        self.k, self.in_dim = k, in_dim

    def __call__(self, actions: torch.Tensor) -> torch.Tensor:
        if actions.ndim != 3 or actions.shape[-1] != self.in_dim:
            raise ValueError(f"Leading: actions must be (B, H, {self.in_dim}), got {tuple(actions.shape)}")
        return actions[..., : self.k]
