"""The one number formatter and Markdown table of the package."""

import math

import numpy as np
import pytest

from ehvs_analysis.tables import MISSING, format_number, markdown_table


@pytest.mark.parametrize(("x", "spec", "text"), [
    (1.23456, ".3g", "1.23"),
    (-0.0, ".4f", "0.0000"),
    (-1e-9, ".4f", "0.0000"),      # rounds to zero: no sign left
    (-0.00051, ".3f", "-0.001"),   # a real negative keeps it
    (-0.0, ".2e", "0.00e+00"),
    (-0.0, ".1f", "0.0"),
    (-1e-9, "+.3f", "+0.000"),
    (-1e-9, "8.4f", "  0.0000"),  # the width kept: columns stay aligned
    (-1e-9, "+9.4f", "  +0.0000"),
    (-0.5, "+.3f", "-0.500"),
    (np.float32(2.5), ".2f", "2.50"),
    (3, "d", "3"),
    (True, ".3g", "yes"),
    ("never", ".3g", "never"),
    ("0.5", ".3f", "0.5"),  # text is text, even when it reads as a number
])
def test_format_number(x, spec, text):
    assert format_number(x, spec) == text


@pytest.mark.parametrize("x", [None, math.nan, math.inf, -math.inf, np.nan])
def test_missing_values_are_one_mark(x):
    assert format_number(x) == MISSING
    assert format_number(x, missing="-") == "-"


def test_markdown_table_escapes_the_cell_separator():
    text = markdown_table(["a", "b|c"], [["x|y", 1]])
    assert text.splitlines() == ["| a | b\\|c |", "|---|---|", "| x\\|y | 1 |"]
