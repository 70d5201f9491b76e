"""Rerun recordings of runs: the recording stream, its sinks, the series, the ready layout.

Every ``import rerun`` of the package is in this module (written against rerun-sdk
0.41; the API changes between releases, which is why ``pyproject.toml`` bounds it).
A `rerun.RecordingStream` is handed in explicitly everywhere; nothing uses the
global ``rr.init`` recording.

Entity paths
------------
A run goes under its prefix ``/{scenario}/{controller}`` (e.g. ``/torque-step/pid``),
all series on the duration timeline ``sim_time`` (nanoseconds, ``round(t_s * 1e9)``):

=========================  ======================  =====  =================================
path under the prefix      run channel             unit   note
=========================  ======================  =====  =================================
``speed/omega``            ``omega_rad_s``         rad/s
``speed/reference``        ``omega_ref_rad_s``     rad/s
``speed/measured``         ``omega_meas_rad_s``    rad/s  in the "measured" tab
``pressure/p_load``        ``p_load_pa``           MPa
``pressure/measured``      ``p_load_meas_pa``      MPa    in the "measured, α1" tab
``pressure/alpha_1``       ``alpha_1``             MPa    desired load pressure; same tab
``valve/area``             ``valve_area_m2``       mm^2
``valve/area_hat``         ``valve_area_hat_m2``   mm^2   controller's reconstruction; tab
``valve/u``                ``u_v``                 V      held valve voltage
``valve/u_cmd``            ``u_cmd_v``             V      before saturation; tab
``torque/true``            ``torque_nm``           N m
``torque/controller``      ``torque_hat_nm``       N m    adaptive estimate, in-loop KF or
                                                          DSC nominal, by controller
``torque/controller_lo``   ``- 2 torque_hat_std``  N m    kf-dsc only; "±2σ" tab
``torque/controller_hi``   ``+ 2 torque_hat_std``  N m    kf-dsc only; "±2σ" tab
``torque/{name}``          estimate ``name``       N m    e.g. ``kf``, ``ekf`` (estimates file)
``torque/{name}_lo|_hi``   estimate -/+ 2 std      N m    "±2σ" tab
``torque_error/{name}``    estimate - torque_nm    N m    each filter's error (and kf-dsc's
                                                          in-loop one, ``.../controller``)
``lyapunov/V``             ``lyapunov_v``          SI     V = (x1^2 + x2^2 + x3^2) / 2; not shown
``lyapunov/log10_V``       ``log10(lyapunov_v)``   -      the view of V: it spans > 20 decades
``events/speed/{kind}``    `run_events`            rad/s  markers: torque step, outcome
``events/voltage/{kind}``  `run_events`            V      markers: start of each saturation
``metrics``                `compute_metrics`       -      markdown text document (static)
``legend``                 -                       -      0 at the run's start, in its colour
                                                          and name: its legend swatch
=========================  ======================  =====  =================================

A replayed sweep row goes under ``/{scenario}/{controller}/sample-{N}``
(`ehvs_analysis.viewer.naming`), and the replay adds ``/runs`` (markdown: every run's
name, colour, sample and varied parameters) and one recording property per run
(`send_properties`).

Values are sent as float64 (Rerun stores ``Scalars`` as float64, so they read back
bit-exact): the channel times the unit factor above (1e-6 for Pa to MPa, 1e6 for
m^2 to mm^2), with non-finite samples sent as NaN (a gap in the plot). Channels that
are NaN throughout (PID's Lyapunov function, ...) are not sent. Every series is
drawn with min-max aggregation, so a spike of one sample (the valve voltage's) keeps
its height at any zoom.

Colours are the report's (`CONTROLLER_COLORS`, `ESTIMATE_COLORS`: ekf excepted, cyan here
where the report's light brown was close to ukf's pink), except what the report draws in
black: the reference and the true torque are mid grey here (the true torque wide, so it
shows around the estimates drawn over it), visible on the viewer's dark theme and on the
web viewer's light one. A replay gives further runs of one controller shades of its hue
(`naming.family_colors`).

The layout (`layout`) is a blueprint in code: speed against reference, load
pressure, valve area and voltage, true torque against the estimates, the estimates'
errors, log10 V and a metrics panel; each panel lists every run's prefix, so several
runs overlay. Each main plot holds one line per run (the reference and the true
torque once per scenario), so its legend stays short; the detail series
(measured, desired, before saturation, ±2σ bands) are in a tab beside it. Given the
runs' time span (`data_ranges`), the legend is a view of its own outside the plots: one
strip of the window's height at its right edge for every plot, tabs included (every
line in a run's colours carries the run's label, a filter's estimate, band and error
the filter's name, and the viewer lists equal names once); it shows the first instant
alone (every series is listed) on a y axis where no value lies (none is drawn), so no
legend covers a trace at any window size. Saved recordings carry the layout as their
blueprint.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
import weakref
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from .. import interrupt, palette
from ..analysis.metrics import compute_metrics
from ..errors import EhvsError
from ..palette import rgb
from ..run import Run
from ..tables import format_number
from .processes import (
    DEFAULT_GRPC_PORT,
    DEFAULT_HOST,
    ViewerError,
    check_reachable,
    spawn_viewer,
)

__all__ = [
    "APPLICATION_ID",
    "CONTROLLER_COLORS",
    "ESTIMATE_COLORS",
    "EXTRA_COLORS",
    "TIMELINE",
    "LiveView",
    "RecordingSinks",
    "check_save_path",
    "data_ranges",
    "entity_path",
    "entity_prefix",
    "layout",
    "metrics_markdown",
    "open_recording",
    "run_events",
    "run_prefix",
    "send_layout",
    "send_properties",
    "send_run",
]

APPLICATION_ID = "ehvs"
"""Rerun application id of every recording (the viewer keys blueprints by it)."""

TIMELINE = "sim_time"
"""Name of the duration timeline carrying simulation time."""

Color = tuple[int, int, int]


CONTROLLER_COLORS: dict[str, Color] = {k: rgb(v) for k, v in palette.CONTROLLER_COLORS.items()}
"""Base colour of each controller's series (RGB), the report's (`ehvs_analysis.palette`);
a run's details are shades."""

ESTIMATE_COLORS: dict[str, Color] = {
    "kf": rgb(palette.ESTIMATOR_COLORS["kf"]),
    "ekf": (23, 190, 207),  # viewer only: the report's light brown is too close to ukf's pink
    "ukf": rgb(palette.ESTIMATOR_COLORS["ukf"]),
}
"""Colour of each offline estimate (kf and ukf the report's, ekf cyan here); the same for
every run, far from each other and from the controllers' hues."""

ESTIMATE_WIDTHS: dict[str, float] = {"ekf": 4.5, "kf": 3.0, "ukf": 1.5}
"""Line width of each offline estimate (and its error): ekf, drawn first (paths in name
order), widest and ukf, drawn last, narrowest, so where the filters agree within a pixel
each still shows as a band around the next (ekf never appeared under ukf's pink)."""

EXTRA_COLORS: tuple[Color, ...] = (
    (255, 187, 120), (140, 86, 75), (227, 119, 194), (188, 189, 34), (23, 190, 207),
    (127, 127, 127),
)
# Mid greys: the native viewer is dark, the web viewer follows the browser's light or
# dark theme; black (the report's) or white would vanish on one of them.
_REFERENCE_GRAY: Color = (150, 150, 150)
_TRUE_TORQUE: Color = (128, 128, 128)

_PA_TO_MPA = 1e-6
_M2_TO_MM2 = 1e6
_AGGREGATION = "MinMax"  # keep each pixel column's extremes: one-sample spikes stay visible


@dataclass(frozen=True)
class _Series:
    """One run channel sent as a scalar series under the run's prefix."""

    path: str
    channel: str
    scale: float
    name: str
    shade: float = 0.0  # mix of the run's colour towards white (> 0) or black (< 0)
    width: float = 1.5
    fixed: Color | None = None  # a colour shared by all runs (reference, true torque)


_RUN_SERIES: tuple[_Series, ...] = (
    _Series("speed/omega", "omega_rad_s", 1.0, ""),
    _Series("speed/reference", "omega_ref_rad_s", 1.0, "ω_ref", width=1.0,
            fixed=_REFERENCE_GRAY),
    _Series("speed/measured", "omega_meas_rad_s", 1.0, "ω measured", 0.5),
    _Series("pressure/p_load", "p_load_pa", _PA_TO_MPA, ""),
    _Series("pressure/measured", "p_load_meas_pa", _PA_TO_MPA, "p_L measured", 0.5),
    _Series("pressure/alpha_1", "alpha_1", _PA_TO_MPA, "α1 desired p_L", -0.45),
    _Series("valve/area", "valve_area_m2", _M2_TO_MM2, ""),
    _Series("valve/area_hat", "valve_area_hat_m2", _M2_TO_MM2, "Â_v reconstructed", 0.5),
    _Series("valve/u", "u_v", 1.0, ""),
    _Series("valve/u_cmd", "u_cmd_v", 1.0, "u_cmd before saturation", 0.5, width=1.0),
    # Wide, so it shows around an estimate drawn on top of it.
    _Series("torque/true", "torque_nm", 1.0, "T_L true", width=4.0, fixed=_TRUE_TORQUE),
    _Series("lyapunov/V", "lyapunov_v", 1.0, "V"),  # sent, not shown: log10 V is
)

_TORQUE_HAT_NAMES = {
    "adaptive-dsc": "T̂_L adaptive",
    "kf-dsc": "T̂_L in-loop KF",
    "dsc": "T_L nominal",
}


# --- recordings and layout -------------------------------------------------------------


def open_recording(name: str | None = None, *, recording_id: str | None = None) -> rr.RecordingStream:
    """Create a recording stream of the ``ehvs`` application with no sink attached yet.

    Parameters
    ----------
    name : str, optional
        Recording name shown in the viewer's recording list.
    recording_id : str, optional
        Rerun recording id; random when omitted.

    Returns
    -------
    rerun.RecordingStream
        Logs only on the ``sim_time`` timeline (the wall-clock ``log_time`` and
        ``log_tick`` timelines are off). Attach sinks with `RecordingSinks`.
    """
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    if name:
        rec.send_recording_name(name)
    return rec


def entity_path(*parts: str) -> str:
    """``/part/part/...``, each part escaped (``adaptive-dsc``, ``sample-12``)."""
    return "/" + "/".join(rr.escape_entity_path_part(p) for p in parts)


def entity_prefix(scenario: str, controller: str) -> str:
    """Entity path prefix of the run of a scenario and controller: ``/{scenario}/{controller}``."""
    return entity_path(scenario, controller)


def send_properties(rec: rr.RecordingStream, runs: Mapping[str, tuple[str, Any]]) -> None:
    """Recording properties naming each run: ``prefix -> (label, identity)`` with identity a
    `naming.RunIdentity` (or None). One property per run (its prefix, ``/`` as ``.``):
    ``label``, ``sample`` and every varied ``--set`` key with its value text."""
    for prefix, (label, identity) in runs.items():
        values: dict[str, Any] = {"label": label}
        if identity is not None:
            if identity.sample is not None:
                values["sample"] = identity.sample
            values.update(identity.varied)
        rec.send_property(prefix.strip("/").replace("/", "."), rr.AnyValues(**values))


def run_prefix(run: Run) -> str:
    """Entity path prefix of a run: ``/{scenario}/{controller}``."""
    return entity_prefix(run.scenario.name, run.controller.name)


# Panels: (title, main series groups, detail tab title, detail groups). A group in
# ONCE is sent by every run but shown for the first run of each scenario only.
_PANELS_LEFT = (
    ("Speed ω against reference (rad/s)", ("speed/omega", "speed/reference", "events/speed/**"),
     "ω measured: lighter (rad/s)", ("speed/omega", "speed/measured")),
    ("Load pressure p_L (MPa)", ("pressure/p_load",),
     "p_L measured: lighter, α1 desired: darker (MPa)", ("pressure/p_load", "pressure/measured",
                                                         "pressure/alpha_1")),
    ("Valve area A_v (mm²)", ("valve/area",),
     "Â_v reconstructed: lighter (mm²)", ("valve/area", "valve/area_hat")),
    ("Valve voltage u (V)", ("valve/u", "events/voltage/**"),
     "u_cmd before saturation: lighter (V)", ("valve/u", "valve/u_cmd")),
)
_TORQUE_MAIN = "Torque: true against estimates (N m)"
_TORQUE_BANDS = "Torque estimates ±2σ: lighter (N m)"
_TORQUE_ERROR = "Estimate error T̂ − T_L (N m)"
_LYAPUNOV = "log₁₀ V, V = ½(x₁² + x₂² + x₃²) in SI units (x: rad/s, Pa, m²)"
_ONCE = {"speed/reference", "torque/true"}
_STRIP_SHARE = 0.7
"""Width of the legend strip at the window's right edge, against 1.0 for each column."""


def data_ranges(runs: Sequence[Run], estimates: Sequence[Mapping[str, Any]] = ()
                ) -> dict[str, tuple[float, float]]:
    """What `layout` fits to the data: ``time``, the runs' first and last instant (s);
    ``log10_V``, the y range of the log10 V plot: from its 1st percentile less one decade
    to its maximum plus half a decade. V dips to 1e-30 for single samples where all three
    errors cross zero at once; a fitted axis spent 40 decades on those dips and drew the
    rest as a flat line (zooming out shows them). ``error``: the y range of the estimate
    errors, their 1st to 99th percentile (after each filter's start-up, `converged_from`)
    widened by half its width on each side: the few samples a filter lags behind a
    torque step (0.7 N m for about 10 ms) would otherwise flatten the errors where the
    filters differ (within 0.03 N m) to a line at 0.

    ``estimates``: one mapping per run (in ``runs``' order), name -> channels
    (``t_s``, ``torque_hat_nm``), as `send_run` takes them.
    """
    out: dict[str, tuple[float, float]] = {}
    ends = [(float(r["t_s"][0]), float(r["t_s"][-1])) for r in runs if len(r)]
    if ends:
        out["time"] = (min(e[0] for e in ends), max(e[1] for e in ends))
    parts = [np.asarray(r["lyapunov_v"], dtype=float) for r in runs if "lyapunov_v" in r]
    v = np.concatenate(parts) if parts else np.empty(0)
    v = v[np.isfinite(v) & (v > 0.0)]
    if v.size:
        log_v = np.log10(v)
        out["log10_V"] = (float(np.percentile(log_v, 1.0)) - 1.0, float(log_v.max()) + 0.5)
    pairs = [_estimate_error(run, e) for run, est in zip(runs, estimates, strict=False)
             for e in est.values()]
    pairs += [(r["torque_hat_nm"] - r["torque_nm"], r["torque_nm"]) for r in runs
              if r.controller.name == "kf-dsc" and "torque_hat_nm" in r]  # the in-loop KF
    errors = [err[converged_from(err, truth):] for err, truth in pairs]
    e = np.concatenate(errors) if errors else np.empty(0)
    e = e[np.isfinite(e)]
    if e.size:
        lo, hi = (float(x) for x in np.percentile(e, [1.0, 99.0]))
        pad = max(0.5 * (hi - lo), 1e-4)
        out["error"] = (lo - pad, hi + pad)
    return out


def _estimate_error(run: Run, est: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """An estimate's error T̂ − T_L on its own samples, and the truth there."""
    t_e = np.asarray(est["t_s"], dtype=float)
    truth = np.interp(t_e, run["t_s"], run["torque_nm"])
    return np.asarray(est["torque_hat_nm"], dtype=float) - truth, truth


def _plot(name: str, items: Sequence[str], legend: bool, *,
          y_range: tuple[float, float] | None = None) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(
        name=name, origin="/", contents=list(items), titlebar=True,
        axis_x=rrb.TimeAxis(link=rrb.components.LinkAxis.LinkToGlobal),
        axis_y=None if y_range is None else rrb.ScalarAxis(range=y_range),
        plot_legend=rrb.PlotLegend(rrb.Corner2D.LeftTop, visible=legend),
    )


def _legend_view(name: str, items: Sequence[str], t0_s: float) -> rrb.TimeSeriesView:
    """A view that only shows the legend of ``items``: its time axis spans the runs' first
    instant alone (every series has its first sample there, so every one is listed: the
    viewer lists the series with data in view), and its y axis lies where no value is
    (`_NO_DATA`), so the line from each first sample to the next is not drawn either."""
    boundary = rr.encodings.TimeRangeBoundary.absolute
    span = rr.encodings.TimeRange(start=boundary(seconds=t0_s), end=boundary(seconds=t0_s))
    return rrb.TimeSeriesView(
        name=f"{name}: legend", origin="/", contents=list(items), titlebar=False,
        axis_x=rrb.TimeAxis(link=rrb.components.LinkAxis.Independent, view_range=span,
                            zoom_lock=True),
        axis_y=rrb.ScalarAxis(range=_NO_DATA, zoom_lock=True),
        plot_legend=rrb.PlotLegend(rrb.Corner2D.LeftTop, visible=True),
        background=rrb.archetypes.PlotBackground(show_grid=False),
    )


_NO_DATA = (900.0, 901.0)
"""The legend views' y range: no series comes near it at the runs' start, which is all a
legend view shows (speeds of tens of rad/s, pressures of tens of MPa, log10 V below 30,
...), and its tick labels are short ("900.2"; 1e6 gave "1000000.2", which took a third
of the strip's width at 1280x720 and cut a sweep run's name)."""


def _panel(name: str, items: Sequence[str], time_s: tuple[float, float] | None, *,
           y_range: tuple[float, float] | None = None) -> rrb.TimeSeriesView:
    """A plot; its legend is the window's legend strip when ``time_s`` is known, else
    inside it, top left (a live stream)."""
    return _plot(name, items, time_s is None, y_range=y_range)


LEGEND = "Legend"
"""Name of the legend strip at the window's right edge (its view: ``Legend: legend``)."""


def layout(prefixes: Sequence[str], labels: Sequence[str] | None = None, *,
           ranges: Mapping[str, tuple[float, float]] | None = None,
           estimate_names: Sequence[str] = (), errors: bool | None = None,
           runs_markdown: str | None = None) -> rrb.Blueprint:
    """The ready layout for runs sent under ``prefixes`` (a blueprint in code).

    Left column: speed against reference (with the torque-step and outcome markers),
    load pressure, valve area, valve voltage (with the saturation markers), each with a
    tab of its detail series. Right column: true torque against the controller's and
    the Kalman estimates (and a tab of the ±2σ bands), the estimates' errors T̂ − T_L,
    log10 of the Lyapunov function, and the metrics (one tab per run). Every time axis
    is linked, so zooming one plot zooms all.

    Legends: given the runs' time span (``ranges["time"]``, `data_ranges`), every plot
    (tabs included) has one legend, a strip of the window's full height at its right
    edge (`LEGEND`), listing every series they draw: a run's lines share its name (its
    speed, pressure, area, voltage, torque estimate, log10 V; a detail tab's title says
    which shade is which), as each filter's estimate, error and band do, and the viewer
    lists equal names once; it covers no trace at any window size. The viewer's legend
    holds about half its view's height: 13 entries at 1280x720, about 20 at 1920x1080. Without
    the time span (live streams, whose data is still to come) each legend sits at its
    plot's top left.

    Parameters
    ----------
    prefixes : sequence of str
        Entity path prefixes of the runs (from `run_prefix` or chosen by the caller).
        Panels include every prefix, so the runs overlay.
    labels : sequence of str, optional
        Tab names of the metrics panels, one per prefix; the prefix by default.
    ranges : mapping, optional
        `data_ranges` of the runs.
    estimate_names : sequence of str
        Offline estimates (``kf``, ...) sent with some run.
    errors : bool, optional
        Whether an estimate-error plot is shown; by default when ``estimate_names`` is
        not empty or a prefix is a kf-dsc run.
    runs_markdown : str, optional
        Markdown of a "Runs" tab before the metrics (what names each run).

    Returns
    -------
    rerun.blueprint.Blueprint
    """
    prefixes = [p if p.startswith("/") else "/" + p for p in prefixes]
    if not prefixes:
        raise EhvsError("the Rerun layout needs at least one run prefix; got none")
    labels = list(labels) if labels is not None else [p.strip("/") for p in prefixes]
    if len(labels) != len(prefixes):
        raise EhvsError(f"{len(labels)} labels for {len(prefixes)} run prefixes; give one per run")
    ranges = ranges or {}
    time_s = ranges.get("time")
    first_of_scenario = []
    seen: set[str] = set()
    for p in prefixes:
        scenario = p.strip("/").split("/")[0]
        if scenario not in seen:
            seen.add(scenario)
            first_of_scenario.append(p)

    def contents(groups: Sequence[str]) -> list[str]:
        # Once-per-scenario series first: the reference and the true torque head the legend.
        once = [f"+ {p}/{g}" for g in groups if g in _ONCE for p in first_of_scenario]
        return once + [f"+ {p}/{g}" for g in groups if g not in _ONCE for p in prefixes]

    strip: list[str] = []  # what the legend strip lists: every plot's series

    def plot(title: str, groups: Sequence[str], **kw: Any) -> rrb.TimeSeriesView:
        items = contents(groups)
        strip.extend(i for i in items if i not in strip)
        return _panel(title, items, time_s, **kw)

    left = rrb.Vertical(*(
        rrb.Tabs(plot(title, main_groups), plot(detail_title, detail_groups), name=title)
        for title, main_groups, detail_title, detail_groups in _PANELS_LEFT))
    names = [rr.escape_entity_path_part(n) for n in dict.fromkeys(estimate_names)]
    torque = rrb.Tabs(
        plot(_TORQUE_MAIN, ["torque/true", "torque/controller", *(f"torque/{n}" for n in names)]),
        plot(_TORQUE_BANDS, ["torque/**"]),
        name=_TORQUE_MAIN,
    )
    if errors is None:
        errors = bool(names) or any(p.strip("/").split("/")[1:2] == ["kf-dsc"] for p in prefixes)
    metrics = [rrb.TextDocumentView(name=label, origin=f"{p}/metrics", contents="$origin")
               for p, label in zip(prefixes, labels, strict=True)]
    if runs_markdown is not None:
        metrics.insert(0, rrb.TextDocumentView(name="Runs", origin="/runs", contents="$origin"))
    right_parts: list[Any] = [torque]
    shares = [1.2]
    if errors:
        right_parts.append(rrb.Tabs(plot(_TORQUE_ERROR, ["torque_error/**"],
                                         y_range=ranges.get("error")), name=_TORQUE_ERROR))
        shares.append(0.8)
    right_parts += [rrb.Tabs(plot(_LYAPUNOV, ["lyapunov/log10_V"], y_range=ranges.get("log10_V")),
                             name=_LYAPUNOV),
                    rrb.Tabs(*metrics, name="Metrics")]
    shares += [0.8, 1.0]
    columns: list[Any] = [left, rrb.Vertical(*right_parts, row_shares=shares)]
    if time_s is not None:
        # Each run's swatch (``legend`` sorts before its other paths): the viewer gives an
        # entry the colour of its first series by path, which was a detail's shade.
        swatches = [f"+ {p}/legend" for p in prefixes]
        columns.append(_legend_view(LEGEND, swatches + strip, time_s[0]))
    return rrb.Blueprint(
        rrb.Horizontal(*columns, column_shares=[1.0, 1.0, _STRIP_SHARE][:len(columns)]),
        rrb.TimePanel(timeline=TIMELINE, state="collapsed"),
        # The plots get the window; the blueprint tree, the selection panel and the
        # streams open from the viewer's top-right buttons.
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        auto_layout=False,
        auto_views=False,
    )


def send_layout(rec: rr.RecordingStream, prefixes: Sequence[str],
                labels: Sequence[str] | None = None, **kwargs: Any) -> None:
    """Send `layout` to the stream's sinks, as active and default blueprint.

    Active, so a viewer that remembers an older layout of the ``ehvs`` application
    switches to this one; the user can still rearrange and reset it. ``kwargs`` go
    to `layout` (``ranges``, ``estimate_names``, ``errors``, ``runs_markdown``); a
    ``runs_markdown`` is also logged as the text document ``/runs``.
    """
    rec.send_blueprint(layout(prefixes, labels, **kwargs), make_active=True, make_default=True)
    if kwargs.get("runs_markdown") is not None:
        rec.log("/runs", rr.TextDocument(kwargs["runs_markdown"], media_type=rr.MediaType.MARKDOWN),
                static=True)


# --- runs ------------------------------------------------------------------------------


def send_run(
    rec: rr.RecordingStream,
    run: Run,
    *,
    prefix: str | None = None,
    estimates: Mapping[str, Any] | None = None,
    label: str | None = None,
    color: Color | None = None,
    about: Sequence[str] = (),
    short_label: str | None = None,
) -> str:
    """Send a run's series (columnwise), its event markers and its metrics to a stream.

    Parameters
    ----------
    rec : rerun.RecordingStream
        Where to send; the caller attaches its sinks.
    run : Run
        The run (its channels at the controller rate, t_s in seconds).
    prefix : str, optional
        Entity path prefix; `run_prefix` (``/scenario/controller``) by default.
    estimates : mapping of str to TorqueEstimate or mapping, optional
        Offline torque estimates by name (``"kf"``, ``"ekf"``, ...), each indexable
        by channel (`ehvs_analysis.estimation.TorqueEstimate` or a dict of arrays):
        ``t_s`` (s), ``torque_hat_nm`` (N m) and optionally ``torque_std_nm`` (N m).
        Sent from their first converged sample (`converged_from`) as ``torque/{name}``,
        their error ``torque_error/{name}`` and a +/- 2 std band (``_lo``, ``_hi``).
    label : str, optional
        What the legend calls this run; the controller name by default.
    color : (int, int, int), optional
        Base RGB colour; `CONTROLLER_COLORS` of the controller by default.
    about : sequence of str
        Markdown list lines added to the metrics panel under the heading (what names the
        run: its sweep sample and varied parameters).
    short_label : str, optional
        What names the run before the name of its event markers (``pid #12 saturated``);
        ``label`` by default, which names every line in the run's colours.

    Returns
    -------
    str
        The prefix used.
    """
    prefix = run_prefix(run) if prefix is None else "/" + prefix.strip("/")
    label = run.controller.name if label is None else label
    short = label if short_label is None else short_label
    base = color or CONTROLLER_COLORS.get(run.controller.name, EXTRA_COLORS[0])
    t_s = run["t_s"]
    for s in _RUN_SERIES:
        if s.channel not in run:
            continue
        rgb = s.fixed or _shade(base, s.shade)
        # The reference and the true torque are one line per scenario: no run label.
        # Every line in a run's colours is named by the run alone (the plot's title says
        # what it is, a detail tab's which shade): the legend strip lists the run once.
        name = s.name if s.fixed is not None else label
        _send_series(rec, f"{prefix}/{s.path}", t_s, run[s.channel] * s.scale, name, rgb,
                     s.width)
    # The run's legend swatch: a lone sample (no line) in its own colour, under its name.
    _send_series(rec, f"{prefix}/legend", t_s[:1], np.zeros(1), label, base, 1.5)
    if "lyapunov_v" in run:
        v = run["lyapunov_v"]
        with np.errstate(divide="ignore", invalid="ignore"):
            log_v = np.where(v > 0.0, np.log10(np.where(v > 0.0, v, 1.0)), np.nan)
        _send_series(rec, f"{prefix}/lyapunov/log10_V", t_s, log_v, label, base, 1.5)
    true_torque = run["torque_nm"]
    notes = list(about)
    if "torque_hat_nm" in run:
        name = _TORQUE_HAT_NAMES.get(run.controller.name, "T̂_L controller")
        std = run["torque_hat_std_nm"] if "torque_hat_std_nm" in run else None
        _send_estimate(rec, f"{prefix}/torque/controller", t_s, run["torque_hat_nm"], std,
                       label, base)
        notes.append(f"- its line in the torque plots: {name}")
        if run.controller.name == "kf-dsc":  # the in-loop Kalman filter: its error too
            err = run["torque_hat_nm"] - true_torque
            err = _gap_before(err, converged_from(err, true_torque))
            _send_series(rec, f"{prefix}/torque_error/controller", t_s, err, label, base, 1.5)
    for k, (est_name, est) in enumerate((estimates or {}).items()):
        part = rr.escape_entity_path_part(est_name)
        rgb = ESTIMATE_COLORS.get(est_name, EXTRA_COLORS[k % len(EXTRA_COLORS)])
        t_e = np.asarray(est["t_s"], dtype=float)
        hat = np.asarray(est["torque_hat_nm"], dtype=float)
        std = np.asarray(est["torque_std_nm"], dtype=float) if "torque_std_nm" in est else None
        truth = np.interp(t_e, t_s, true_torque)
        err = hat - truth
        # The filter's start-up (from its initial guess 0 to the load) would draw a vertical
        # line at t = 0: drawn from its first converged sample, the start-up named in metrics.
        k0 = converged_from(err, truth)
        if k0:
            notes.append(f"- {est_name}: start-up not drawn, converged (|T̂ − T_L| ≤ "
                         f"{_tolerance(truth):.3g} N m) at t = {t_e[min(k0, len(t_e) - 1)]:.4f} s")
        # The start-up is sent as a gap (`_gap_before`): the legend views list series by
        # their first sample, and a series from k0 on would be missing from them.
        hat, err = _gap_before(hat, k0), _gap_before(err, k0)
        # A filter's estimate, band and error are named by the filter alone, in its colour
        # for every run: the legend strip lists each filter once (its runs' estimates of
        # one load agree within a few mN m; each run's are in its metrics panel's list).
        width = ESTIMATE_WIDTHS.get(est_name, 1.5)
        _send_estimate(rec, f"{prefix}/torque/{part}", t_e, hat,
                       None if std is None else std, f"T̂_L {est_name}", rgb, width)
        _send_series(rec, f"{prefix}/torque_error/{part}", t_e, err, f"T̂_L {est_name}", rgb,
                     width)
    _send_events(rec, run, prefix, short, base, notes)
    rec.log(f"{prefix}/metrics",
            rr.TextDocument(metrics_markdown(run, estimates=estimates, about=notes),
                            media_type=rr.MediaType.MARKDOWN),
            static=True)
    return prefix


def _gap_before(values: np.ndarray, k0: int) -> np.ndarray:
    """``values`` with samples 1 to ``k0 - 1`` NaN (a gap) and the first one at the value of
    sample ``k0``: a lone point, which a line does not draw, where the legend views list
    the series (a NaN there hid the speed plot's torque-step marker from the legend)."""
    out = np.array(values, dtype=np.float64)
    if 0 < k0 < out.size:
        out[1:k0] = np.nan
        out[0] = out[k0]
    return out


def _tolerance(truth: np.ndarray) -> float:
    scale = float(np.nanmax(np.abs(truth))) if np.isfinite(truth).any() else 0.0
    return max(0.05 * scale, 0.01)


def converged_from(error: np.ndarray, truth: np.ndarray) -> int:
    """Index of an estimate's first sample within 5 % of the largest |T_L| (at least
    0.01 N m) of the truth: its start-up ends there (0 when it starts converged)."""
    ok = np.flatnonzero(np.abs(np.asarray(error, dtype=float)) <= _tolerance(truth))
    return int(ok[0]) if ok.size else 0


_EVENT_COLOR: Color = (200, 200, 200)


def run_events(run: Run) -> dict[str, list[tuple[float, float]]]:
    """Event markers of a run: kind -> (t s, value) points on the plot they belong to.

    ``torque step``: each torque step after t = 0, at the speed then (speed plot);
    ``saturated``: the start of each stretch of samples whose command exceeded the
    valve's limit, at the held voltage (voltage plot); ``outcome: X``: the run's
    outcome from its metrics (another analysis may add it; skipped when absent or
    ``ok``), at its last speed sample.
    """
    t, omega = run["t_s"], run["omega_rad_s"]
    out: dict[str, list[tuple[float, float]]] = {}
    steps = [ts for ts, _ in run.scenario.torque_steps[1:] if t[0] <= ts <= t[-1]]
    if steps:
        idx = np.searchsorted(t, steps)
        out["torque step"] = [(float(t[i]), float(omega[i])) for i in idx]
    if "u_cmd_v" in run:
        limit = run.config.params.max_voltage_v
        sat = np.abs(run["u_cmd_v"]) > limit
        starts = np.flatnonzero(sat & ~np.concatenate(([False], sat[:-1])))
        if starts.size:
            out["saturated"] = [(float(t[i]), float(run["u_v"][i])) for i in starts]
    outcome = getattr(compute_metrics(run), "outcome", None)
    if outcome and str(outcome) not in ("ok", "settled", "tracks", "none"):
        finite = np.flatnonzero(np.isfinite(omega))
        if finite.size:
            out[f"outcome: {outcome}"] = [(float(t[finite[-1]]), float(omega[finite[-1]]))]
    return out


_EVENT_PLOT = {"torque step": "speed", "saturated": "voltage"}
_EVENT_CHANNEL = {"speed": "omega_rad_s", "voltage": "u_v"}
_MARKER_WIDTH = 2.5


def _send_events(rec: rr.RecordingStream, run: Run, prefix: str, label: str, rgb: Color,
                 notes: list[str]) -> None:
    for kind, points in run_events(run).items():
        part = rr.escape_entity_path_part(kind.replace(" ", "_").replace(":", ""))
        plot = _EVENT_PLOT.get(kind, "speed")
        path = f"{prefix}/events/{plot}/{part}"
        # The torque step, one grey marker for all runs, is listed once (the legend groups
        # equal names); a run's own markers (saturation, outcome) in its colour under its name.
        shared = kind == "torque step"
        rec.log(path, rr.SeriesLines(colors=[_EVENT_COLOR if shared else rgb],
                                     names=[kind if shared else f"{label} {kind}"],
                                     widths=[_MARKER_WIDTH]),
                static=True)
        # Each marker a vertical tick of +-5 % of the plot's channel range at the event
        # (rows at one instant draw a vertical line), NaN between ticks; first a lone sample
        # at the run's start (not drawn), where the legend views list the series. (Points,
        # SeriesPoints, are listed after every line: the first entries a full legend cuts.)
        channel = np.asarray(run[_EVENT_CHANNEL[plot]], dtype=float)
        finite = channel[np.isfinite(channel)]
        half = 0.05 * float(np.ptp(finite)) if finite.size else 0.0
        ts, vs = [float(run["t_s"][0]), float(run["t_s"][0])], [points[0][1], math.nan]
        for t, v in points:
            ts += [t, t, t]
            vs += [v - half, v + half, math.nan]
        rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=_duration_ns(np.array(ts)))],
                         columns=rr.Scalars.columns(scalars=np.array(vs, dtype=np.float64)))
        if kind.startswith("outcome"):
            notes.append(f"- {kind} (marked at the end of the speed plot)")


def metrics_markdown(run: Run, *, estimates: Mapping[str, object] | None = None,
                     about: Sequence[str] = ()) -> str:
    """The metrics of a run (`compute_metrics`) as a markdown document; ``about``: list
    lines naming the run (sweep sample, varied parameters), after the heading."""
    m = compute_metrics(run)
    lines = [f"## {run.name}", "", *about]

    status = m.status if run.status == "ok" else f"**{m.status}**: {run.failure}"
    # A list, not consecutive lines: markdown joins those into one run-on paragraph.
    lines += [f"- status: {status}", f"- samples: {m.samples}",
              f"- duration: {m.duration_s:.3f} s",
              f"- sample time Ts: {run.config.settings.sample_time_s * 1e6:g} µs"]
    if estimates:
        lines.append(f"- offline torque estimates: {', '.join(estimates)}")
    if run.counters:
        lines.append("- counters: " + ", ".join(f"{k} {v}" for k, v in sorted(run.counters.items())))
    lines += [
        "",
        "| IAE | ISE | ITAE | TV(u) V | max \\|u\\| V | saturated % | dV/dt>0 % | final error % |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
        f"| {format_number(m.iae, '.4f')} | {format_number(m.ise, '.4f')} | {format_number(m.itae, '.4f')} "
        f"| {format_number(m.u_total_variation_v, '.2f')} | {format_number(m.u_max_abs_v, '.3f')} "
        f"| {format_number(100 * m.saturated_fraction, '.2f')} "
        f"| {format_number(100 * m.dv_dt_positive_fraction, '.2f')} | {format_number(m.final_error_pct, '.4f')} |",
        "",
        "### Segments",
        "",
        "| start s | kind | target rad/s | rise s | overshoot % | settling s "
        "| ss error rad/s | peak dev rad/s |",
        "|---:|:---|---:|---:|---:|---:|---:|---:|",
    ]
    for s in m.segments:
        lines.append(
            f"| {s.start_s:.3f} | {s.kind} | {format_number(s.target_rad_s, '.2f')} "
            f"| {format_number(s.rise_time_s, '.4f')} | {format_number(s.overshoot_pct, '.2f')} "
            f"| {format_number(s.settling_time_s, '.4f')} | {format_number(s.steady_state_error_rad_s, '.4f')} "
            f"| {format_number(s.peak_deviation_rad_s, '.3f')} |"
        )
    return "\n".join(lines) + "\n"




def _shade(rgb: Color, mix: float) -> Color:
    """Mix a colour towards white (mix > 0) or black (mix < 0) by |mix|."""
    target = 255.0 if mix > 0 else 0.0
    a = abs(mix)
    return tuple(round((1.0 - a) * c + a * target) for c in rgb)  # type: ignore[return-value]


def _duration_ns(t_s: np.ndarray) -> np.ndarray:
    # Round to whole nanoseconds ourselves: the SDK truncates (t * 1e9) for float input,
    # which puts k * 1e-4 s one nanosecond early for many k.
    return np.round(np.asarray(t_s, dtype=np.float64) * 1e9).astype(np.int64).astype("timedelta64[ns]")


def _send_series(rec: rr.RecordingStream, path: str, t_s: np.ndarray, values: np.ndarray,
                 name: str, rgb: Color, width: float) -> bool:
    values = np.asarray(values, dtype=np.float64)
    finite = np.isfinite(values)
    if not finite.any():
        return False
    if not finite.all():
        values = np.where(finite, values, np.nan)
    rec.log(path, rr.SeriesLines(colors=[rgb], names=[name], widths=[width],
                                 aggregation_policy=_AGGREGATION), static=True)
    rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=_duration_ns(t_s))],
                     columns=rr.Scalars.columns(scalars=values))
    return True


def _send_estimate(rec: rr.RecordingStream, path: str, t_s: np.ndarray, hat: np.ndarray,
                   std: np.ndarray | None, name: str, rgb: Color, width: float = 1.5) -> None:
    if not _send_series(rec, path, t_s, hat, name, rgb, width) or std is None:
        return
    # Named as the estimate, lighter: the legend lists the estimate and its band once.
    _send_series(rec, f"{path}_lo", t_s, hat - 2.0 * std, name, _shade(rgb, 0.55), 1.0)
    _send_series(rec, f"{path}_hi", t_s, hat + 2.0 * std, name, _shade(rgb, 0.55), 1.0)


# --- sinks and live streams -----------------------------------------------------------


class RecordingSinks:
    """File and/or gRPC sinks attached to a recording stream until closed.

    A saved file is written to a temporary name beside ``save`` and renamed when
    closed with ``complete=True`` (leaving a ``with`` block normally); on failure,
    or if never closed, the temporary file is removed, so a truncated recording
    never appears under ``save``.

    Parameters
    ----------
    rec : rerun.RecordingStream
        The stream (from `open_recording`).
    save : path, optional
        ``.rrd`` file to write.
    connect : str, optional
        gRPC URL of a running viewer or proxy, e.g. ``rerun+http://127.0.0.1:9876/proxy``.
    """

    def __init__(self, rec: rr.RecordingStream, *, save: str | os.PathLike[str] | None = None,
                 connect: str | None = None) -> None:
        if save is None and connect is None:
            raise EhvsError("no Rerun sink given; allowed: a file to save and/or a viewer URL")
        if connect is not None and not connect.startswith(
                ("rerun://", "rerun+http://", "rerun+https://")):
            raise EhvsError(f"viewer URL {connect!r} is not a Rerun gRPC URL; allowed: "
                            "rerun+http://HOST:PORT/proxy")
        self.rec = rec
        self.path = None if save is None else Path(save)
        self._tmp: Path | None = None
        self._discard = weakref.finalize(self, _remove_file, None)
        sinks: list[rr.FileSink | rr.GrpcSink] = []
        if self.path is not None:
            check_save_path(self.path)
            try:
                # Created and given to the cleanup together (a signal in between would
                # leave a temporary no cleanup knows of).
                with interrupt.deferred():
                    fd, name = tempfile.mkstemp(prefix=f".{self.path.name[:100]}.",
                                                suffix=".partial", dir=self.path.parent)
                    os.close(fd)
                    self._tmp = Path(name)
                    self._discard.detach()
                    self._discard = weakref.finalize(self, _remove_file, self._tmp)
            except OSError as exc:
                raise EhvsError(f"cannot save {str(self.path)!r}: "
                                f"{exc.strerror or exc}") from None
        try:
            if self._tmp is not None:
                sinks.append(rr.FileSink(str(self._tmp)))
            if connect is not None:
                sinks.append(rr.GrpcSink(connect))
            rec.set_sinks(*sinks)
        except BaseException:
            self._discard()
            raise

    def close(self, *, complete: bool = True) -> Path | None:
        """Flush and disconnect; move the file into place if ``complete``, else remove it.

        Returns the saved path (None when nothing was saved or not complete).
        """
        if not self._discard.alive:
            return self.path if self._tmp is not None and self.path.exists() else None
        try:
            self.rec.flush()
        except RuntimeError as exc:  # a sink failed: the viewer went away, or the file's disk
            self.rec.disconnect()
            full = self.path is not None and shutil.disk_usage(self.path.parent).free < 1 << 20
            self._discard()
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            if full:
                raise EhvsError(f"cannot save {str(self.path)!r}: no space left on device") from None
            raise ViewerError(f"sending to Rerun failed: {first}") from None
        self.rec.disconnect()
        if self._tmp is None or not complete:
            self._discard()
            return None
        self._discard.detach()
        self._tmp.replace(self.path)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(self.path, 0o666 & ~umask)  # mkstemp made it private; give it umask rights
        return self.path

    def __enter__(self) -> rr.RecordingStream:
        return self.rec

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        self.close(complete=exc_type is None)


def check_save_path(path: Path) -> None:
    """Raise `EhvsError` unless ``path`` names a ``.rrd`` file in an existing folder."""
    if str(path) in ("", "."):
        raise EhvsError("Rerun recording path is empty; allowed: a FILE.rrd")
    if path.suffix != ".rrd":
        raise EhvsError(f"Rerun recording {str(path)!r} must end in .rrd")
    if not path.parent.is_dir():
        raise EhvsError(f"cannot save {str(path)!r}: directory {str(path.parent)!r} does not exist")


def _remove_file(path: Path | None) -> None:
    if path is not None:
        path.unlink(missing_ok=True)


class LiveView:
    """Streams runs to Rerun as they are simulated, with the layout sent first.

    Parameters
    ----------
    prefixes : sequence of str
        Prefixes of the runs to come (the layout lists them), e.g.
        ``["/torque-step/pid", "/torque-step/dsc"]``.
    spawn : bool
        Start a native viewer on ``host:port`` (or reuse the one there) and stream to it.
    save : path, optional
        Also write the recording to this ``.rrd`` file.
    connect : str, optional
        Stream to the viewer or proxy at this gRPC URL instead of spawning one.
    host, port : str, int
        Bind address and port of a spawned viewer.
    recording_name : str, optional
        Name shown in the viewer.

    Attributes
    ----------
    viewer : RerunProcess or None
        The spawned (or, ``viewer.reused``, found) viewer.

    Examples
    --------
    >>> with LiveView(["/torque-step/pid"], save="pid.rrd") as live:  # doctest: +SKIP
    ...     live.send(simulate(SCENARIOS["torque-step"], Pid()))
    """

    def __init__(self, prefixes: Sequence[str], *, labels: Sequence[str] | None = None,
                 spawn: bool = False, save: str | os.PathLike[str] | None = None,
                 connect: str | None = None, host: str = DEFAULT_HOST,
                 port: int = DEFAULT_GRPC_PORT, recording_name: str | None = None) -> None:
        if spawn and connect is not None:
            raise EhvsError("--rerun spawns a viewer and --rerun-connect sends to a running "
                            "one; give one of them")
        blueprint = layout(prefixes, labels)  # validate before starting anything
        if connect is not None:
            check_reachable(connect)
        self.viewer = spawn_viewer(host=host, port=port) if spawn else None
        url = self.viewer.grpc_url if self.viewer is not None else connect
        self.rec = open_recording(recording_name)
        self._sinks = RecordingSinks(self.rec, save=save, connect=url)
        self.rec.send_blueprint(blueprint, make_active=True, make_default=True)

    def send(self, run: Run, *, estimates: Mapping[str, Any] | None = None,
             prefix: str | None = None) -> str:
        """Send one run (see `send_run`); returns its prefix."""
        return send_run(self.rec, run, prefix=prefix, estimates=estimates)

    def close(self, *, complete: bool = True) -> Path | None:
        """Finish the stream; returns the saved ``.rrd`` path, if any (see `RecordingSinks`).

        A viewer spawned for this stream is detached when the stream is ``complete``
        (its window stays open for the user); otherwise it stays owned and ends with
        ehvs (`ehvs_analysis.viewer.processes`).
        """
        saved = self._sinks.close(complete=complete)
        if complete and self.viewer is not None:
            self.viewer.detach()
        return saved

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        self.close(complete=exc_type is None)
