"""The resolved field types of a dataclass, for every module that reads values into one
(the ``--set`` parser, the JSON reader); it imports nothing of the package."""

from __future__ import annotations

import functools
from typing import Any, get_type_hints

__all__ = ["field_types"]


@functools.cache
def field_types(cls: type) -> dict[str, Any]:
    """The resolved type hints of a dataclass's fields, once per class (resolving the string
    annotations compiles each of them: it was most of the cost of a ``--set``)."""
    return get_type_hints(cls)
