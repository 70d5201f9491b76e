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
``lyapunov/V``             ``lyapunov_v``          SI     V = (x1^2 + x2^2 + x3^2) / 2
``lyapunov/log10_V``       ``log10(lyapunov_v)``   -      the useful view: V spans > 20 decades
``metrics``                `compute_metrics`       -      markdown text document (static)
=========================  ======================  =====  =================================

Values are sent as float64 (Rerun stores ``Scalars`` as float64, so they read back
bit-exact): the channel times the unit factor above (1e-6 for Pa to MPa, 1e6 for
m^2 to mm^2), with non-finite samples sent as NaN (a gap in the plot). Channels that
are NaN throughout (PID's Lyapunov function, ...) are not sent. Every series is
drawn with min-max aggregation, so a spike of one sample (the valve voltage's) keeps
its height at any zoom.

Colours are the report's (`CONTROLLER_COLORS`, `ESTIMATE_COLORS`), except what the
report draws in black: the reference and the true torque are mid grey here (the
true torque wide, so it shows around the estimates drawn over it), visible on the
viewer's dark theme and on the web viewer's light one.

The layout (`layout`) is a blueprint in code: speed against reference, load
pressure, valve area and voltage, true torque against the estimates, the Lyapunov
function and a metrics panel; each panel lists every run's prefix, so several runs
overlay. Each main plot holds one line per run (the reference and the true torque
once per scenario), so its legend fits; the detail series (measured, desired,
before saturation, ±2σ bands) are in a tab beside it. Given the y ranges of the
data (`data_ranges`), each plot reserves the top of its axis for the legend, so
the legend covers no trace. Saved recordings carry the layout as their blueprint.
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
    "entity_prefix",
    "layout",
    "metrics_markdown",
    "open_recording",
    "run_prefix",
    "send_layout",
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

ESTIMATE_COLORS: dict[str, Color] = {k: rgb(palette.ESTIMATOR_COLORS[k]) for k in ("kf", "ekf", "ukf")}
"""Colour of each offline estimate, the report's; the same for every run."""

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
    _Series("speed/omega", "omega_rad_s", 1.0, "ω (rad/s)"),
    _Series("speed/reference", "omega_ref_rad_s", 1.0, "ω_ref (rad/s)", width=1.0,
            fixed=_REFERENCE_GRAY),
    _Series("speed/measured", "omega_meas_rad_s", 1.0, "ω measured (rad/s)", 0.5),
    _Series("pressure/p_load", "p_load_pa", _PA_TO_MPA, "p_L (MPa)"),
    _Series("pressure/measured", "p_load_meas_pa", _PA_TO_MPA, "p_L measured (MPa)", 0.5),
    _Series("pressure/alpha_1", "alpha_1", _PA_TO_MPA, "α1 desired p_L (MPa)", -0.45),
    _Series("valve/area", "valve_area_m2", _M2_TO_MM2, "A_v (mm²)"),
    _Series("valve/area_hat", "valve_area_hat_m2", _M2_TO_MM2, "Â_v reconstructed (mm²)", 0.5),
    _Series("valve/u", "u_v", 1.0, "u held (V)"),
    _Series("valve/u_cmd", "u_cmd_v", 1.0, "u_cmd before saturation (V)", 0.5, width=1.0),
    # Wide, so it shows around an estimate drawn on top of it.
    _Series("torque/true", "torque_nm", 1.0, "T_L true (N m)", width=4.0, fixed=_TRUE_TORQUE),
    _Series("lyapunov/V", "lyapunov_v", 1.0, "V (SI)"),
)

_TORQUE_HAT_NAMES = {
    "adaptive-dsc": "T̂_L adaptive (N m)",
    "kf-dsc": "T̂_L in-loop KF (N m)",
    "dsc": "T_L nominal (N m)",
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


def entity_prefix(scenario: str, controller: str) -> str:
    """Entity path prefix of the run of a scenario and controller: ``/{scenario}/{controller}``."""
    return "/" + "/".join(rr.escape_entity_path_part(p) for p in (scenario, controller))


def run_prefix(run: Run) -> str:
    """Entity path prefix of a run: ``/{scenario}/{controller}``."""
    return entity_prefix(run.scenario.name, run.controller.name)


# Panels: (key, title, main series groups, detail tab title, detail groups). A group in
# ONCE is sent by every run but shown for the first run of each scenario only.
_PANELS_LEFT = (
    ("speed", "Speed ω against reference (rad/s)", ("speed/omega", "speed/reference"),
     "ω measured (rad/s)", ("speed/omega", "speed/measured")),
    ("pressure", "Load pressure p_L (MPa)", ("pressure/p_load",),
     "p_L measured, α1 desired (MPa)", ("pressure/p_load", "pressure/measured",
                                        "pressure/alpha_1")),
    ("area", "Valve area A_v (mm²)", ("valve/area",),
     "Â_v reconstructed (mm²)", ("valve/area", "valve/area_hat")),
    ("voltage", "Valve voltage u (V)", ("valve/u",),
     "u_cmd before saturation (V)", ("valve/u", "valve/u_cmd")),
)
_TORQUE_MAIN = "Torque: true against estimates (N m)"
_TORQUE_BANDS = "Torque estimates ±2σ (N m)"
_ONCE = {"speed/reference", "torque/true"}
_RANGE_KEYS = {"speed": ("omega_rad_s", "omega_ref_rad_s"), "pressure": ("p_load_pa",),
               "area": ("valve_area_m2",), "voltage": ("u_v",), "torque": ("torque_nm",
                                                                            "torque_hat_nm"),
               "log10_V": ("lyapunov_v",)}
_RANGE_SCALE = {"p_load_pa": _PA_TO_MPA, "valve_area_m2": _M2_TO_MM2}


def data_ranges(runs: Sequence[Run], estimates: Sequence[Mapping[str, Any]] = ()
                ) -> dict[str, tuple[float, float]]:
    """Finite (min, max) of what each main plot draws (its unit), over all runs.

    Keys: ``speed``, ``pressure``, ``area``, ``voltage``, ``torque``, ``log10_V``; give it to
    `layout` so the legend gets room above the traces.
    """
    out: dict[str, tuple[float, float]] = {}
    for key, channels in _RANGE_KEYS.items():
        parts = [np.asarray(r[c], dtype=float) * _RANGE_SCALE.get(c, 1.0)
                 for r in runs for c in channels if c in r]
        if key == "log10_V":
            with np.errstate(divide="ignore", invalid="ignore"):
                parts = [np.log10(np.where(p > 0.0, p, np.nan)) for p in parts]
        if key == "torque":
            parts += [np.asarray(e["torque_hat_nm"], dtype=float)
                      for est in estimates for e in est.values()]
        vals = np.concatenate(parts) if parts else np.empty(0)
        vals = vals[np.isfinite(vals)]
        if vals.size:
            out[key] = (float(vals.min()), float(vals.max()))
    return out


_LEGEND_LINE_PX = 22  # a legend line in the viewer, and the legend box's margins below
_LEGEND_BOX_PX = 30
_PLOT_PX = {"left": 190, "torque": 330}
"""Height of a plot's axis area at the viewer's default size (1800 x 1100 web viewer:
a quarter of the height per left plot, 1.2 / 3 of it for the torque plot, less the tab
bar and the time axis), measured on the screenshots the layout was tuned on."""


def _legend_axis(span: tuple[float, float] | None, entries: int,
                 plot_px: float = _PLOT_PX["left"]) -> rrb.ScalarAxis | None:
    """A y axis whose top part is left free for a legend of ``entries`` lines."""
    if span is None:
        return None
    lo, hi = span
    height = hi - lo
    if not math.isfinite(height):
        return None
    if height <= 0.0:
        height = max(abs(hi), 1.0) * 0.1
    # The legend box's share of the plot's height, reserved above the data.
    free = min(0.8, (_LEGEND_LINE_PX * entries + _LEGEND_BOX_PX) / plot_px)
    pad = 0.05 * height
    return rrb.ScalarAxis(range=(lo - pad, hi + pad + height * free / (1.0 - free)))


def layout(prefixes: Sequence[str], labels: Sequence[str] | None = None, *,
           ranges: Mapping[str, tuple[float, float]] | None = None,
           estimate_names: Sequence[str] = ()) -> rrb.Blueprint:
    """The ready layout for runs sent under ``prefixes`` (a blueprint in code).

    Left column: speed against reference, load pressure, valve area, valve voltage,
    each with a tab of its detail series. Right column: true torque against the
    controller's and the Kalman estimates (and a tab of the ±2σ bands), the Lyapunov
    function (log10 V and V in tabs), and the metrics (one tab per run). Every time
    axis is linked, so zooming one plot zooms all; legends sit top left.

    Parameters
    ----------
    prefixes : sequence of str
        Entity path prefixes of the runs (from `run_prefix` or chosen by the caller).
        Panels include every prefix, so the runs overlay.
    labels : sequence of str, optional
        Tab names of the metrics panels, one per prefix; the prefix by default.
    ranges : mapping, optional
        `data_ranges` of the runs: each main plot's y axis then spans the data with
        room above it for the legend. Without it the viewer fits the axis itself.
    estimate_names : sequence of str
        Offline estimates (``kf``, ...) sent with some run: counted as legend lines.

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
    first_of_scenario = []
    seen: set[str] = set()
    for p in prefixes:
        scenario = p.strip("/").split("/")[0]
        if scenario not in seen:
            seen.add(scenario)
            first_of_scenario.append(p)

    def contents(groups: Sequence[str]) -> list[str]:
        return [f"+ {p}/{g}" for g in groups
                for p in (first_of_scenario if g in _ONCE else prefixes)]

    def plot(name: str, groups: Sequence[str], key: str | None = None,
             entries: int | None = None) -> rrb.TimeSeriesView:
        items = contents(groups)
        axis = _legend_axis(ranges.get(key or ""), len(items) if entries is None else entries,
                            _PLOT_PX["torque" if key == "torque" else "left"])
        return rrb.TimeSeriesView(
            name=name,
            origin="/",
            contents=items,
            axis_x=rrb.TimeAxis(link=rrb.components.LinkAxis.LinkToGlobal),
            axis_y=axis,
            plot_legend=rrb.PlotLegend(rrb.Corner2D.LeftTop, visible=True),
        )

    left = rrb.Vertical(*(
        rrb.Tabs(plot(title, main, key), plot(detail_title, detail), name=title)
        for key, title, main, detail_title, detail in _PANELS_LEFT))
    # Torque: the true torque once per scenario, each run's controller estimate (PID
    # has none) and each offline estimate of the runs that have them.
    torque_lines = len(first_of_scenario) + len(prefixes) + len(set(estimate_names))
    torque = rrb.Tabs(
        plot(_TORQUE_MAIN, ["torque/true", "torque/controller",
                            *(f"torque/{rr.escape_entity_path_part(n)}"
                              for n in dict.fromkeys(estimate_names))] if estimate_names
             else ["torque/true", "torque/controller", "torque/*"], "torque",
             entries=torque_lines),
        plot(_TORQUE_BANDS, ["torque/**"]),
        name=_TORQUE_MAIN,
    )
    metrics = [rrb.TextDocumentView(name=label, origin=f"{p}/metrics", contents="$origin")
               for p, label in zip(prefixes, labels, strict=True)]
    right = rrb.Vertical(
        torque,
        rrb.Tabs(
            plot("log10 V", ["lyapunov/log10_V"], "log10_V"),
            plot("Lyapunov V (SI)", ["lyapunov/V"]),
            name="Lyapunov function",
        ),
        rrb.Tabs(*metrics, name="Metrics"),
        row_shares=[1.2, 0.8, 1.0],
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, right, column_shares=[1.0, 1.0]),
        rrb.TimePanel(timeline=TIMELINE, state="collapsed"),
        # The plots get the window; the blueprint tree, the selection panel and the
        # streams open from the viewer's top-right buttons (seen in the web viewer at
        # 1800x1100: open, the side panels took a third of the width and the streams
        # a seventh of the height, and the legends no longer fitted their plots).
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
    to `layout` (``ranges``, ``estimate_names``).
    """
    rec.send_blueprint(layout(prefixes, labels, **kwargs), make_active=True, make_default=True)


# --- runs ------------------------------------------------------------------------------


def send_run(
    rec: rr.RecordingStream,
    run: Run,
    *,
    prefix: str | None = None,
    estimates: Mapping[str, Any] | None = None,
    label: str | None = None,
    color: Color | None = None,
) -> str:
    """Send a run's series (columnwise) and its metrics to a recording stream.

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
        Sent as ``torque/{name}`` and a +/- 2 std band (``_lo``, ``_hi``).
    label : str, optional
        What the legend calls this run; the controller name by default.
    color : (int, int, int), optional
        Base RGB colour; `CONTROLLER_COLORS` of the controller by default.

    Returns
    -------
    str
        The prefix used.
    """
    prefix = run_prefix(run) if prefix is None else "/" + prefix.strip("/")
    label = run.controller.name if label is None else label
    base = color or CONTROLLER_COLORS.get(run.controller.name, EXTRA_COLORS[0])
    t_s = run["t_s"]
    for s in _RUN_SERIES:
        if s.channel not in run:
            continue
        rgb = s.fixed or _shade(base, s.shade)
        # The reference and the true torque are one line per scenario: no run label.
        name = s.name if s.fixed is not None else f"{label} {s.name}"
        _send_series(rec, f"{prefix}/{s.path}", t_s, run[s.channel] * s.scale, name, rgb,
                     s.width)
    if "lyapunov_v" in run:
        v = run["lyapunov_v"]
        with np.errstate(divide="ignore", invalid="ignore"):
            log_v = np.where(v > 0.0, np.log10(np.where(v > 0.0, v, 1.0)), np.nan)
        _send_series(rec, f"{prefix}/lyapunov/log10_V", t_s, log_v, f"{label} log10 V",
                     base, 1.5)
    if "torque_hat_nm" in run:
        name = _TORQUE_HAT_NAMES.get(run.controller.name, "T̂_L controller (N m)")
        std = run["torque_hat_std_nm"] if "torque_hat_std_nm" in run else None
        _send_estimate(rec, f"{prefix}/torque/controller", t_s, run["torque_hat_nm"], std,
                       f"{label} {name}", base)
    for k, (est_name, est) in enumerate((estimates or {}).items()):
        part = rr.escape_entity_path_part(est_name)
        rgb = ESTIMATE_COLORS.get(est_name, EXTRA_COLORS[k % len(EXTRA_COLORS)])
        _send_estimate(rec, f"{prefix}/torque/{part}", np.asarray(est["t_s"], dtype=float),
                       np.asarray(est["torque_hat_nm"], dtype=float),
                       np.asarray(est["torque_std_nm"], dtype=float)
                       if "torque_std_nm" in est else None,
                       f"{label} T̂_L {est_name} (N m)", rgb)
    rec.log(f"{prefix}/metrics",
            rr.TextDocument(metrics_markdown(run, estimates=estimates),
                            media_type=rr.MediaType.MARKDOWN),
            static=True)
    return prefix


def metrics_markdown(run: Run, *, estimates: Mapping[str, object] | None = None) -> str:
    """The metrics of a run (`compute_metrics`) as a markdown document."""
    m = compute_metrics(run)
    lines = [f"## {run.name}", ""]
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
                   std: np.ndarray | None, name: str, rgb: Color) -> None:
    if not _send_series(rec, path, t_s, hat, name, rgb, 1.5) or std is None:
        return
    base = name.removesuffix(" (N m)")
    _send_series(rec, f"{path}_lo", t_s, hat - 2.0 * std, f"{base} − 2σ (N m)", _shade(rgb, 0.55),
                 1.0)
    _send_series(rec, f"{path}_hi", t_s, hat + 2.0 * std, f"{base} + 2σ (N m)", _shade(rgb, 0.55),
                 1.0)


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
