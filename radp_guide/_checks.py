"""Validation of term parameters and data: one helper per kind of value, each naming the argument and units.

Every term validates its constructor parameters with these, so the same bad value gets the same error whichever
term it is given to: ``number`` (finite real, optionally bounded), ``positive`` (> 0), ``nonnegative`` (>= 0),
``integer`` and ``as_data`` (a finite tensor).
"""

from __future__ import annotations

import math
import numbers

import torch

__all__ = ["as_data", "number", "positive", "nonnegative", "integer"]


def as_data(value, name: str, like: torch.Tensor | None = None) -> torch.Tensor:
    """A finite tensor from ``value`` (float64 tensors stay float64; else ``like``'s or the default dtype)."""
    if like is not None:
        dtype = like.dtype
    elif torch.is_tensor(value) and value.is_floating_point():
        dtype = value.dtype  # keep float64 data in float64
    else:
        dtype = torch.get_default_dtype()
    try:
        t = torch.as_tensor(value, dtype=dtype)
    except (TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"{name} must be numeric array data, got {type(value).__name__}: {e}") from None
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} contains NaN or inf: {t}")
    return t


def _real(value, name: str, units: str) -> float:
    if torch.is_tensor(value) and value.numel() == 1:
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a number ({units}), got {value!r} ({type(value).__name__})")
    return float(value)


def number(value, name: str, units: str, *, low: float | None = None, strict: bool = False,
           allow_inf: bool = False) -> float:
    """``float(value)`` if it is a real number, finite (unless ``allow_inf``: +inf only), and ``>= low``
    (``> low`` with ``strict``); else ``ValueError`` naming ``name`` and its ``units``."""
    v = _real(value, name, units)
    finite = math.isfinite(v) or (allow_inf and v == math.inf)
    bounded = low is None or (v > low if strict else v >= low)
    if not (finite and bounded):
        bound = "" if low is None else f" {'>' if strict else '>='} {low:g}"
        raise ValueError(f"{name} must be a finite number{bound} ({units}), got {value}")
    return v


def positive(value, name: str, units: str, *, allow_inf: bool = False) -> float:
    """:func:`number` > 0."""
    return number(value, name, units, low=0.0, strict=True, allow_inf=allow_inf)


def nonnegative(value, name: str, units: str) -> float:
    """:func:`number` >= 0."""
    return number(value, name, units, low=0.0)


def integer(value, name: str, *, low: int = 1) -> int:
    """``int(value)`` for an integer >= ``low`` (bools and floats are rejected)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)
