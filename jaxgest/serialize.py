"""Frozen dataclasses to and from JSON records (run.json): one helper for every config, nested ones included.

``from_dict(ResTCNConfig, record["model_config"])`` turns lists back into tuples (also nested, as
``units``), builds nested dataclass fields from their dicts, gives fields that an older record
lacks their defaults, and refuses fields this version does not know (a newer jaxgest wrote it).
``jsonable`` writes a float32 value as the shortest decimal that reads back as the same float32
(``1e-4``, not ``9.999999747378752e-05``), so run.json, metrics.jsonl and results.json read as typed.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from typing import Any, TypeVar

import numpy as np

from jaxgest.errors import UserError

C = TypeVar("C")


class RecordError(UserError):
    """A record (run.json section) that does not describe the dataclass it should."""


def short_float(x: float) -> float:
    """A float that is exactly a float32 (with a fraction) as the shortest decimal reading back as it: 1e-4.

    Such a value came from float32 (a device array, a float32 weight): its float64 digits past the
    float32 precision are noise. Any other float (0.1 as typed, an integer, inf, nan) stays as it is.
    """
    if math.isfinite(x) and not x.is_integer() and float(np.float32(x)) == x:
        return float(str(np.float32(x)))
    return x


def _short_floats(tree: Any) -> Any:
    if isinstance(tree, float):
        return short_float(tree)
    if isinstance(tree, list):
        return [_short_floats(v) for v in tree]
    if isinstance(tree, dict):
        return {k: _short_floats(v) for k, v in tree.items()}
    return tree


def jsonable(tree: Any) -> Any:
    """``tree`` as plain JSON values (arrays as lists, dataclasses as dicts, anything else as its str; float32 values
    as their shortest decimal, ``short_float``)."""
    if dataclasses.is_dataclass(tree) and not isinstance(tree, type):
        tree = dataclasses.asdict(tree)
    return _short_floats(json.loads(json.dumps(tree, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))))


def _convert(hint: Any, value: Any) -> Any:
    """``value`` (JSON) as the annotated type ``hint``: tuples (nested), dataclasses, optionals."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(hint) if a is not type(None)]
        return value if value is None or len(options) != 1 else _convert(options[0], value)
    if dataclasses.is_dataclass(hint) and isinstance(value, dict):
        return from_dict(hint, value)
    if origin is tuple and isinstance(value, (list, tuple)):
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v) for v in value)
        if args and len(args) == len(value):
            return tuple(_convert(a, v) for a, v in zip(args, value))
        return tuple(value)
    return value


def from_dict(cls: type[C], record: dict[str, Any], *, what: str | None = None) -> C:
    """``cls(**record)`` with JSON lists turned back into tuples and nested dataclasses rebuilt."""
    if not isinstance(record, dict):
        raise RecordError(f"{what or cls.__name__}: expected an object, got {type(record).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(record) - fields)
    if unknown:
        raise RecordError(f"{what or cls.__name__}: unknown fields {unknown} (written by a newer jaxgest?)")
    return cls(**{k: _convert(hints[k], v) for k, v in record.items()})
