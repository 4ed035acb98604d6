"""Validation of term parameters and data: one helper per kind of value, each naming the argument and units.

Every term validates its constructor parameters with these, so the same bad value gets the same error whichever
term it is given to: ``number`` (finite real, optionally bounded), ``positive`` (> 0), ``nonnegative`` (>= 0),
``integer`` and ``as_data`` (a finite tensor). :func:`check_fields` checks every field of a config dataclass against
its annotation (:func:`typed`), the first line of every config's ``__post_init__`` in the three packages.
"""

from __future__ import annotations

import math
import numbers

import numpy as np
import torch

__all__ = ["as_data", "as_point", "number", "positive", "nonnegative", "integer", "typed", "check_fields"]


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
    if not _all_finite(t):
        raise ValueError(f"{name} contains NaN or inf: {t}")
    return t


_HOST = (torch.float32, torch.float64)


def host_array(t: torch.Tensor):
    """A NumPy view of a plain CPU float32/float64 tensor, else None (a check on a few numbers costs a few
    microseconds in NumPy, against two torch dispatches of several each: a control tick makes dozens)."""
    if t.dtype in _HOST and t.device.type == "cpu" and not t.requires_grad and not torch.compiler.is_compiling():
        return t.numpy()
    return None


def float64_array(t: torch.Tensor) -> np.ndarray:
    """A tensor's values as a float64 NumPy array, a copy (a plain CPU tensor without torch dispatches)."""
    a = host_array(t)
    return (t.detach().cpu().numpy() if a is None else a).astype(np.float64)


def _all_finite(t: torch.Tensor) -> bool:
    a = host_array(t)
    return bool(torch.isfinite(t).all()) if a is None else bool(np.isfinite(a).all())


def as_point(value, name: str) -> torch.Tensor:
    """:func:`as_data` of a point slot: shape (3,) or (B, 3) metres, else ``ValueError`` naming ``name``."""
    v = as_data(value, name)
    if v.shape[-1:] != (3,) or v.ndim not in (1, 2):
        raise ValueError(f"{name} must have shape (3,) or (B, 3) in metres, got {tuple(v.shape)}")
    return v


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


def _type_name(tp) -> str:
    import types
    import typing

    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return " | ".join(_type_name(a) for a in typing.get_args(tp))
    if origin is typing.Literal:
        return " | ".join(repr(a) for a in typing.get_args(tp))
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


#: the scalar field types: the Python types a value may have (a bool is never an int or a float), and their name
_SCALARS = {bool: (bool, "true or false"), int: (numbers.Integral, "an integer"), float: (numbers.Real, "a number"),
            str: (str, "a string")}


def typed(value, tp, where: str, *, json: bool = False, nested=None):
    """``value`` checked against the annotation ``tp`` (and converted: enums from their values, paths from strings,
    tuples from sequences, ints to float for a float field); ``ValueError`` naming ``where`` otherwise.

    The one type check of every config field, from Python (``json=False``: tuples from lists or tuples, enums from
    members or values, NaN refused, inf left to the field's own range check) or from a parsed JSON file
    (``json=True``: arrays only from lists, every number finite). ``bool`` is never an int or a float, and a string
    is never a number. ``nested(value, tp, where)`` builds a nested config dataclass (from Python: an instance of
    ``tp`` is taken as it is). Annotations it does not know (callables, arrays, ``Any``) are not checked.
    """
    import dataclasses
    import enum
    import types
    import typing
    from pathlib import Path

    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if nested is not None:
            return nested(value, tp, where)
        if not isinstance(value, tp):
            raise ValueError(f"{where} must be a {tp.__name__}, got {value!r} ({type(value).__name__})")
        return value
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        if isinstance(value, tp) and not json:
            return value
        try:
            return tp(value)
        except ValueError:
            raise ValueError(f"{where} must be one of {[e.value for e in tp]}, got {value!r}") from None
    if origin is typing.Literal:
        choices = typing.get_args(tp)
        if value not in choices or isinstance(value, bool) != any(isinstance(a, bool) for a in choices):
            raise ValueError(f"{where} must be one of {list(choices)}, got {value!r}")
        return value
    if tp is Path:
        if not isinstance(value, str) and (json or not isinstance(value, Path)):
            raise ValueError(f"{where} must be a path string, got {value!r} ({type(value).__name__})")
        return Path(value)
    scalar = _SCALARS.get(tp)
    if scalar is not None:
        kinds, what = scalar
        if isinstance(value, bool) != (tp is bool) or not isinstance(value, kinds):
            raise ValueError(f"{where} must be {what}, got {value!r} ({type(value).__name__})")
        if tp is float and (math.isnan(value) or (json and not math.isfinite(value))):
            raise ValueError(f"{where} must be {'finite' if json else 'a number, not NaN'}, got {value!r}")
        return tp(value)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list if json else (list, tuple)):
            raise ValueError(f"{where} must be {'an array' if json else 'a tuple'}, got {value!r} "
                             f"({type(value).__name__})")
        if len(args) == 2 and args[1] is Ellipsis:
            args = (args[0],) * len(value)
        elif len(value) != len(args):
            raise ValueError(f"{where} must have {len(args)} entries, got {len(value)}")
        return tuple(typed(v, a, f"{where}[{i}]", json=json, nested=nested)
                     for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if origin in (typing.Union, types.UnionType):
        errors = []
        for a in typing.get_args(tp):
            if a is type(None):
                if value is None:
                    return None
                continue
            try:
                return typed(value, a, where, json=json, nested=nested)
            except ValueError as e:
                errors.append(str(e))
        if len(errors) == 1:
            raise ValueError(errors[0])
        raise ValueError(f"{where} must be of type {_type_name(tp)}, got {value!r}")
    if json:
        raise TypeError(f"config files cannot hold fields of type {_type_name(tp)} ({where})")  # a radp bug
    return value


def check_fields(config) -> None:
    """Check (and convert, see :func:`typed`) every field of the config dataclass ``config`` in place against its
    annotation; ``ValueError`` naming ``ClassName.field``. Each config's ``__post_init__`` calls it first."""
    import dataclasses
    import typing

    cls = type(config)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        value = typed(getattr(config, f.name), hints[f.name], f"{cls.__name__}.{f.name}")
        object.__setattr__(config, f.name, value)  # frozen configs too
