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
import re
from collections.abc import Callable, Iterable

import torch

from radp_guide._checks import as_data

__all__ = ["Term", "Sum", "Scaled", "Through", "Weight"]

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
        """traj (B, H, D) environment units -> (B, H) costs; ``levels`` (B, H) feeds callable weights."""
        self._check(traj)
        return self._cost(traj)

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
            weight = as_data(weight if torch.is_tensor(weight) else torch.tensor(weight, dtype=torch.float64),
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

    def weighted_leaves(self, traj, levels=None):
        return [(k, self._w(v, levels) * v) for k, v in self.term.weighted_leaves(traj, levels)]

    def leaves(self):
        return self.term.leaves()

    def __repr__(self) -> str:
        w = "fn" if callable(self.weight) else (f"{float(self.weight):g}" if self.weight.numel() == 1 else "tensor")
        return f"{w} * {self.term!r}"


def _mul_weights(a, b):
    def t(w):
        return w if torch.is_tensor(w) else torch.tensor(w, dtype=torch.float64)

    return as_data(t(a), "weight") * as_data(t(b), "weight")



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
