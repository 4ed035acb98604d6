"""The algebra of guidance costs: :class:`Term`, :class:`Sum`, :class:`Scaled`, :class:`Through`.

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
none has), checking shapes.

A new term is a subclass of :class:`Term` that sets ``dim`` and ``slots``, implements ``_cost(traj (B, H, D))
-> (B, H)`` and, if it has slots, ``_set(key, value)`` (see docs/guidance.md).
"""

from __future__ import annotations

import copy
import numbers
import re
from collections.abc import Callable, Iterable

import torch

from radp_guide._checks import as_data, integer, positive

__all__ = ["Term", "Sum", "Scaled", "Through", "Tiled", "Weight"]

Weight = float | torch.Tensor | Callable[[torch.Tensor], torch.Tensor]


def _snake(name: str) -> str:
    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower()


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
        """traj (B, H, D) environment units -> (B, H) costs; ``levels`` (B, H) feeds callable weights.

        Raises ``ValueError`` naming this term when its data does not fit ``traj`` (e.g. data for 3 environments
        and a trajectory batch of 1), instead of a broadcast cost or a bare torch size error.
        """
        self._check(traj)
        try:
            cost = self._cost(traj)
        except RuntimeError as e:
            raise ValueError(f"{self.name}: cannot evaluate on traj of shape {tuple(traj.shape)} with its data "
                             f"{self._data_shapes()}: {e}") from e
        if tuple(cost.shape) != tuple(traj.shape[:2]):
            raise ValueError(f"{self.name}: costs have shape {tuple(cost.shape)}, expected (B, H) = "
                             f"{tuple(traj.shape[:2])}: its data {self._data_shapes()} is given for another number "
                             "of environments than the trajectory batch")
        return cost

    def _slot_values(self) -> dict:
        """{slot: current value} (what :meth:`_data_shapes` reports)."""
        return {k: getattr(self, k, None) for k in self.slots}

    def _data_shapes(self) -> dict[str, tuple]:
        return {k: tuple(v.shape) for k, v in self._slot_values().items() if torch.is_tensor(v)}

    def __call__(self, traj: torch.Tensor, levels: torch.Tensor | None = None) -> torch.Tensor:
        """traj (B, H, D) -> (B,) total cost."""
        return self.per_step(traj, levels).sum(-1)

    def breakdown(self, traj: torch.Tensor, levels: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """{leaf name: (B,) weighted cost} for every leaf term; the values sum to ``self(traj)``.

        The keys are the leaves' names in order (a repeated name gets ``_1``, ``_2``, ...), whatever the nesting
        of sums, weights and :meth:`through` maps: ``((a + b).through(f) + c).breakdown`` and
        ``(a.through(f) + b.through(f) + c).breakdown`` have the same keys.
        """
        out: dict[str, torch.Tensor] = {}
        for name, cost in self.weighted_leaves(traj, levels):
            key, i = name, 1
            while key in out:
                key, i = f"{name}_{i}", i + 1
            out[key] = cost.sum(-1)
        return out

    def weighted_leaves(self, traj: torch.Tensor, levels: torch.Tensor | None = None) -> list[tuple[str, torch.Tensor]]:
        """[(leaf name, (B, H) per-step cost with every enclosing weight applied)], in leaf order."""
        return [(self.name, self.per_step(traj, levels))]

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
        return Scaled(self, 1.0 / positive(value, "divisor of a term", "dimensionless"))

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

        All or nothing: the values a term receives are validated together (``centers`` (2, 3) with ``radii`` (2,)
        may change the number of obstacles, or of environments, in one call), and if any term rejects its values
        every term is restored as it was. Raises ``ValueError`` for a slot no term has, or data whose shape does
        not fit (printing the shapes).
        """
        leaves = list({id(leaf): leaf for leaf in self.leaves()}.values())
        have = {s for leaf in leaves for s in leaf.slots}
        missing = set(data) - have
        if missing:
            raise ValueError(f"no term has slot(s) {sorted(missing)}; available slots: {sorted(have)}")
        restores = [leaf._snapshot() for leaf in leaves]
        try:
            for leaf in leaves:
                mine = {k: data[k] for k in leaf.slots if k in data}  # in the order of the leaf's slots
                if mine:
                    leaf._set_many(mine)
        except BaseException:
            for restore in restores:
                restore()
            raise
        return self

    def _set_many(self, values: dict) -> None:
        """Set several slots at once (override to validate them together); default: :meth:`_set` each."""
        for k, v in values.items():
            self._set(k, v)

    def _set(self, key: str, value) -> None:  # pragma: no cover - overridden where slots exist
        raise ValueError(f"{self.name} has no slot {key!r}")

    def _snapshot(self) -> Callable[[], None]:
        """A function that restores this term's data as it is now (used by :meth:`update` on failure)."""
        saved = dict(self.__dict__)

        def restore() -> None:
            self.__dict__.clear()
            self.__dict__.update(saved)

        return restore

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

    def weighted_leaves(self, traj, levels=None):
        self._check(traj)
        return [leaf for t in self.terms for leaf in t.weighted_leaves(traj, levels)]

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
            weight = _check_weight(weight if torch.is_tensor(weight) else _weight_tensor(weight), self.name)
        self.term, self.weight, self.dim = term, weight, term.dim

    def _w(self, like: torch.Tensor, levels: torch.Tensor | None) -> torch.Tensor:
        if callable(self.weight):
            if levels is None:
                raise ValueError(f"{self.name}: this weight is a function of the noise levels; pass levels (B, H)")
            w = torch.as_tensor(self.weight(levels), dtype=like.dtype)
            if not torch.compiler.is_compiling():  # traced: a data-dependent check would break the graph
                w = _check_weight(w, self.name)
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

    def weighted_leaves(self, traj, levels=None):
        return [(k, self._w(v, levels) * v) for k, v in self.term.weighted_leaves(traj, levels)]

    def leaves(self):
        return self.term.leaves()

    def __repr__(self) -> str:
        w = "fn" if callable(self.weight) else (f"{float(self.weight):g}" if self.weight.numel() == 1 else "tensor")
        return f"{w} * {self.term!r}"


def _weight_tensor(w) -> torch.Tensor:
    if isinstance(w, bool) or not isinstance(w, numbers.Real):
        raise ValueError(f"a weight must be a number, a tensor or a function of the levels, got {type(w).__name__}")
    return torch.tensor(float(w), dtype=torch.float64)


def _check_weight(w: torch.Tensor, name: str) -> torch.Tensor:
    """A weight tensor: finite and >= 0 (a negative weight would turn a cost to minimise into a reward)."""
    w = as_data(w, f"weight of {name}", like=w if w.is_floating_point() else None)
    if (w < 0).any():
        raise ValueError(f"weight of {name} must be >= 0 (a term is a cost to minimise; a negative weight makes "
                         f"it a reward and guidance would never apply), got {w.min().item():g}")
    return w


def _mul_weights(a, b):
    def t(w):
        return w if torch.is_tensor(w) else _weight_tensor(w)

    return t(a) * t(b)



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

    def weighted_leaves(self, traj, levels=None):
        self._check(traj)
        return self.term.weighted_leaves(self.mapping(traj), levels)

    def leaves(self):
        return self.term.leaves()


class Tiled(Term):
    """``term`` on a batch of ``n`` candidate trajectories per environment: traj (B * n, H, D), candidate j of
    environment b at row ``b * n + j``; each candidate slice (B, H, D) is charged by ``term`` with the data of
    its environment (a sampler that keeps several plans per environment wraps its guide in this)."""

    def __init__(self, term: Term, n: int, name: str | None = None):
        if not isinstance(term, Term):
            raise ValueError(f"Tiled needs a Term, got {type(term).__name__}")
        super().__init__(name or term.name)
        self.term, self.n, self.dim = term, integer(n, "n"), term.dim

    def _slices(self, traj, levels):
        if traj.shape[0] % self.n:
            raise ValueError(f"{self.name}: traj batch {traj.shape[0]} is not a multiple of n={self.n} candidates")
        B = traj.shape[0] // self.n
        x = traj.view(B, self.n, *traj.shape[1:])
        lv = None if levels is None else levels.view(B, self.n, *levels.shape[1:])
        return B, [(x[:, j], None if lv is None else lv[:, j]) for j in range(self.n)]

    def per_step(self, traj, levels=None):
        self._check(traj)
        B, parts = self._slices(traj, levels)
        return torch.stack([self.term.per_step(x, lv) for x, lv in parts], dim=1).reshape(B * self.n, -1)

    def weighted_leaves(self, traj, levels=None):
        self._check(traj)
        B, parts = self._slices(traj, levels)
        per = [self.term.weighted_leaves(x, lv) for x, lv in parts]  # n lists of (name, (B, H))
        return [(name, torch.stack([p[i][1] for p in per], dim=1).reshape(B * self.n, -1))
                for i, (name, _) in enumerate(per[0])]

    def leaves(self):
        return self.term.leaves()
