"""Rerun view of runs: live streaming while simulating, replay of logged runs, one ready layout.

Every call into the Rerun SDK lives in this module (written against rerun-sdk 0.41;
the API changes between releases). A `rerun.RecordingStream` is handed in
explicitly everywhere; nothing uses the global ``rr.init`` recording.

Entity paths
------------
A run goes under its prefix ``/{scenario}/{controller}`` (e.g. ``/torque-step/pid``),
all series on the duration timeline ``sim_time`` (nanoseconds, ``round(t_s * 1e9)``):

=========================  ======================  =====  =================================
path under the prefix      run channel             unit   note
=========================  ======================  =====  =================================
``speed/omega``            ``omega_rad_s``         rad/s
``speed/reference``        ``omega_ref_rad_s``     rad/s
``speed/measured``         ``omega_meas_rad_s``    rad/s  hidden until enabled in the legend
``pressure/p_load``        ``p_load_pa``           MPa
``pressure/measured``      ``p_load_meas_pa``      MPa    hidden
``pressure/alpha_1``       ``alpha_1``             MPa    desired load pressure; hidden
``valve/area``             ``valve_area_m2``       mm^2
``valve/area_hat``         ``valve_area_hat_m2``   mm^2   controller's reconstruction; hidden
``valve/u``                ``u_v``                 V      held valve voltage
``valve/u_cmd``            ``u_cmd_v``             V      before saturation
``torque/true``            ``torque_nm``           N m
``torque/controller``      ``torque_hat_nm``       N m    adaptive estimate, in-loop KF or
                                                          DSC nominal, by controller
``torque/controller_lo``   ``- 2 torque_hat_std``  N m    kf-dsc only; hidden
``torque/controller_hi``   ``+ 2 torque_hat_std``  N m    kf-dsc only; hidden
``torque/{name}``          estimate ``name``       N m    e.g. ``kf``, ``ekf`` (estimates file)
``torque/{name}_lo|_hi``   estimate -/+ 2 std      N m    hidden
``lyapunov/V``             ``lyapunov_v``          SI     V = (x1^2 + x2^2 + x3^2) / 2
``lyapunov/log10_V``       ``log10(lyapunov_v)``   -      the useful view: V spans > 20 decades
``metrics``                `compute_metrics`       -      markdown text document (static)
=========================  ======================  =====  =================================

Values are sent as float64 (Rerun stores ``Scalars`` as float64, so they read back
bit-exact): the channel times the unit factor above (1e-6 for Pa to MPa, 1e6 for
m^2 to mm^2), with non-finite samples sent as NaN (a gap in the plot). Channels that
are NaN throughout (PID's Lyapunov function, ...) are not sent.

The layout (`layout`) is a blueprint in code: speed against reference, load
pressure, valve area and voltage, true torque against the estimates, the Lyapunov
function and a metrics panel; each panel lists every run's prefix, so several runs
overlay. Saved recordings carry it as their blueprint store.

Servers and viewers
-------------------
Every server this module starts binds ``127.0.0.1`` unless the caller names
another host. The SDK's ``serve_grpc``/``rr.spawn``/``serve_web_viewer`` bind all
interfaces in 0.41, so the viewer and the web-viewer server are started as
``rerun ... --bind HOST`` processes instead (`spawn_viewer`, `start_server`).
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
import weakref
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from .analysis.metrics import compute_metrics
from .errors import EhvsError
from .run import Run

__all__ = [
    "APPLICATION_ID",
    "CONTROLLER_COLORS",
    "DEFAULT_GRPC_PORT",
    "DEFAULT_HOST",
    "DEFAULT_WEB_PORT",
    "TIMELINE",
    "LiveView",
    "RecordingSinks",
    "Replay",
    "ReplayRun",
    "RerunProcess",
    "ViewerError",
    "default_save_path",
    "entity_prefix",
    "layout",
    "metrics_markdown",
    "open_recording",
    "replay",
    "replay_runs",
    "run_prefix",
    "send_layout",
    "send_run",
    "serve_until_interrupted",
    "spawn_viewer",
    "start_server",
]

APPLICATION_ID = "ehvs"
"""Rerun application id of every recording (the viewer keys blueprints by it)."""

TIMELINE = "sim_time"
"""Name of the duration timeline carrying simulation time."""

DEFAULT_HOST = "127.0.0.1"
"""Bind address of every server unless the user names another."""

DEFAULT_GRPC_PORT = 9876
"""Rerun's default gRPC port (viewer and proxy)."""

DEFAULT_WEB_PORT = 9090
"""Rerun's default web-viewer HTTP port."""

Color = tuple[int, int, int]

CONTROLLER_COLORS: dict[str, Color] = {
    "pid": (255, 127, 14),
    "dsc": (31, 119, 180),
    "adaptive-dsc": (44, 160, 44),
    "kf-dsc": (148, 103, 189),
}
"""Base colour of each controller's series (RGB); a run's signals are shades of it."""

_EXTRA_COLORS: tuple[Color, ...] = (
    (214, 39, 40), (140, 86, 75), (227, 119, 194), (188, 189, 34), (23, 190, 207),
    (127, 127, 127),
)
_REFERENCE_GRAY: Color = (90, 90, 90)
_TRUE_TORQUE_GRAY: Color = (40, 40, 40)
_ESTIMATE_SHADES = (-0.45, 0.45, -0.7, 0.7)  # mix of kf, ekf, ... towards black (<0) / white (>0)

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_PA_TO_MPA = 1e-6
_M2_TO_MM2 = 1e6


class ViewerError(EhvsError):
    """A Rerun viewer or server could not be started or reached (one-line message)."""


@dataclass(frozen=True)
class _Series:
    """One run channel sent as a scalar series under the run's prefix."""

    path: str
    channel: str
    scale: float
    name: str
    shade: float = 0.0  # mix of the run's colour towards white (> 0) or black (< 0)
    visible: bool = True
    width: float = 1.5
    fixed: Color | None = None  # a colour shared by all runs (reference, true torque)


_RUN_SERIES: tuple[_Series, ...] = (
    _Series("speed/omega", "omega_rad_s", 1.0, "ω (rad/s)"),
    _Series("speed/reference", "omega_ref_rad_s", 1.0, "ω_ref (rad/s)", width=1.0,
            fixed=_REFERENCE_GRAY),
    _Series("speed/measured", "omega_meas_rad_s", 1.0, "ω measured (rad/s)", 0.5, visible=False),
    _Series("pressure/p_load", "p_load_pa", _PA_TO_MPA, "p_L (MPa)"),
    _Series("pressure/measured", "p_load_meas_pa", _PA_TO_MPA, "p_L measured (MPa)", 0.5,
            visible=False),
    _Series("pressure/alpha_1", "alpha_1", _PA_TO_MPA, "α1 desired p_L (MPa)", -0.45,
            visible=False),
    _Series("valve/area", "valve_area_m2", _M2_TO_MM2, "A_v (mm²)"),
    _Series("valve/area_hat", "valve_area_hat_m2", _M2_TO_MM2, "Â_v reconstructed (mm²)", 0.5,
            visible=False),
    _Series("valve/u", "u_v", 1.0, "u held (V)"),
    _Series("valve/u_cmd", "u_cmd_v", 1.0, "u_cmd before saturation (V)", 0.5, width=1.0),
    _Series("torque/true", "torque_nm", 1.0, "T_L true (N m)", fixed=_TRUE_TORQUE_GRAY),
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
        ``log_tick`` timelines are off). Attach sinks with `recording_sinks`.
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


def layout(prefixes: Sequence[str], labels: Sequence[str] | None = None) -> rrb.Blueprint:
    """The ready layout for runs sent under ``prefixes`` (a blueprint in code).

    Left column: speed against reference, load pressure, valve area, valve voltage.
    Right column: true torque against the controller's and the Kalman estimates,
    the Lyapunov function (log10 V and V in tabs), and the metrics (one tab per run).
    Every time axis is linked, so zooming one plot zooms all.

    Parameters
    ----------
    prefixes : sequence of str
        Entity path prefixes of the runs (from `run_prefix` or chosen by the caller).
        Panels include every prefix, so the runs overlay.
    labels : sequence of str, optional
        Tab names of the metrics panels, one per prefix; the prefix by default.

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

    def plot(name: str, *groups: str) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(
            name=name,
            origin="/",
            contents=[f"+ {p}/{g}" for p in prefixes for g in groups],
            axis_x=rrb.TimeAxis(link=rrb.components.LinkAxis.LinkToGlobal),
            plot_legend=rrb.PlotLegend(rrb.Corner2D.RightBottom, visible=True),
        )

    metrics = [rrb.TextDocumentView(name=label, origin=f"{p}/metrics", contents="$origin")
               for p, label in zip(prefixes, labels, strict=True)]
    left = rrb.Vertical(
        plot("Speed ω against reference (rad/s)", "speed/**"),
        plot("Load pressure p_L (MPa)", "pressure/**"),
        plot("Valve area A_v (mm²)", "valve/area", "valve/area_hat"),
        plot("Valve voltage u (V)", "valve/u", "valve/u_cmd"),
    )
    right = rrb.Vertical(
        plot("Torque: true against estimates (N m)", "torque/**"),
        rrb.Tabs(
            plot("log10 V", "lyapunov/log10_V"),
            plot("Lyapunov V (SI)", "lyapunov/V"),
            name="Lyapunov function",
        ),
        rrb.Tabs(*metrics, name="Metrics"),
        row_shares=[1.0, 1.0, 1.0],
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
                labels: Sequence[str] | None = None) -> None:
    """Send `layout` to the stream's sinks, as active and default blueprint.

    Active, so a viewer that remembers an older layout of the ``ehvs`` application
    switches to this one; the user can still rearrange and reset it.
    """
    rec.send_blueprint(layout(prefixes, labels), make_active=True, make_default=True)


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
        Sent as ``torque/{name}`` and a hidden +/- 2 std band.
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
    base = color or CONTROLLER_COLORS.get(run.controller.name, _EXTRA_COLORS[0])
    t_s = run["t_s"]
    for s in _RUN_SERIES:
        if s.channel not in run:
            continue
        rgb = s.fixed or _shade(base, s.shade)
        _send_series(rec, f"{prefix}/{s.path}", t_s, run[s.channel] * s.scale,
                     f"{label} {s.name}", rgb, s.width, s.visible)
    if "lyapunov_v" in run:
        v = run["lyapunov_v"]
        with np.errstate(divide="ignore", invalid="ignore"):
            log_v = np.where(v > 0.0, np.log10(np.where(v > 0.0, v, 1.0)), np.nan)
        _send_series(rec, f"{prefix}/lyapunov/log10_V", t_s, log_v, f"{label} log10 V",
                     base, 1.5, True)
    if "torque_hat_nm" in run:
        name = _TORQUE_HAT_NAMES.get(run.controller.name, "T̂_L controller (N m)")
        std = run["torque_hat_std_nm"] if "torque_hat_std_nm" in run else None
        _send_estimate(rec, f"{prefix}/torque/controller", t_s, run["torque_hat_nm"], std,
                       f"{label} {name}", base)
    for k, (est_name, est) in enumerate((estimates or {}).items()):
        part = rr.escape_entity_path_part(est_name)
        shade = _ESTIMATE_SHADES[k % len(_ESTIMATE_SHADES)]
        _send_estimate(rec, f"{prefix}/torque/{part}", np.asarray(est["t_s"], dtype=float),
                       np.asarray(est["torque_hat_nm"], dtype=float),
                       np.asarray(est["torque_std_nm"], dtype=float)
                       if "torque_std_nm" in est else None,
                       f"{label} T̂_L {est_name} (N m)", _shade(base, shade))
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
    lines.append(f"status {status} · {m.samples} samples · {m.duration_s:.3f} s · "
                 f"Ts {run.config.settings.sample_time_s * 1e6:g} µs")
    if estimates:
        lines.append(f"offline torque estimates: {', '.join(estimates)}")
    if run.counters:
        lines.append("counters: " + ", ".join(f"{k} {v}" for k, v in sorted(run.counters.items())))
    lines += [
        "",
        "| IAE | ISE | ITAE | TV(u) V | max \\|u\\| V | saturated % | dV/dt>0 % | final error % |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
        f"| {_num(m.iae, '.4f')} | {_num(m.ise, '.4f')} | {_num(m.itae, '.4f')} "
        f"| {_num(m.u_total_variation_v, '.2f')} | {_num(m.u_max_abs_v, '.3f')} "
        f"| {_num(100 * m.saturated_fraction, '.2f')} "
        f"| {_num(100 * m.dv_dt_positive_fraction, '.2f')} | {_num(m.final_error_pct, '.4f')} |",
        "",
        "### Segments",
        "",
        "| start s | kind | target rad/s | rise s | overshoot % | settling s "
        "| ss error rad/s | peak dev rad/s |",
        "|---:|:---|---:|---:|---:|---:|---:|---:|",
    ]
    for s in m.segments:
        lines.append(
            f"| {s.start_s:.3f} | {s.kind} | {_num(s.target_rad_s, '.2f')} "
            f"| {_num(s.rise_time_s, '.4f')} | {_num(s.overshoot_pct, '.2f')} "
            f"| {_num(s.settling_time_s, '.4f')} | {_num(s.steady_state_error_rad_s, '.4f')} "
            f"| {_num(s.peak_deviation_rad_s, '.3f')} |"
        )
    return "\n".join(lines) + "\n"


def _num(v: float, spec: str) -> str:
    return "–" if v is None or not math.isfinite(v) else format(v, spec)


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
                 name: str, rgb: Color, width: float, visible: bool) -> bool:
    values = np.asarray(values, dtype=np.float64)
    finite = np.isfinite(values)
    if not finite.any():
        return False
    if not finite.all():
        values = np.where(finite, values, np.nan)
    rec.log(path, rr.SeriesLines(colors=[rgb], names=[name], widths=[width],
                                 visible_series=[visible]), static=True)
    rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=_duration_ns(t_s))],
                     columns=rr.Scalars.columns(scalars=values))
    return True


def _send_estimate(rec: rr.RecordingStream, path: str, t_s: np.ndarray, hat: np.ndarray,
                   std: np.ndarray | None, name: str, rgb: Color) -> None:
    if not _send_series(rec, path, t_s, hat, name, rgb, 1.5, True) or std is None:
        return
    base = name.removesuffix(" (N m)")
    _send_series(rec, f"{path}_lo", t_s, hat - 2.0 * std, f"{base} − 2σ (N m)", _shade(rgb, 0.55),
                 1.0, False)
    _send_series(rec, f"{path}_hi", t_s, hat + 2.0 * std, f"{base} + 2σ (N m)", _shade(rgb, 0.55),
                 1.0, False)


# --- sinks, viewers and servers --------------------------------------------------------


@dataclass
class RerunProcess:
    """A ``rerun`` process started by this module.

    Attributes
    ----------
    pid : int
        Its process id (it leads its own process group).
    grpc_url : str
        ``rerun+http://HOST:PORT/proxy``: where SDKs send and native viewers connect.
    web_url : str or None
        Address of the web viewer (servers only), already pointed at `grpc_url`.
    """

    pid: int
    grpc_url: str
    web_url: str | None
    _popen: subprocess.Popen[bytes] | None

    def stop(self, timeout_s: float = 5.0) -> None:
        """End the process group this module started (no-op if it is gone or was reused).

        Ctrl-C first (SIGINT: rerun finishes what it writes), then SIGTERM, then SIGKILL,
        each after ``timeout_s`` seconds without exit.
        """
        if self._popen is None or self._popen.poll() is not None:
            return
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.pid, sig)
            try:
                self._popen.wait(timeout=timeout_s)
                return
            except subprocess.TimeoutExpired:
                continue

    def wait(self) -> int:
        """Block until the process exits; return its exit status."""
        return self._popen.wait() if self._popen is not None else 0


def spawn_viewer(*, host: str = DEFAULT_HOST, port: int = DEFAULT_GRPC_PORT,
                 headless: bool = False, timeout_s: float = 30.0) -> RerunProcess:
    """Start a native Rerun viewer listening on ``host:port``, or reuse one already there.

    The viewer outlives this process (closing its window ends it). When something
    already accepts connections on ``host:port`` it is assumed to be a Rerun
    viewer and reused, as ``rr.spawn`` does.

    Parameters
    ----------
    host : str
        Bind address of the viewer's gRPC server; 127.0.0.1 (this machine only) by default.
    port : int
        Its port.
    headless : bool
        No window (for tests and screenshots).
    timeout_s : float
        How long to wait for the viewer to listen (s).

    Returns
    -------
    RerunProcess
        ``_popen`` is None when an existing viewer was reused.
    """
    _check_host(host)
    _check_port("port", port)
    url = _grpc_url(host, port)
    if _accepts(host, port):
        return RerunProcess(pid=-1, grpc_url=url, web_url=None, _popen=None)
    return _start_rerun(_viewer_args(host, port, headless), host, [port], url, None, timeout_s)


def _viewer_args(host: str, port: int, headless: bool) -> list[str]:
    """Command-line arguments of a native viewer bound to host:port."""
    args = [f"--port={port}", "--bind", host, "--expect-data-soon", "--hide-welcome-screen"]
    return [*args, "--headless"] if headless else args


def _server_args(host: str, port: int, web_port: int) -> list[str]:
    """Command-line arguments of a gRPC proxy and web viewer bound to host."""
    return ["--serve-web", "--bind", host, f"--port={port}", f"--web-viewer-port={web_port}"]


def start_server(*, host: str = DEFAULT_HOST, port: int = DEFAULT_GRPC_PORT,
                 web_port: int = DEFAULT_WEB_PORT, timeout_s: float = 30.0) -> RerunProcess:
    """Start a Rerun gRPC proxy and web-viewer server (``rerun --serve-web``) on ``host``.

    Both listen on ``host`` only (127.0.0.1 by default). Stop it with
    `RerunProcess.stop`. The proxy buffers what it receives (up to 1 GiB), so
    viewers connecting later still get the whole recording.

    Parameters
    ----------
    host : str
        Bind address of the gRPC proxy and the HTTP web viewer.
    port : int
        gRPC port.
    web_port : int
        HTTP port of the web viewer.
    timeout_s : float
        How long to wait for both ports to listen (s).
    """
    _check_host(host)
    _check_port("port", port)
    _check_port("web_port", web_port)
    if port == web_port:
        raise EhvsError(f"port and web_port are both {port}; give two different ports")
    for p in (port, web_port):
        if _accepts(host, p):
            raise ViewerError(f"port {p} on {host} is already in use; choose another with "
                              f"--port/--web-port")
    url = _grpc_url(host, port)
    web = f"http://{_url_host(host)}:{web_port}/?url={urllib.parse.quote(url, safe='')}"
    return _start_rerun(_server_args(host, port, web_port), host, [port, web_port], url, web,
                        timeout_s)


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
        sinks: list[rr.FileSink | rr.GrpcSink] = []
        if self.path is not None:
            _check_save_path(self.path)
            try:
                fd, name = tempfile.mkstemp(prefix=f".{self.path.name[:100]}.",
                                            suffix=".partial", dir=self.path.parent)
            except OSError as exc:
                raise EhvsError(f"cannot save {str(self.path)!r}: "
                                f"{exc.strerror or exc}") from None
            os.close(fd)
            self._tmp = Path(name)
            sinks.append(rr.FileSink(str(self._tmp)))
        if connect is not None:
            sinks.append(rr.GrpcSink(connect))
        self._discard = weakref.finalize(self, _remove_file, self._tmp)
        try:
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


def _check_save_path(path: Path) -> None:
    if str(path) in ("", "."):
        raise EhvsError("Rerun recording path is empty; allowed: a FILE.rrd")
    if path.suffix != ".rrd":
        raise EhvsError(f"Rerun recording {str(path)!r} must end in .rrd")
    if not path.parent.is_dir():
        raise EhvsError(f"cannot save {str(path)!r}: directory {str(path.parent)!r} does not exist")


def _check_host(host: str) -> None:
    import ipaddress

    try:
        ipaddress.ip_address(host)
    except ValueError:
        raise EhvsError(f"host = {host!r} is not an IP address; allowed: an address of this "
                        "machine, e.g. 127.0.0.1 (the default) or 0.0.0.0 (all interfaces)") from None


def _check_port(name: str, port: int) -> None:
    if not (isinstance(port, int) and 1 <= port <= 65535):
        raise EhvsError(f"{name} = {port!r} is not a TCP port; allowed: 1 to 65535")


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
            _check_reachable(connect)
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
        """Finish the stream; returns the saved ``.rrd`` path, if any (see `RecordingSinks`)."""
        return self._sinks.close(complete=complete)

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        self.close(complete=exc_type is None)


# --- replay of run files ---------------------------------------------------------------


@dataclass
class ReplayRun:
    """A logged run prepared for replay: where it goes and how the legend names it."""

    source: Path
    run: Run
    estimates: dict[str, Any]
    prefix: str
    label: str
    color: Color


@dataclass
class Replay:
    """What `replay` did.

    Attributes
    ----------
    runs : list of ReplayRun
    saved : Path or None
        The ``.rrd`` written, if any.
    viewer : RerunProcess or None
        The viewer (``spawn``) or server (``serve``) the runs went to.
    elapsed_s : float
        Wall time from loading the files to the recording being complete (s).
    """

    runs: list[ReplayRun]
    saved: Path | None
    viewer: RerunProcess | None
    elapsed_s: float


def _estimates_file(run_file: Path) -> Path:
    # The rule of estimation.estimates_path, without importing the filters to learn it.
    return run_file.with_name(f"{run_file.stem}.estimates.mcap")


def _read_estimates(path: Path, run_sha256: str | None = None) -> dict[str, dict[str, np.ndarray]]:
    """The torque traces of an estimates file (`ehvs_analysis.estimation.write_estimates`).

    Read with the run-file reader rather than ``estimation.load_estimates``: importing
    the estimators (filterpy, scipy) costs 0.8 s, most of a replay's time budget.
    Topics ``/estimates/NAME`` with ``t_s`` and ``torque_hat_nm`` give ``NAME -> fields``.
    With ``run_sha256``, estimates recorded for other data (the run file was rewritten
    since) are left out, with a warning: they would overlay another run's estimate.

    Raises
    ------
    RunFileError
        Not MCAP, truncated, corrupt, or without such topics.
    """
    from .errors import RunFileError
    from .io.mcap_protobuf import read_protobuf_mcap

    contents = read_protobuf_mcap(path)
    stored = contents.metadata.get("ehvs.estimates", {}).get("source_sha256")
    if run_sha256 and stored and stored != run_sha256:
        import sys

        print(f"ehvs: warning: {path} was computed from other data than its run file (rewritten "
              "since); not overlaid. Rerun `ehvs estimate` on the run", file=sys.stderr)
        return {}
    out = {topic.removeprefix("/estimates/"): fields
           for topic, fields in contents.topics.items()
           if topic.startswith("/estimates/") and {"t_s", "torque_hat_nm"} <= set(fields)}
    if not out:
        raise RunFileError(f"{path}: no /estimates/NAME topics with t_s and torque_hat_nm "
                           f"(found: {', '.join(contents.topics) or 'none'}); not an estimates file")
    return out


def replay_runs(paths: Sequence[str | os.PathLike[str]]) -> list[ReplayRun]:
    """Load run files (and their ``.estimates.mcap``) and give each a prefix, label and colour.

    ``X.estimates.mcap`` among ``paths`` stands for its run ``X.mcap`` (so a shell glob
    ``runs/torque-step/*.mcap`` works); each run appears once. Two runs of the same
    scenario and controller get prefixes ``/s/c`` and ``/s/c_2``. Labels are the
    controller names when all runs share a scenario, else ``scenario/controller``.

    Raises
    ------
    RunFileError
        A file is missing or not a run file.
    """
    from .errors import RunFileError
    from .io.runfile import load_run

    files: list[Path] = []
    for raw in paths:
        p = Path(raw)
        if p.name.endswith(".estimates.mcap"):
            p = p.with_name(p.name.removesuffix(".estimates.mcap") + ".mcap")
        if p not in files:
            files.append(p)
    if not files:
        raise RunFileError("no run file given; allowed: one or more FILE.mcap written by ehvs")
    loaded = []
    for f in files:
        run = load_run(f)
        est_file = _estimates_file(f)
        est = (_read_estimates(est_file, run.metadata.get("data_sha256"))
               if est_file.is_file() else {})
        loaded.append((f, run, est))
    one_scenario = len({r.scenario.name for _, r, _ in loaded}) == 1
    used_prefixes: set[str] = set()
    used_colors: set[Color] = set()
    out = []
    for f, run, est in loaded:
        prefix = base = run_prefix(run)
        k = 1
        while prefix in used_prefixes:
            k += 1
            prefix = f"{base}_{k}"
        used_prefixes.add(prefix)
        label = run.controller.name if one_scenario else run.name
        if k > 1:
            label = f"{label}_{k}"
        color = CONTROLLER_COLORS.get(run.controller.name)
        if color is None or color in used_colors:
            free = [c for c in (*CONTROLLER_COLORS.values(), *_EXTRA_COLORS) if c not in used_colors]
            color = free[0] if free else _EXTRA_COLORS[len(out) % len(_EXTRA_COLORS)]
        used_colors.add(color)
        out.append(ReplayRun(f, run, est, prefix, label, color))
    return out


def default_save_path(paths: Sequence[str | os.PathLike[str]]) -> Path:
    """Where `replay` saves without a sink given: beside the first input.

    One run ``DIR/pid.mcap`` gives ``DIR/pid.rrd``; several give
    ``DIR/pid+dsc+adaptive-dsc.rrd`` (``DIR`` of the first, stems in order), or
    ``DIR/FIRST+N-more.rrd`` when the joined stems would make too long a file name.
    """
    stems: list[str] = []
    for raw in paths:
        stem = Path(raw).name.removesuffix(".mcap").removesuffix(".estimates")
        if stem not in stems:
            stems.append(stem)
    name = "+".join(stems)
    if len(name.encode()) > 200:  # file names stop at 255 bytes: count the runs instead
        name = f"{stems[0]}+{len(stems) - 1}-more"
    return Path(paths[0]).parent / (name + ".rrd")


def replay(
    paths: Sequence[str | os.PathLike[str]],
    *,
    save: str | os.PathLike[str] | None = None,
    spawn: bool = False,
    serve: bool = False,
    host: str = DEFAULT_HOST,
    port: int = DEFAULT_GRPC_PORT,
    web_port: int = DEFAULT_WEB_PORT,
) -> Replay:
    """Send logged runs to Rerun with the ready layout, overlaid.

    Parameters
    ----------
    paths : sequence of path
        Run files ``X.mcap``; ``X.estimates.mcap`` beside one adds its estimates.
    save : path, optional
        Write the recording here (``.rrd``). Without ``save``, ``spawn`` and
        ``serve``, it is saved to `default_save_path`.
    spawn : bool
        Stream to a native viewer on ``host:port`` (started unless one is running there).
    serve : bool
        Start a gRPC proxy and web viewer on ``host`` (`start_server`) and stream to it.
        The server keeps running after this returns; stop it with ``result.viewer.stop()``.
    host : str
        Bind address of any viewer or server started; 127.0.0.1 by default.
    port, web_port : int
        gRPC and web-viewer ports.

    Returns
    -------
    Replay
    """
    if spawn and serve:
        raise EhvsError("--spawn and --serve both start a viewer; give one of them")
    _check_host(host)
    _check_port("port", port)
    _check_port("web_port", web_port)
    if save is None and not spawn and not serve and paths:
        save = default_save_path(paths)
    if save is not None:
        _check_save_path(Path(save))
    t0 = time.perf_counter()
    runs = replay_runs(paths)
    viewer = None
    if spawn:
        viewer = spawn_viewer(host=host, port=port)
    elif serve:
        viewer = start_server(host=host, port=port, web_port=web_port)
    try:
        rec = open_recording("replay: " + ", ".join(r.run.name for r in runs))
        sinks = RecordingSinks(rec, save=save, connect=None if viewer is None else viewer.grpc_url)
        with sinks:
            rec.send_blueprint(layout([r.prefix for r in runs], [r.label for r in runs]),
                               make_active=True, make_default=True)
            for r in runs:
                send_run(rec, r.run, prefix=r.prefix, estimates=r.estimates, label=r.label,
                         color=r.color)
    except BaseException:
        if serve and viewer is not None:
            viewer.stop()
        raise
    saved = sinks.path if save is not None else None
    return Replay(runs=runs, saved=saved, viewer=viewer, elapsed_s=time.perf_counter() - t0)


def serve_until_interrupted(server: RerunProcess) -> int:
    """Wait until Ctrl-C (then stop the server) or until the server exits; return 0 or its status."""
    try:
        return server.wait()
    except KeyboardInterrupt:
        server.stop()
        return 0


def _check_reachable(url: str) -> None:
    """Raise `ViewerError` unless something accepts connections at a gRPC URL's host:port."""
    if not url.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        raise EhvsError(f"viewer URL {url!r} is not a Rerun gRPC URL; allowed: "
                        "rerun+http://HOST:PORT/proxy")
    parsed = urllib.parse.urlsplit(url.replace("rerun+", "", 1).replace("rerun://", "https://", 1))
    try:
        port = parsed.port or (443 if parsed.scheme == "https" else 80)
    except ValueError:
        raise EhvsError(f"viewer URL {url!r} has a bad port") from None
    host = parsed.hostname or ""
    if not _accepts(host, port):
        raise ViewerError(f"no Rerun viewer accepts connections at {url} (start one with "
                          f"`rerun --bind 127.0.0.1 --port {port}`, or use --rerun to spawn one)")


def _grpc_url(host: str, port: int) -> str:
    return f"rerun+http://{_url_host(host)}:{port}/proxy"


def _url_host(host: str) -> str:
    # Where a client connects: the wildcard addresses mean "this machine" for us.
    if host in ("0.0.0.0", "::", ""):
        return "127.0.0.1"
    return f"[{host}]" if ":" in host else host


def _accepts(host: str, port: int) -> bool:
    """Whether something accepts TCP connections on host:port (0.1 s probe)."""
    try:
        with socket.create_connection((_url_host(host).strip("[]"), port), timeout=0.1):
            return True
    except OSError:
        return False


def _start_rerun(args: list[str], host: str, ports: list[int], url: str, web: str | None,
                 timeout_s: float) -> RerunProcess:
    env = dict(os.environ, RERUN_APP_ONLY="true")  # an app, not a first run: no analytics prompt
    # The viewer's log goes to an unnamed temporary file: read on failure, never a full pipe.
    log = tempfile.TemporaryFile()
    try:
        popen = subprocess.Popen([sys.executable, "-m", "rerun_cli", *args], env=env,
                                 stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                                 start_new_session=True)
    except OSError as exc:
        log.close()
        raise ViewerError(f"cannot start the rerun viewer: {exc}") from None
    proc = RerunProcess(pid=popen.pid, grpc_url=url, web_url=web, _popen=popen)
    deadline = time.monotonic() + timeout_s
    while not all(_accepts(host, p) for p in ports):
        if popen.poll() is not None:
            log.seek(0)
            text = _ANSI.sub("", log.read().decode(errors="replace"))
            log.close()
            last = [ln for ln in text.splitlines() if ln.strip()][-1:] or ["no message"]
            raise ViewerError(f"rerun exited with status {popen.returncode}: {last[0][-300:]}")
        if time.monotonic() > deadline:
            proc.stop()
            log.close()
            raise ViewerError(f"rerun did not listen on {host} ports {ports} within {timeout_s:g} s")
        time.sleep(0.05)
    log.close()  # the child keeps its own descriptor
    return proc
