"""JSON and back: `json_safe` makes values JSON-ready (NaN and infinities as None, numpy
floats as floats); `from_json` rebuilds a typed result (a frozen dataclass) from that form."""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

import numpy as np

from ..fields import field_types

__all__ = ["from_json", "json_safe"]

T = TypeVar("T")


def json_safe(obj: Any) -> Any:
    """``obj`` with every non-finite float replaced by None, recursively through dicts,
    lists and tuples (tuples become lists); numpy floats become Python floats."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    return obj


def from_json(cls: type[T], data: Mapping[str, Any]) -> T:
    """The frozen dataclass ``cls`` rebuilt from its JSON form (`json_safe` of its
    ``asdict``): nested dataclasses, lists and tuples by the field annotations, None in a
    float field as NaN. Keys that are not fields are ignored; a missing field takes its
    default."""
    hints = field_types(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if f.name in data:
            kwargs[f.name] = _typed(hints[f.name], data[f.name])
    return cls(**kwargs)


def _typed(hint: Any, value: Any) -> Any:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        hint = next(a for a in args if a is not type(None))
        origin, args = typing.get_origin(hint), typing.get_args(hint)
    if dataclasses.is_dataclass(hint) and isinstance(value, Mapping):
        return from_json(hint, value)
    if origin in (list, tuple) and isinstance(value, list | tuple):
        item = args[0] if args else Any
        seq = [_typed(item, v) for v in value]
        return tuple(seq) if origin is tuple else seq
    if origin is dict and isinstance(value, Mapping):
        return {k: _typed(args[1], v) for k, v in value.items()}
    if hint is float:
        return math.nan if value is None else float(value)
    return value
