"""Validation of term parameters and data: one helper per kind of value, each naming the argument and units."""

from __future__ import annotations

import math

import torch

__all__ = ["as_data", "positive"]


def as_data(value, name: str, like: torch.Tensor | None = None) -> torch.Tensor:
    """A finite tensor from ``value`` (float64 tensors stay float64; else ``like``'s or the default dtype)."""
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


def positive(value: float, name: str, units: str) -> float:
    """``float(value)``, raising ``ValueError`` unless it is finite and > 0 (``units`` go into the message)."""
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a finite number > 0 ({units}), got {value}")
    return v
