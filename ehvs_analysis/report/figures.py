"""The report's figure idiom: matplotlib figures on the Agg canvas (no pyplot, no global
backend switch), saved as PNG without time or software stamps, atomically, in the
package's colours (`COLORS`)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..io.atomic import atomic_output
from ..palette import CONTROLLER_COLORS, ESTIMATOR_COLORS, REFERENCE_COLOR, TRUE_COLOR

__all__ = ["COLORS", "DPI", "PNG_METADATA", "log_axis", "new_figure", "save_png"]

COLORS = {**CONTROLLER_COLORS, **ESTIMATOR_COLORS, "reference": REFERENCE_COLOR, "true": TRUE_COLOR}
"""The package's colour table (`ehvs_analysis.palette`) with the figures' two black lines."""

PNG_METADATA = {"Software": None}
"""PNG text chunks: none, so a figure's bytes depend only on what is drawn."""

DPI = 110
"""Resolution of every figure of the report."""


def new_figure(nrows: int = 1, ncols: int = 1, *, figsize: tuple[float, float],
               layout: str | None = None, **subplots: Any) -> tuple[Figure, Any]:
    """A figure and its axes (``Figure.subplots(nrows, ncols, **subplots)``) on an Agg canvas."""
    fig = Figure(figsize=figsize, layout=layout)
    FigureCanvasAgg(fig)
    return fig, fig.subplots(nrows, ncols, **subplots)


def save_png(fig: Figure, path: str | os.PathLike[str]) -> Path:
    """Write ``fig`` to ``path`` as PNG (a unique temporary renamed when whole); return the path."""
    path = Path(path)
    with atomic_output(path) as f:
        fig.savefig(f, format="png", dpi=DPI, metadata=PNG_METADATA)
    return path


def log_axis(ax: Any, which: str, values: Any) -> None:
    """Axis ``which`` ("x" or "y") of ``ax`` on a log scale labelled in plain numbers: ticks
    at 1, 2 and 5 per decade, or at each decade where ``values`` span more than 2.5 decades."""
    import math

    from matplotlib.ticker import FormatStrFormatter, LogLocator, NullFormatter

    (ax.set_xscale if which == "x" else ax.set_yscale)("log")
    axis = ax.xaxis if which == "x" else ax.yaxis
    vals = [v for v in values if v is not None and v > 0 and math.isfinite(v)]
    wide = bool(vals) and math.log10(max(vals) / min(vals)) > 2.5
    axis.set_major_locator(LogLocator(base=10.0, subs=(1.0,) if wide else (1.0, 2.0, 5.0)))
    axis.set_major_formatter(FormatStrFormatter("%g"))
    axis.set_minor_formatter(NullFormatter())
