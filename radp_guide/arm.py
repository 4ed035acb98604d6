"""Whole-arm repulsion: a set of arm spheres placed by a map from the trajectory, kept clear of obstacle spheres.

:class:`ArmRepel` charges every pair (arm sphere k, obstacle j) at every horizon step h with the compact-support
hinge on their surface gap ``s_hkj = ||p_hk - c_hj|| - r_k - R_j`` (metres)::

    cost_h = omega * sum_kj (relu(margin - s_hkj) / margin)^2

where the arm map gives the arm spheres ``p (B, H, K, 3)`` and radii ``r`` for a trajectory. Two maps:

- :class:`LinearizedArm`, for a Cartesian (end-effector) policy: the arm spheres move linearly with the planned
  end-effector targets, ``p_hk = base_k + G_k (x_h - tcp)``, where ``G_k`` (3, 3) is the arm's Jacobian at the
  sphere times a damped-least-squares inverse of the end-effector's Jacobian at the current joint configuration
  (:func:`dls_gains`): the first-order answer to "where is this piece of the arm when the end-effector is
  there". The environment refreshes ``base``, ``gains`` and ``tcp`` every tick (slots).
- forward kinematics of a joint-space trajectory (:class:`radp_guide.kinematics.JointCollision`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from radp_guide._checks import as_data, as_point, float64_array, nonnegative, positive
from radp_guide._kernels import point_gains
from radp_guide.algebra import Term
from radp_guide.geometry import Spheres, check_radii, dist, on_lane, squared_hinge

__all__ = ["ArmRepel", "LinearizedArm", "dls_gains", "motion_dof_gains", "controllable"]

_SPHERE_SLOTS = Spheres.SLOTS
#: B K M pairs from which ArmRepel screens the far ones out instead of charging all (a few scene spheres: dense)
_SCREEN_PAIRS = 2048


def _dls_pinv(J6: np.ndarray, damping: float) -> np.ndarray:
    """The damped pseudo-inverse ``J6^T (J6 J6^T + damping^2 I)^-1`` of (..., 6, n) Jacobians: (..., n, 6)."""
    J6t = np.swapaxes(J6, -1, -2)
    return J6t @ np.linalg.inv(J6 @ J6t + damping**2 * np.eye(J6.shape[-2]))


def dls_gains(point_jacobians: torch.Tensor, tcp_jacobian: torch.Tensor, damping: float = 0.01) -> torch.Tensor:
    """Gains ``G_k = J_k J6^T (J6 J6^T + damping^2 I)^-1 [:, :3]`` (B, K, 3, 3).

    Args:
        point_jacobians: (B, K, 3, n) positional Jacobians of K arm points w.r.t. the n arm joints (m/rad);
        tcp_jacobian: (B, 6, n) the end-effector's Jacobian, position rows then orientation rows (a held
            orientation: its rows ask for zero rotation); damping: metres (the DLS regulariser).

    Tensors give a tensor; float64 NumPy arrays give an array (the same arithmetic, without torch's per-call cost).
    """
    J6 = tcp_jacobian
    if isinstance(J6, np.ndarray):  # NumPy in, NumPy out (a control loop's per-tick refresh: no torch call)
        pinv = _dls_pinv(J6, damping)  # (B, n, 6)
        pj = np.asarray(point_jacobians)
        B, K, _, n = pj.shape  # one (3K, n) @ (n, 3) product per arm: NumPy's batched 3 x n products are slow
        return (pj.reshape(B, K * 3, n) @ pinv[..., :3]).reshape(B, K, 3, 3)
    eye = torch.eye(J6.shape[-2], dtype=J6.dtype, device=J6.device)
    pinv = J6.transpose(-1, -2) @ torch.linalg.inv(J6 @ J6.transpose(-1, -2) + damping**2 * eye)  # (B, n, 6)
    return point_jacobians @ pinv[..., :3].unsqueeze(1)


def motion_dof_gains(offsets: np.ndarray, cdof: np.ndarray, chain: np.ndarray, tcp_jacobian: np.ndarray,
                     damping: float = 0.01) -> np.ndarray:
    """:func:`dls_gains` of K arm points from a simulator's motion dofs, in one compiled loop (a control tick's arm
    refresh: about 10 us where the NumPy expression makes some twenty calls).

    Args (float64 NumPy): offsets (K, 3) each point minus the centre of mass of its body's kinematic root (m);
    cdof (n, 6) the n arm dofs' motion axes, angular then linear (MuJoCo's ``data.cdof``); chain (K, n) 1 where
    dof i moves point k, else 0; tcp_jacobian (6, n) the end-effector's Jacobian (position rows, then orientation
    rows); damping: metres.

    Returns: (K, 3, 3) gains; point k's Jacobian column i is ``chain_ki (cdof_i[3:] + cdof_i[:3] x offset_k)``, as
    MuJoCo's ``mj_jac`` builds it.
    """
    pinv3 = _dls_pinv(np.asarray(tcp_jacobian, dtype=np.float64), damping)[:, :3]
    return point_gains(np.ascontiguousarray(offsets, dtype=np.float64), np.ascontiguousarray(cdof, dtype=np.float64),
                       np.ascontiguousarray(chain, dtype=np.float64), np.ascontiguousarray(pinv3))


def controllable(points: torch.Tensor, centers: torch.Tensor, gains: torch.Tensor, min_gain: float) -> torch.Tensor:
    """Which (arm point, obstacle) pairs the end-effector can separate: ``||n_kj^T G_k|| >= min_gain``.

    Args:
        points: (B, H, K, 3) arm points (m); centers: obstacle centres (m) per pair, (b or B, H, 1 or K, M, 3)
        (the same for every arm point, or e.g. the nearest points of the obstacles' lanes); gains: (K, 3, 3) or
        (b, K, 3, 3), d point / d end-effector (dimensionless); min_gain: dimensionless.

    Returns: (B, H, K, M) float mask (1: charged), computed without gradient.
    """
    with torch.no_grad():
        g = gains.to(points)
        g = (g.unsqueeze(0) if g.ndim == 3 else g).expand(points.shape[0], -1, -1, -1)  # (B, K, 3, 3)
        return _separable(points.unsqueeze(3) - centers, g, min_gain, "bhkmi,bkij->bhkmj")  # (B, H, K, M, 3) rel


def _separable(rel: torch.Tensor, gains: torch.Tensor, min_gain: float, spec: str) -> torch.Tensor:
    """``||n^T G|| >= min_gain`` as a float mask, ``n = rel / ||rel||`` (rel (..., 3) m), with ``n^T G`` the einsum
    ``spec`` of n and ``gains`` (an explicit spec: a broadcast batched 1 x 3 matmul costs ~2x on the tick)."""
    n = rel / rel.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    return (torch.einsum(spec, n, gains).norm(dim=-1) >= min_gain).to(rel.dtype)


class LinearizedArm:
    """Arm sphere centres ``p_hk = base_k + G_k (x_h - tcp)`` for planned end-effector targets x (B, H, 3) m.

    Args:
        base: (B, K, 3) or (K, 3) sphere centres now (m); gains: (B, K, 3, 3) or (K, 3, 3) (dimensionless,
        :func:`dls_gains`); tcp: (B, 3) or (3,) the end-effector now (m); radii: (K,) or (B, K) m.

    Slots (refreshed every tick by the environment): ``base``, ``gains``, ``tcp``, ``arm_radii``.
    """

    in_dim = 3
    slots = ("base", "gains", "tcp", "arm_radii")

    def __init__(self, base, gains, tcp, radii):
        self.base = self.gains = self.tcp = self.arm_radii = None
        self.set(base=base, gains=gains, tcp=tcp, arm_radii=radii)

    def set(self, base=None, gains=None, tcp=None, arm_radii=None) -> None:
        """Replace any of the fields, validated together (K may change)."""
        b = self.base if base is None else as_data(base, "base")
        g = self.gains if gains is None else as_data(gains, "gains")
        t = self.tcp if tcp is None else as_data(tcp, "tcp")
        r = self.arm_radii if arm_radii is None else as_data(arm_radii, "arm_radii")
        if b.ndim not in (2, 3) or b.shape[-1] != 3:
            raise ValueError(f"base must have shape (K, 3) or (B, K, 3) in metres, got {tuple(b.shape)}")
        if g.shape[-2:] != (3, 3) or g.shape[:-2] != b.shape[:-1]:
            raise ValueError(f"gains must have shape {(*b.shape[:-1], 3, 3)} to match base, got {tuple(g.shape)}")
        if t.shape[-1] != 3 or t.ndim not in (1, 2):
            raise ValueError(f"tcp must have shape (3,) or (B, 3) in metres, got {tuple(t.shape)}")
        if r.shape[-1] != b.shape[-2] or r.ndim not in (1, 2):
            raise ValueError(f"arm_radii must be (K,) or (B, K) metres with K={b.shape[-2]}, got {tuple(r.shape)}")
        check_radii(r, "arm_radii")
        batch = {n: x.shape[0] for n, x, full in (("base", b, 3), ("gains", g, 4), ("tcp", t, 2), ("arm_radii", r, 2))
                 if x.ndim == full}
        if len(set(batch.values())) > 1:
            raise ValueError(f"base, gains, tcp and arm_radii must cover the same batch B (or none: shared), got "
                             f"{batch}")
        self.base, self.gains, self.tcp, self.arm_radii = b, g, t, r

    def fields(self) -> dict:
        return {"base": self.base, "gains": self.gains, "tcp": self.tcp, "arm_radii": self.arm_radii}

    def linearize(self, x) -> tuple:
        """The map at end-effector positions ``x`` (B, 3) m, in float64 NumPy: sphere centres (B, K, 3) m, their
        Jacobians w.r.t. the end-effector (B, K, 3, 3) (the gains: the map is affine) and radii (B, K) m (what
        :class:`~radp_guide.shield.SafetyFilter` needs each tick, without a torch call per term)."""
        x = np.asarray(x, dtype=np.float64)
        B = x.shape[0]
        base, gains, tcp, r = (float64_array(t) for t in (self.base, self.gains, self.tcp, self.arm_radii))
        if base.ndim == 3 and base.shape[0] not in (1, B):
            raise ValueError(f"LinearizedArm holds data of {base.shape[0]} environments, x has B={B}")
        K = base.shape[-2]
        gains = np.broadcast_to(gains, (B, K, 3, 3))
        p = base + np.einsum("bkij,bj->bki", gains, x - np.broadcast_to(tcp, (B, 3)))
        return p, gains, np.broadcast_to(r, (B, K)).copy()

    def __call__(self, traj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """traj (B, H, 3) m -> sphere centres (B, H, K, 3) m and radii (B or 1, 1, K) m."""
        if traj.ndim != 3 or traj.shape[-1] != 3:
            raise ValueError(f"LinearizedArm: traj must have shape (B, H, 3) in metres, got {tuple(traj.shape)}")
        B = traj.shape[0]
        b = next((x.shape[0] for x, full in ((self.base, 3), (self.tcp, 2), (self.arm_radii, 2)) if x.ndim == full), B)
        if b not in (1, B):
            raise ValueError(f"LinearizedArm holds data of {b} environments, traj has B={B} "
                             f"(shape {tuple(traj.shape)})")
        base, gains = self.base.to(traj), self.gains.to(traj)
        base = base.unsqueeze(0) if base.ndim == 2 else base  # (b, K, 3)
        gains = gains.unsqueeze(0) if gains.ndim == 3 else gains  # (b, K, 3, 3)
        d = traj - self.tcp.to(traj).expand(B, 3).unsqueeze(1)  # (B, H, 3)
        p = base.unsqueeze(1) + torch.einsum("bkij,bhj->bhki", gains, d)
        r = self.arm_radii.to(traj)
        return p, (r.unsqueeze(0) if r.ndim == 1 else r).unsqueeze(1)


class ArmRepel(Term):
    """Keep every arm sphere clear of obstacle spheres (see the module docstring).

    Args:
        spheres: :class:`~radp_guide.geometry.Spheres` obstacles (slots ``centers``, ``radii``, ``velocities``);
        arm: a map ``traj (B, H, D) -> (points (B, H, K, 3) m, radii broadcastable to (B, 1, K) m)``, e.g.
            :class:`LinearizedArm`; its ``slots`` (if any) are this term's slots too;
        margin: metres; omega: weight (dimensionless).
        min_gain: dimensionless, 0 (default) charges every pair. Above 0, a pair (arm sphere k, obstacle j) is
            charged only where the end-effector can move that sphere away from that obstacle:
            ``||n_kj^T G_k|| >= min_gain``, with ``n_kj`` the unit vector from the obstacle to the arm sphere and
            ``G_k`` the map's gain (``arm.gains``, (B, K, 3, 3), e.g. :class:`LinearizedArm`; the map must have
            them). The Polyak step divides the cost by its gradient's norm, so a pair the end-effector can hardly
            move (the shoulder, the head: gains near 0) asks for a huge end-effector displacement on every tick and
            sends the hand far away without clearing that pair; such pairs are better left to the task. The mask
            is piecewise constant (no gradient flows through it).
        lane: seconds, 0 (default): off. Above 0, each moving obstacle stands for its lane, the segment to where it
            will be ``lane`` seconds later (:class:`~radp_guide.obstacles.Repel`'s ``lane``): the arm steps out of
            its way instead of running ahead of it.
        anchor: None (default), or the end-effector position (3,) or (B, 3) metres (slot ``anchor``, e.g. the
            goal) whose own arm cost is free: each pair is charged only what it costs beyond what it costs with
            the end-effector at the anchor, ``relu(cost_hkj - cost_kj(anchor))`` (the obstacles where they are at
            the first step). With the arm near a sphere at a goal just behind it (the forearm over the sphere), no
            plan that reaches the goal can remove that cost, and the Polyak step, which sizes the step as if it
            could, would push the plan off the goal on every tick (:class:`~radp_guide.obstacles.RepelSwept`'s
            ``beyond_anchor`` for the end-effector). The safety filter still keeps every surface at its margin.
    """

    def __init__(self, spheres: Spheres, arm: Callable, margin: float = 0.05, omega: float = 1.0,
                 name: str | None = None, min_gain: float = 0.0, lane: float = 0.0, anchor=None):
        super().__init__(name)
        if not isinstance(spheres, Spheres):
            raise ValueError(f"{type(self).__name__} needs a Spheres obstacle set, got {type(spheres).__name__}")
        if not callable(arm):
            raise ValueError(f"arm must be a callable map traj -> (points, radii), got {type(arm).__name__}")
        self.obstacles, self.arm = spheres, arm
        self.margin = positive(margin, "margin", "metres")
        self.omega = positive(omega, "omega", "dimensionless")
        self.min_gain = nonnegative(min_gain, "min_gain", "dimensionless gain, 0: off")
        self.lane = nonnegative(lane, "lane", "seconds, 0: off")
        if self.min_gain > 0 and not hasattr(arm, "gains"):
            raise ValueError("ArmRepel(min_gain > 0) needs an arm map with gains (B, K, 3, 3), e.g. LinearizedArm")
        self.dim = getattr(arm, "in_dim", None)
        self.anchor = None
        self.slots = (*_SPHERE_SLOTS, *getattr(arm, "slots", ()), *(() if anchor is None else ("anchor",)))
        if anchor is not None:
            self._set_anchor(anchor)

    def _set_anchor(self, value) -> None:
        self.anchor = as_point(value, "anchor")

    def _set(self, key, value):
        self._set_many({key: value})

    def _set_many(self, values):
        sph = {k: v for k, v in values.items() if k in _SPHERE_SLOTS}
        mine = {k: v for k, v in values.items() if k not in _SPHERE_SLOTS and k != "anchor"}
        if sph:
            self.obstacles.set(**sph)
        if mine:
            self.arm.set(**mine)
        if "anchor" in values:
            self._set_anchor(values["anchor"])

    def _snapshot(self):
        restores = [super()._snapshot(), self.obstacles.snapshot()]
        if hasattr(self.arm, "fields"):
            saved = self.arm.fields()
            restores.append(lambda: self.arm.__dict__.update(saved))
        return lambda: [r() for r in restores]

    def _slot_values(self):
        anchor = {} if self.anchor is None else {"anchor": self.anchor}
        return {**self.obstacles.fields(), **(self.arm.fields() if hasattr(self.arm, "fields") else {}), **anchor}

    def _anchor_hinge(self, traj, c, R, off):
        """Each pair's hinge with the arm at the anchor (the end-effector there, or :class:`~radp_guide.kinematics.
        JointCollision`'s configuration): (B, 1, K, M), or None without an anchor."""
        if self.anchor is None:
            return None
        B = traj.shape[0]
        a = self.anchor.to(traj).expand(B, self.anchor.shape[-1]).unsqueeze(1)  # (B, 1, D): what the arm map takes
        pa, ra = self.arm(a)  # (B, 1, K, 3), (b, 1, K)
        ca = c[:, :1].unsqueeze(2)  # (b, 1, 1, M, 3): the obstacles at the first step
        if off is not None:
            ca = on_lane(ca, off.unsqueeze(2), pa.unsqueeze(3))
        sa = dist(pa.unsqueeze(3), ca) - ra.unsqueeze(-1) - R.unsqueeze(2)
        return squared_hinge(self.margin - sa, self.margin)

    def _cost(self, traj):
        H = traj.shape[1]
        p, r = self.arm(traj)  # (B, H, K, 3), (b, 1, K)
        c, R = self.obstacles.predicted(H, traj)  # (b, H, M, 3), (b, 1, M)
        off = self.obstacles.lane_offset(self.lane, traj) if self.lane > 0 else None  # (b, 1, M, 3)
        free = self._anchor_hinge(traj, c, R, off)  # (B, 1, K, M) or None
        if p.shape[0] * p.shape[2] * c.shape[2] >= _SCREEN_PAIRS and not torch.compiler.is_compiling():
            return self.omega * self._near_pairs_cost(p, r, c, R, off, free)
        c = c.unsqueeze(2)  # (b, H, 1, M, 3)
        if off is not None:  # the point of each obstacle's lane nearest each arm sphere: (B, H, K, M, 3)
            c = on_lane(c, off.unsqueeze(2), p.unsqueeze(3))
        s = dist(p.unsqueeze(3), c) - r.unsqueeze(-1) - R.unsqueeze(2)  # (B, H, K, M)
        cost = squared_hinge(self.margin - s, self.margin)
        if free is not None:
            cost = torch.relu(cost - free)
        if self.min_gain > 0:
            cost = cost * controllable(p, c, self.arm.gains, self.min_gain)
        return self.omega * cost.sum((-1, -2))

    def _near_pairs_cost(self, p, r, c, R, off, free=None) -> torch.Tensor:
        """The same cost summed over the (environment, arm sphere, obstacle) pairs that can come within the margin
        at some horizon step, (B, H); every other pair's hinge is exactly 0 there, so the sum is unchanged.

        The screen (no gradient) bounds each pair's gap below over the whole horizon by the triangle inequality:
        the distance between the centres of the bounding spheres of arm sphere k's H positions and of obstacle
        j's H positions (and lane ends), less both bounding radii and both sphere radii. A perceived cloud of M
        ~ 100 points against K ~ 50 arm spheres leaves a few percent of the B K M pairs near the arm."""
        B, H, K, _ = p.shape
        with torch.no_grad():
            pc = 0.5 * (p.amax(1) + p.amin(1))  # (B, K, 3)
            rho = (p - pc.unsqueeze(1)).norm(dim=-1).amax(1)  # (B, K)
            ends = c if off is None else torch.cat([c, c + off], 1)  # (b, H or 2H, M, 3)
            cc = 0.5 * (ends.amax(1) + ends.amin(1))  # (b, M, 3)
            sig = (ends - cc.unsqueeze(1)).norm(dim=-1).amax(1)  # (b, M)
            gap = ((pc.unsqueeze(2) - cc.unsqueeze(1)).norm(dim=-1) - rho.unsqueeze(2) - sig.unsqueeze(1)
                   - r[:, 0].unsqueeze(2) - R[:, 0].unsqueeze(1))  # (B, K, M)
            bi, ki, ji = (gap < self.margin).nonzero(as_tuple=True)
        if not len(bi):
            return p.sum((-1, -2)) * 0.0  # (B, H) zeros on the graph: the Polyak step still has a gradient
        zero = torch.zeros_like(bi)

        def env(x):  # each pair's environment in x, whose batch is B or 1 (shared)
            return bi if x.shape[0] == B else zero

        pn = p[bi, :, ki]  # (N, H, 3)
        cn = c[env(c), :, ji]
        if off is not None:
            cn = on_lane(cn, off[env(off), :, ji], pn)
        s = dist(pn, cn) - r[env(r), 0, ki].unsqueeze(-1) - R[env(R), 0, ji].unsqueeze(-1)  # (N, H)
        cost = squared_hinge(self.margin - s, self.margin)
        if free is not None:
            cost = torch.relu(cost - free[bi, 0, ki, ji].unsqueeze(-1))
        if self.min_gain > 0:
            g = self.arm.gains.to(p)
            g = g[ki] if g.ndim == 3 else g[env(g), ki]  # (N, 3, 3)
            with torch.no_grad():
                mask = _separable(pn - cn, g, self.min_gain, "nhi,nij->nhj")
            cost = cost * mask
        return p.new_zeros(B, H).index_add(0, bi, cost)
