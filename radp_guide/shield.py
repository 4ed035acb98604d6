"""A safety filter on the executed end-effector command: a discrete-time control barrier function (CBF).

Guidance shapes the plan, but nothing guarantees that the one command executed now keeps the arm clear: the
step is a normalised gradient step on a summed cost, and a plan that is still moving away from a sphere's
surface may already have committed the next command into it. :class:`SafetyFilter` checks the command that is
about to be executed, and where it would break a barrier it replaces it by the nearest command that does not.

For every protected point k (the end-effector itself and, through a body map such as
:class:`~radp_guide.arm.LinearizedArm`, every arm sphere) and every obstacle sphere j, the barrier is the surface
gap minus a margin, ``h_kj = ||p_k - c_j|| - r_k - R_j - margin`` (metres). A command with end-effector
displacement ``d`` (m, from the end-effector now) is safe when, with the point moved to ``p_k + J_k d`` (``J_k``
the body map's (3, 3) Jacobian) and the sphere to where it is one step later (``c_j + v_j dt``),

    n_kj . (p_k + J_k d - c_j - v_j dt) - r_k - R_j - margin >= (1 - gamma) h_kj          (n_kj: unit, c_j -> p_k)

the linearised form of the discrete CBF condition ``h(t+1) >= (1 - gamma) h(t)`` (``0 < gamma <= 1``; it lets
a gap shrink by at most the fraction gamma per step, so a point approaches a surface geometrically and never
crosses it; the left side is a lower bound of the new gap, so the linearisation is conservative in the
distance). With ``max_step`` the displacement is first clipped per axis to what the robot executes in one step
(MetaWorld's ``action_scale``), and the filtered displacement must stay inside that box too.

The filtered displacement solves ``min ||d - d_cmd||^2`` subject to these half-spaces: a three-variable quadratic
programme, solved per environment exactly by the Goldfarb-Idnani dual active-set method (``quadprog``, compiled:
a few tens of microseconds for a few hundred rows on three variables). Where no displacement satisfies every
barrier (a sphere closes faster than the arm can retreat, or spheres on both sides) that programme has no
solution, and the result is the least-violating compromise: damped semismooth Newton on the exact-penalty form
(``rho`` times the squared violations; Armijo backtracking, since the undamped active-set iteration can cycle),
each iteration one (3, 3) solve in float64 NumPy, exact up to violations of order ``1 / rho``. Commands already
safe pass through untouched (bit for bit).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import quadprog
import torch

from radp_guide._checks import float64_array, integer, nonnegative, positive
from radp_guide._kernels import barrier_rows, violated, warm_up
from radp_guide.geometry import Spheres

__all__ = ["SafetyFilter"]

_FREE = -1e9  # metres: the bound of a dropped barrier (``0 . d >= _FREE`` always holds)




def _point(value, name: str) -> np.ndarray:
    """A point slot (3,) or (B, 3) metres as a finite NumPy copy: float64 tensors and arrays stay float64, anything
    else is float32 (what :func:`~radp_guide._checks.as_data` makes of it); else ``ValueError`` naming ``name``."""
    try:
        if torch.is_tensor(value):
            a = value.detach().cpu().numpy()
        else:
            a = np.asarray(value)
        a = np.array(a, dtype=np.float64 if a.dtype == np.float64 else np.float32)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be numeric array data of shape (3,) or (B, 3) in metres, got "
                         f"{type(value).__name__}: {e}") from None
    if a.ndim not in (1, 2) or a.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (3,) or (B, 3) in metres, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or inf: {a.tolist()}")
    return a


def _command(command) -> np.ndarray:
    """A (B, 3) float32 or float64 command (m, a tensor or an array) as a NumPy array (a tensor's memory shared), or
    ``ValueError``: the wrong shape, or a non-finite row (a non-finite command is never passed through)."""
    a = command.detach().cpu().numpy() if torch.is_tensor(command) else command
    if not isinstance(a, np.ndarray) or a.ndim != 2 or a.shape[-1] != 3 or a.dtype not in (np.float32, np.float64):
        raise ValueError(f"command must be a tensor of shape (B, 3) in metres (float32 or float64), got "
                         f"{tuple(getattr(a, 'shape', ())) or type(command).__name__}")
    finite = np.isfinite(a).all(-1)
    if not finite.all():
        bad = np.flatnonzero(~finite)[:4].tolist()
        raise ValueError(f"command (B, 3) m contains NaN or inf in rows {bad}: a non-finite command is never "
                         "passed through")
    return a


class SafetyFilter:
    """Project an executed end-effector command onto the set that keeps every protected point clear.

    Args:
        spheres: the obstacle :class:`~radp_guide.geometry.Spheres` (shared with the guide: its slots are
            refreshed wherever the guide's are); their ``dt`` is the control period (s).
        bodies: maps ``traj (B, H, 3) m -> (points (B, H, K, 3) m, radii broadcastable to (B, 1, K) m)``, e.g.
            :class:`~radp_guide.arm.LinearizedArm` (shared with the guide's arm term); linearised here by finite
            differences of ``jac_step`` metres (exact for a linear map).
        point_radius: metres of the end-effector point itself (0: the point; None: the point is not protected).
        margin: metres kept beyond every surface; gamma: the CBF decay rate in (0, 1] (smaller: slower approach).
        max_step: None, or the largest end-effector displacement per axis in one step (m).
        smoothing: in [0, 1): before the barriers, the displacement asked for is blended with the one this filter
            let through at the previous call, ``d = (1 - smoothing) d_cmd + smoothing d_prev`` (a first-order
            low-pass filter of the executed velocity; 0: off). The barriers still win: the blended command is
            what gets projected. ``reset()`` forgets ``d_prev`` (a new episode).
        current: (B, 3) or (3,) the end-effector now (m), slot ``current``, refreshed every tick.
        min_gain: dimensionless, 0 (default): every barrier is kept. Above 0, a barrier whose row ``n_kj^T J_k``
            has a norm below ``min_gain`` is dropped: an end-effector displacement of norm ``||d||`` moves that
            point at most ``min_gain ||d||`` away from that sphere (the shoulder, the head), so its barrier cannot be
            met by the end-effector, and as a "least-violating compromise" it would drive the displacement to
            ``max_step`` along that row on every step without clearing the point. The end-effector point itself
            (``J = I``) is always kept.
        iters: the least-violating compromise's damped Newton iterations at most (the recorded hard cases of the
            reach scenes need up to 40); rho: its penalty weight (dimensionless, > 0).
        (slot ``settle``, optional) the point (B, 3) m the protected points are placed at before the displacement
            acts, instead of ``current``: for an arm that keeps moving after its command changes (MetaWorld's
            mocap integrates the commanded displacements, and the measured end-effector trails that target by up
            to ~3 cm at 1 cm per step), e.g. the end-effector moved ahead along its measured velocity
            (:class:`radp_bench.guides.ShieldGuard`'s ``momentum``). Unset (the default, and after ``reset``):
            ``current``. The command's displacement is still taken from ``current``.

    Attributes:
        filtered: commands changed since construction; infeasible: of those, ones left violating a barrier
            by more than 1 mm; last_changed: (B,) bool, which rows the latest call changed.
    """

    slots = ("current", "settle")

    def __init__(self, spheres: Spheres, bodies: Sequence[Callable] = (), point_radius: float | None = 0.0,
                 margin: float = 0.01, gamma: float = 0.3, max_step: float | None = None, current=None,
                 iters: int = 50, rho: float = 1e6, jac_step: float = 0.01, smoothing: float = 0.0,
                 min_gain: float = 0.0):
        if not isinstance(spheres, Spheres):
            raise ValueError(f"SafetyFilter needs a Spheres obstacle set, got {type(spheres).__name__}")
        if any(not callable(b) for b in bodies):
            raise ValueError("bodies must be callable maps traj (B, H, 3) -> (points (B, H, K, 3), radii)")
        if point_radius is None and not bodies:
            raise ValueError("SafetyFilter protects nothing: give bodies or a point_radius (metres)")
        self.spheres, self.bodies = spheres, list(bodies)
        self.point_radius = None if point_radius is None else nonnegative(point_radius, "point_radius", "metres")
        self.margin = nonnegative(margin, "margin", "metres")
        self.gamma = positive(gamma, "gamma", "dimensionless CBF rate in (0, 1]")
        if self.gamma > 1:
            raise ValueError(f"gamma must be in (0, 1] (dimensionless CBF rate), got {gamma}")
        self.max_step = None if max_step is None else positive(max_step, "max_step", "metres per axis per step")
        self.iters = integer(iters, "iters")
        self.rho = positive(rho, "rho", "dimensionless penalty weight")
        self.jac_step = positive(jac_step, "jac_step", "metres")
        self.smoothing = nonnegative(smoothing, "smoothing", "dimensionless weight in [0, 1)")
        self.min_gain = nonnegative(min_gain, "min_gain", "dimensionless gain, 0: off")
        if self.min_gain >= 1:
            raise ValueError(f"min_gain must be in [0, 1) (dimensionless; the end-effector's own barriers have "
                             f"gain 1), got {min_gain}")
        if self.smoothing >= 1:
            raise ValueError(f"smoothing must be in [0, 1) (the previous displacement's weight), got {smoothing}")
        # the per-tick state as NumPy arrays (the filter's arithmetic is NumPy: no torch call on the control tick)
        self._prev_d: np.ndarray | None = None  # (B, 3) m, the displacement let through at the last call
        self._current: np.ndarray | None = None
        self._settle_at: np.ndarray | None = None
        if current is not None:
            self.set(current=current)
        self.filtered = self.infeasible = 0
        self._changed = np.zeros(0, dtype=bool)
        warm_up()  # the compiled kernels loaded now, not on the first control tick

    def set(self, current=None, settle=None) -> None:
        """Replace the end-effector position now and the point the barriers act from (``settle``), each (B, 3)
        or (3,) metres: tensors or NumPy arrays (float64 tensors stay float64; anything else is float32, as the
        guide's slots are)."""
        if current is not None:
            self._current = _point(current, "current")
        if settle is not None:
            self._settle_at = _point(settle, "settle")

    @property
    def current(self) -> torch.Tensor | None:
        """The end-effector now, (B, 3) or (3,) metres (slot ``current``; None until set)."""
        return None if self._current is None else torch.from_numpy(self._current)

    @property
    def settle(self) -> torch.Tensor | None:
        """The point the barriers act from, (B, 3) or (3,) metres (slot ``settle``; None: ``current``)."""
        return None if self._settle_at is None else torch.from_numpy(self._settle_at)

    @property
    def last_changed(self) -> torch.Tensor:
        """(B,) bool: which rows the latest call changed."""
        return torch.from_numpy(self._changed)

    def _body_points(self, i: int, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``bodies[i]`` at end-effector positions x (B, H, 3) m, checked: points (B, H, K, 3) m, radii (B, K) m."""
        B, H = x.shape[:2]
        p, r = self.bodies[i](x)
        if p.ndim != 4 or tuple(p.shape[:2]) != (B, H) or p.shape[-1] != 3:
            raise ValueError(f"SafetyFilter: bodies[{i}] must map (B={B}, H={H}, 3) to points (B, H, K, 3) m, got "
                             f"{tuple(p.shape)}")
        r = torch.as_tensor(r)
        if r.numel() not in (p.shape[2], B * p.shape[2]):
            raise ValueError(f"SafetyFilter: bodies[{i}] radii must be broadcastable to (B={B}, 1, K={p.shape[2]}) "
                             f"m, got {tuple(r.shape)}")
        return p.to(x.dtype), r.to(x.dtype).reshape(-1, p.shape[2]).expand(B, p.shape[2])

    def _linearized(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The protected points at the end-effector now ``x0`` (B, 3) m, their Jacobians w.r.t. the end-effector
        and their radii: (B, K, 3) m, (B, K, 3, 3), (B, K) m. A body map with a ``linearize(x0)`` method (an affine
        map such as :class:`~radp_guide.arm.LinearizedArm`) gives them exactly; any other is differenced by
        ``jac_step`` metres (:meth:`_body_points`)."""
        B = x0.shape[0]
        pts, jacs, rads = [], [], []
        if self.point_radius is not None:
            pts.append(x0[:, None])
            jacs.append(np.broadcast_to(np.eye(3), (B, 1, 3, 3)))
            rads.append(np.full((B, 1), self.point_radius))
        for i, body in enumerate(self.bodies):
            if hasattr(body, "linearize"):
                p, jac, r = body.linearize(x0)
                if p.shape[0] != B or p.ndim != 3 or jac.shape != (*p.shape, 3) or r.shape != p.shape[:2]:
                    raise ValueError(f"SafetyFilter: bodies[{i}].linearize must give points (B={B}, K, 3) m, Jacobians "
                                     f"(B, K, 3, 3) and radii (B, K) m, got {p.shape}, {jac.shape}, {r.shape}")
            else:
                probe = x0[:, None] + np.concatenate([np.zeros((1, 3)), self.jac_step * np.eye(3)])  # (B, 4, 3)
                pt, r = (t.detach().numpy() for t in self._body_points(i, torch.from_numpy(probe)))
                p = pt[:, 0]
                jac = (pt[:, 1:] - p[:, None]).transpose(0, 2, 3, 1) / self.jac_step
            if not (np.isfinite(p).all() and np.isfinite(jac).all() and np.isfinite(r).all()):
                raise ValueError(f"SafetyFilter: bodies[{i}] returned NaN or inf points or radii (m): its data (e.g. "
                                 "an arm linearisation) is not finite")
            pts.append(p)
            jacs.append(jac)
            rads.append(r)
        return np.concatenate(pts, 1), np.concatenate(jacs, 1), np.concatenate(rads, 1)

    def barriers(self, command: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The linear barrier constraints ``A d >= b`` on the displacement, and the displacement asked for.

        Args: command (B, 3) m. Returns: A (B, C, 3), b (B, C) m, d_cmd (B, 3) m (clipped to ``max_step``), float64.
        """
        a = _command(command).astype(np.float64)
        return tuple(torch.from_numpy(t) for t in self._barriers(a))

    def _barriers(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`barriers` of commands ``a`` (B, 3) float64 m, as float64 NumPy arrays (the filter's own arithmetic:
        a few hundred constraints on three variables, where each torch call's overhead would cost more than its
        work)."""
        B = a.shape[0]
        x0 = self._now(B, np.float64)
        d = a - x0
        if self.max_step is not None:
            d = np.clip(d, -self.max_step, self.max_step)
        # the protected points where the displacement acts from: now, or at the settle slot's point
        p0, jac, r = self._linearized(self._settle(x0))  # (B, K, 3), (B, K, 3 xyz, 3 d), (B, K)
        c, v, R = (float64_array(t) for t in (self.spheres.centers, self.spheres.velocities, self.spheres.radii))
        if c.ndim == 2:
            c, v, R = c[None], v[None], R[None]
        if c.shape[0] not in (1, B):
            raise ValueError(f"SafetyFilter: the spheres hold {c.shape[0]} environments' obstacles (centers "
                             f"{tuple(self.spheres.centers.shape)}), the command has B={B}")
        # per pair: n_kj the unit vector from the sphere one step later to the point, A = n_kj^T J_k,
        # b = (1 - gamma) h_now + gap - ||p_k - c_j - v_j dt|| (one compiled loop: radp_guide._kernels)
        A, b = barrier_rows(p0, jac, r, c, v, R, float(self.spheres.dt), self.margin, self.gamma, self.min_gain,
                            _FREE)
        return A, b, d

    def _now(self, B: int, dtype) -> np.ndarray:
        """The end-effector now as (B, 3) metres in NumPy ``dtype`` (read-only); ``ValueError`` if it was never set."""
        c = self._current
        if c is None:
            raise ValueError("SafetyFilter.current (the end-effector now, (B, 3) m) was never set")
        if c.ndim == 2 and c.shape[0] not in (1, B):
            raise ValueError(f"SafetyFilter.current holds {c.shape[0]} end-effectors ((B, 3) m), the command has "
                             f"B={B}")
        return np.broadcast_to(c.astype(dtype, copy=False), (B, 3))

    def _settle(self, x0: np.ndarray) -> np.ndarray:
        """The ``settle`` slot as (B, 3) float64 metres (``x0`` where it was never set or holds other rows)."""
        s = self._settle_at
        if s is None or (s.ndim == 2 and s.shape[0] not in (1, x0.shape[0])):
            return x0
        return np.broadcast_to(s.astype(np.float64), x0.shape).copy()

    def reset(self) -> None:
        """Forget the previous displacement (``smoothing``) and the ``settle`` point: the next call starts a new
        episode."""
        self._prev_d = None
        self._settle_at = None

    def __call__(self, command: torch.Tensor) -> torch.Tensor:
        """(B, 3) commanded end-effector targets (m) -> (B, 3) the nearest safe ones (unchanged where safe and
        ``smoothing`` is 0: then ``command`` itself is returned)."""
        if not torch.is_tensor(command):
            raise ValueError(f"command must be a tensor of shape (B, 3) in metres, got {type(command).__name__} "
                             "(filter_array takes NumPy arrays)")
        out = self.filter_array(_command(command))
        return command if out is None else torch.from_numpy(out).to(command.dtype)

    def filter_array(self, command: np.ndarray) -> np.ndarray | None:
        """:meth:`__call__` on NumPy: (B, 3) commanded targets (m, float32 or float64) -> the filtered ones in the
        same dtype, or None where every row passed untouched (``smoothing`` 0 only: a smoothed command always
        changes). The control loop's per-tick call: no torch op."""
        a = _command(command)
        if self.smoothing == 0:
            return self._filter(a)
        x0, prev = self._now(a.shape[0], a.dtype), self._prev_d
        if prev is not None and prev.shape == a.shape:
            a = x0 + (1 - self.smoothing) * (a - x0) + self.smoothing * prev.astype(a.dtype)
            a = a.astype(command.dtype, copy=False)
        out = self._filter(a)
        out = a.copy() if out is None else out
        self._prev_d = out - x0
        return out

    def _filter(self, command: np.ndarray) -> np.ndarray | None:
        """The filtered commands (B, 3) m in ``command``'s dtype, or None where none changed."""
        A, b, d_cmd = self._barriers(command.astype(np.float64))
        unsafe = violated(A, b, d_cmd)
        self._changed = unsafe
        if not unsafe.any():
            return None
        A, b, d_cmd = A[unsafe], b[unsafe], d_cmd[unsafe]
        d, solved = self._exact(A, b, d_cmd)
        if not solved.all():  # no displacement meets every barrier: the least-violating compromise
            d[~solved] = self._compromise(A[~solved], b[~solved], d_cmd[~solved])
        worst = (b - np.einsum("bci,bi->bc", A, d)).max(-1)
        self.filtered += int(unsafe.sum())
        self.infeasible += int((worst > 1e-3).sum())
        out = command.copy()
        out[unsafe] = (self._now(command.shape[0], np.float64)[unsafe] + d).astype(command.dtype)
        return out

    def _exact(self, A: np.ndarray, b: np.ndarray, d_cmd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The exact projection per row (Goldfarb-Idnani, ``quadprog``): d (n, 3) m and solved (n,) bool (False
        where the barriers and the box admit no displacement; d is ``d_cmd`` there). A (n, C, 3), b (n, C) m."""
        d, solved = d_cmd.copy(), np.zeros(len(d_cmd), dtype=bool)
        s, eye = self.max_step, np.eye(3)
        live = self._can_bind(A, b)
        for i in range(len(d)):
            C, lo = A[i, live[i]], b[i, live[i]]
            if s is not None:  # -s <= d <= s per axis
                C, lo = np.concatenate([C, eye, -eye]), np.concatenate([lo, np.full(6, -s)])
            try:
                d[i] = quadprog.solve_qp(eye, d_cmd[i], np.ascontiguousarray(C.T), lo)[0]
            except ValueError:  # "constraints are inconsistent": no feasible displacement
                continue
            solved[i] = True
        return d, solved

    def _can_bind(self, A: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(n, C) bool: the barrier rows some displacement inside the box could break (a dropped barrier, A = 0,
        never can; nor can a far one, ``b <= -||A||_1 max_step``)."""
        gain = np.abs(A).sum(-1)
        return (gain > 0) & (b > -gain * self.max_step) if self.max_step is not None else gain > 0

    def _compromise(self, A: np.ndarray, b: np.ndarray, d_cmd: np.ndarray) -> np.ndarray:
        """The least-violating displacement (n, 3) m where no displacement meets every barrier: the penalty form's
        minimiser (:meth:`_project`), first without the rows no displacement in the box can break (far points,
        dropped barriers), then, if the compromise breaks one of those, with every row."""
        if self.max_step is not None:
            near = self._can_bind(A, b).any(0)
            d = self._project(A[:, near], b[:, near], d_cmd)
            if not ((A[:, ~near] @ d[..., None])[..., 0] < b[:, ~near]).any():
                return d
        return self._project(A, b, d_cmd)

    def _penalty(self, A: np.ndarray, b: np.ndarray, d_cmd: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, ...]:
        """The exact-penalty objective at d (n, 3): its value (n,), gradient (n, 3), the barrier rows' violations
        (n, C) and the box's (n, 3) (positive where violated)."""
        viol = np.maximum(b - (A @ d[..., None])[..., 0], 0.0)
        s = self.max_step
        over = np.zeros_like(d) if s is None else np.maximum(np.abs(d) - s, 0.0) * np.sign(d)
        value = ((d - d_cmd) ** 2).sum(-1) + self.rho * ((viol ** 2).sum(-1) + (over ** 2).sum(-1))
        grad = 2 * (d - d_cmd) - 2 * self.rho * (np.swapaxes(A, 1, 2) @ viol[..., None])[..., 0] + 2 * self.rho * over
        return value, grad, viol, over

    def _project(self, A: np.ndarray, b: np.ndarray, d_cmd: np.ndarray) -> np.ndarray:
        """Damped semismooth Newton on ``||d - d_cmd||^2 + rho (||relu(b - A d)||^2 + box violations^2)``: (n, 3).

        The objective is convex and continuously differentiable (squared hinges), so each Newton step (the
        minimiser of the quadratic model on the current active set) is taken with Armijo backtracking: without it the
        active set can cycle between two non-optimal points (seen on the reach scenes: a 3 cm barrier violation
        returned where a command violating nothing exists). Stops when the step is below 1e-12 m."""
        eye = np.eye(3)
        s, rho = self.max_step, self.rho
        d = d_cmd.copy()
        At = np.ascontiguousarray(A.transpose(0, 2, 1))  # NumPy's matmul takes its slow loop on a strided view
        value, grad, viol, over = self._penalty(A, b, d_cmd, d)
        for _ in range(self.iters):
            act = viol > 0  # (n, C)
            box = (over != 0).astype(A.dtype)
            Aa = A * act[..., None]
            lhs = eye + rho * (At @ Aa) + rho * box[..., None] * eye
            bound = np.where(over > 0, s or 0.0, np.where(over < 0, -(s or 0.0), 0.0))
            rhs = d_cmd + rho * (At @ (b * act)[..., None])[..., 0] + rho * box * bound
            step = np.linalg.solve(lhs, rhs[..., None])[..., 0] - d
            if np.abs(step).max() < 1e-12:
                break
            t = np.ones(len(d))
            slope = (grad * step).sum(-1)
            for _ in range(30):  # Armijo: halve where the objective did not drop enough
                cand = d + t[:, None] * step
                v, g, vi, ov = self._penalty(A, b, d_cmd, cand)
                bad = v > value + 1e-4 * t * slope + 1e-18
                if not bad.any():
                    break
                t = np.where(bad, 0.5 * t, t)
            d, value, grad, viol, over = cand, v, g, vi, ov
        return d
