"""A study's product as JSON and back, written once for every study.

A product is a frozen dataclass. `json_form` turns it into its JSON form: fields in
order, nested dataclasses as objects, tuples as lists, NaN and infinities as None, a
field marked `omit_none` left out when it is None, a field marked `resolution` rounded
to its decimals first. `rounded` is the one rounding rule of ``reports/data``: every
float to 4 significant digits, an error below `ERROR_RESOLUTION` written as 0. `read`
is the way back (`ehvs_analysis.io.json_safe.from_json`). A product whose JSON is a
mapping at the top (``metrics.json``: run path -> metrics) names its one field in
``JSON_ROOT``.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from typing import Any, TypeVar

import numpy as np

from ..io.json_safe import from_json

__all__ = ["ERROR_RESOLUTION", "json_form", "omit_none", "read", "resolution", "rounded"]

T = TypeVar("T")

ERROR_RESOLUTION = 1e-9
"""Smallest error written to the report's data: speed errors (rad/s, %), torque drifts and
spreads below it are round-off, below what the integration resolves (RK4 and Radau agree
to 4e-11 to 2e-7 rad/s; float64 at 40 rad/s resolves 7e-15 rad/s), and are written as 0,
identically on every machine."""

SIGNIFICANT_DIGITS = 4
"""Significant digits of every float in ``reports/data``."""

_ERROR_KEY = re.compile(r"error|drift|late_std|tv_steady")


def omit_none() -> dict[str, Any]:
    """Field metadata: left out of the JSON form when None (``field(metadata=omit_none())``)."""
    return {"omit_none": True}


def resolution(decimals: int, sig: int = SIGNIFICANT_DIGITS) -> dict[str, Any]:
    """Field metadata: rounded to ``decimals`` places, then to ``sig`` significant digits.

    The absolute rounding drops what only round-off makes (a bias of 1e-13 N m on a
    noiseless run is 0.0 on every machine); the relative one keeps the text short.
    """
    return {"resolution": (decimals, sig)}


def _quantized(x: Any, decimals: int, sig: int) -> Any:
    if x is None:
        return None
    y = round(float(x), decimals)
    return 0.0 if y == 0.0 else float(f"{y:.{sig}g}")


def json_form(obj: Any) -> Any:
    """``obj`` (a product, or anything inside one) in its JSON form, before `rounded`."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        root = getattr(type(obj), "JSON_ROOT", None)
        if root is not None:
            return json_form(getattr(obj, root))
        out = {}
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if v is None and f.metadata.get("omit_none"):
                continue
            v = json_form(v)
            if "resolution" in f.metadata:
                v = _quantized(v, *f.metadata["resolution"])
            out[f.name] = v
        return out
    if isinstance(obj, Mapping):
        return {k: json_form(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_form(v) for v in obj]
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    return obj


def rounded(obj: Any, sig: int = SIGNIFICANT_DIGITS, *, floor: float = 0.0) -> Any:
    """Round every float in a JSON-ready structure to ``sig`` significant digits.

    So that another machine's last-bit differences do not change the report's text.
    NaN and inf become None. Under a key naming an error (``*error*``, ``*drift*``,
    ``*late_std*``, ``*tv_steady*``), values below `ERROR_RESOLUTION` in magnitude
    become 0.0 (``floor`` carries that down the tree).
    """
    if isinstance(obj, dict):
        return {str(k): rounded(v, sig, floor=ERROR_RESOLUTION
                                if _ERROR_KEY.search(str(k)) else floor)
                for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [rounded(v, sig, floor=floor) for v in obj]
    if isinstance(obj, bool | int | str) or obj is None:
        return obj
    if isinstance(obj, float | np.floating):
        x = float(obj)
        if not math.isfinite(x):
            return None
        if abs(x) < floor or x == 0.0:
            return 0.0
        return float(f"{x:.{sig}g}")
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.ndarray):
        return rounded(obj.tolist(), sig, floor=floor)
    raise TypeError(f"cannot round {type(obj).__name__}")


def read(cls: type[T], data: Any) -> T:
    """The product ``cls`` rebuilt from its JSON form (the way back of `json_form`)."""
    root = getattr(cls, "JSON_ROOT", None)
    return from_json(cls, {root: data} if root is not None else data)
