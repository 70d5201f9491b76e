"""Numbers and tables as text: one number formatter and one Markdown table for the package.

`format_number` is what every table (the CLI's, the report's) prints for a value: a
missing or non-finite value is an en dash, a negative zero loses its sign, booleans are
yes/no. `markdown_table` escapes the "|" that would end a cell early.
"""

from __future__ import annotations

import math
import numbers
import re
from collections.abc import Sequence
from typing import Any

__all__ = ["MISSING", "format_number", "markdown_table"]

MISSING = "–"
"""What a table shows for a value that is missing, NaN or infinite."""

_NEGATIVE_ZERO = re.compile(r"-(?=0(\.0*)?(e[+-]?\d+)?%?$)")
_WIDTH = re.compile(r"(.?[<>=^])?[+\- ]?0?[1-9]")


def format_number(x: Any, spec: str = ".4g", *, missing: str = MISSING) -> str:
    """``x`` formatted with ``spec`` (e.g. ".3g", ".4f"); None, NaN and infinities give
    ``missing``; True/False give yes/no; "-0.000" is written "0.000" ("+0.000" with a
    "+" spec); text passes through."""
    if x is None:
        return missing
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int | float):
        if isinstance(x, float) and not math.isfinite(x):
            return missing
        # A sign lost keeps its place in a fixed-width spec ("8.4f"), so columns stay aligned.
        keep = "+" if "+" in spec else (" " if _WIDTH.match(spec) else "")
        return _NEGATIVE_ZERO.sub(keep, format(x, spec))
    if isinstance(x, numbers.Real):  # numpy scalars
        return format_number(float(x), spec, missing=missing)
    return str(x)


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub Markdown table; cells are ``str(cell)`` with "|" escaped."""
    def cell(c: Any) -> str:
        return str(c).replace("|", "\\|")

    out = ["| " + " | ".join(cell(h) for h in headers) + " |",
           "|" + "|".join("---" for _ in headers) + "|"]
    out += ["| " + " | ".join(cell(c) for c in row) + " |" for row in rows]
    return "\n".join(out)
