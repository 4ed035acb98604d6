"""One strict schema for every config file radp reads: a config dataclass <-> a JSON object.

:func:`from_json_object` builds a config dataclass from a parsed JSON object and accepts only an exact match:

- every field present (a missing key is an error, never the default: a checkpoint saved as epsilon-prediction
  must not load as x0 because the key went missing);
- no unknown key;
- each value of the field's annotated type, with JSON's types taken literally: ``bool`` only from ``true`` /
  ``false`` (the string ``"false"`` is an error, not truthy), ``int`` only from integers (not ``true``, not
  ``3.0``), ``float`` from finite integers or floats, ``str`` from strings, ``tuple[T, ...]`` from arrays of ``T``;
- nested config dataclasses from objects (``null`` for an optional one: that component is off), enums and
  ``Literal`` fields from their values, paths from strings;
- then the dataclass's own ``__post_init__`` validation.

With ``base`` (an instance of the config), a missing key keeps ``base``'s value instead (a partial config file
over a preset); nested objects merge the same way, over ``base``'s nested config or, where that is None, over the
nested class's defaults.

Every failure is a ``ValueError`` that names the file, the section and the key. :func:`to_json_object` is the
inverse (tuples become arrays).
"""

from __future__ import annotations

import dataclasses
import enum
import json
import typing
from pathlib import Path
from typing import Any, TypeVar

from radp_guide._checks import typed

__all__ = ["from_json_object", "to_json_object", "read_json_object"]

C = TypeVar("C")


def _check_value(value: Any, tp, where: str, base: Any = None) -> Any:
    """``value`` of a JSON file checked against the field type ``tp`` (:func:`radp_guide._checks.typed` with JSON's
    types; a nested config is read from its object over ``base``)."""

    def nested(v, t, w):
        return from_json_object(t, v, w, base=base if isinstance(base, t) else None, _nested=True)

    return typed(value, tp, where, json=True, nested=nested)


def from_json_object(cls: type[C], data: Any, source: str, section: str | None = None, base: C | None = None,
                     _nested: bool = False) -> C:
    """Build the config dataclass ``cls`` from the JSON value ``data`` (see the module docstring).

    Args:
        cls: a dataclass whose fields are bool, int, float, str, paths, enums, literals, tuples of those, nested
            config dataclasses, or optional ones.
        data: the parsed JSON value (must be an object).
        source: the file it came from (for the messages); section: its key in that file, if nested.
        base: None (every key required) or an instance whose values the missing keys keep.
    """
    where = source if _nested else (f"{source}: {section!r}" if section else source)
    if not isinstance(data, dict):
        raise ValueError(f"{where} must be a JSON object, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = [f.name for f in dataclasses.fields(cls) if f.init]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"{where} has unknown key(s) {unknown}; {cls.__name__} has {fields}")
    if base is None and _nested:
        try:  # a nested config switched on by the file: its missing keys take the class defaults
            base = cls()
        except TypeError:
            base = None
    missing = [k for k in fields if k not in data]
    if missing and base is None:
        raise ValueError(f"{where} is missing key(s) {missing} (no default is assumed for a saved config)")
    kwargs = {k: (_check_value(data[k], hints[k], f"{where}.{k}" if _nested else f"{where} key {k!r}",
                               getattr(base, k, None)) if k in data else getattr(base, k)) for k in fields}
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as e:
        raise ValueError(f"{where}: {e}") from None


def to_json_object(config) -> dict:
    """A config dataclass as a JSON-ready dict (tuples as lists, enums as their values, paths as strings; nested
    configs as objects, None as null)."""

    def plain(v):
        if isinstance(v, enum.Enum):
            return v.value
        if isinstance(v, Path):
            return str(v)
        raise TypeError(f"cannot write {type(v).__name__} to a config")

    return json.loads(json.dumps(dataclasses.asdict(config), default=plain))


def read_json_object(path: str | Path) -> dict:
    """Parse ``path`` as a JSON object; ``ValueError`` naming the file if it is missing, not JSON or not an object."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ValueError(f"{p} does not exist") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{p} is not readable UTF-8 text: {e}") from None
    try:
        raw = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as e:
        raise ValueError(f"{p} is not valid JSON: {e}") from None
    if not isinstance(raw, dict):
        raise ValueError(f"{p} must hold a JSON object, got {type(raw).__name__}")
    return raw
