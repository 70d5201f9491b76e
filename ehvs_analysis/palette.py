"""One colour table for every figure of the report and every series in Rerun.

Hex strings (matplotlib's tab10 hues); `rgb` converts one for Rerun. A run is drawn in its
controller's colour wherever it appears, and an estimator in its own.
"""

from __future__ import annotations

__all__ = ["CONTROLLER_COLORS", "ESTIMATOR_COLORS", "REFERENCE_COLOR", "TRUE_COLOR", "rgb"]

CONTROLLER_COLORS: dict[str, str] = {
    "pid": "#d62728",
    "dsc": "#1f77b4",
    "adaptive-dsc": "#2ca02c",
    "kf-dsc": "#9467bd",
}
"""Each controller's colour."""

ESTIMATOR_COLORS: dict[str, str] = {
    "kf": "#ff7f0e",
    "ekf": "#c49c94",  # tab10's brown lightened: it must also show on Rerun's dark background
    "ukf": "#e377c2",
    "adaptive-law": CONTROLLER_COLORS["adaptive-dsc"],
    "kf-dsc-loop": CONTROLLER_COLORS["kf-dsc"],
}
"""Each torque estimator's colour (the in-loop ones take their controller's)."""

REFERENCE_COLOR = "#000000"
"""The speed reference in the report's figures (Rerun draws it mid-grey, for its dark theme)."""

TRUE_COLOR = "#000000"
"""The true load torque in the report's figures."""


def rgb(hex_color: str) -> tuple[int, int, int]:
    """"#rrggbb" as an (r, g, b) tuple of 0-255 integers."""
    return tuple(int(hex_color[i:i + 2], 16) for i in (1, 3, 5))  # type: ignore[return-value]
