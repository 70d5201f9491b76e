"""Rerun view: saved recordings verify, read back to the run's values, carry the layout;
replay overlays run files with their estimates; servers bind 127.0.0.1. No GUI needed.

Values are compared exactly: Rerun stores ``Scalars`` as float64 and the view sends
``channel * factor`` with the factors of its module docstring, so the bits read back
must be those of the same product computed here; any difference is a bug, not
rounding. Times are whole nanoseconds, ``round(t_s * 1e9)``.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import psutil
import pyarrow as pa
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from ehvs_analysis import (
    SCENARIOS,
    AdaptiveDsc,
    EhvsError,
    KfDsc,
    Pid,
    simulate,
)
from ehvs_analysis import viewer as rv
from ehvs_analysis.analysis.metrics import compute_metrics
from ehvs_analysis.cli import main
from ehvs_analysis.viewer import processes as rvp

# Unit factors of the view, written out independently of the module's table.
SERIES = {
    "speed/omega": ("omega_rad_s", 1.0),
    "speed/reference": ("omega_ref_rad_s", 1.0),
    "speed/measured": ("omega_meas_rad_s", 1.0),
    "pressure/p_load": ("p_load_pa", 1e-6),
    "pressure/measured": ("p_load_meas_pa", 1e-6),
    "pressure/alpha_1": ("alpha_1", 1e-6),
    "valve/area": ("valve_area_m2", 1e6),
    "valve/area_hat": ("valve_area_hat_m2", 1e6),
    "valve/u": ("u_v", 1.0),
    "valve/u_cmd": ("u_cmd_v", 1.0),
    "torque/true": ("torque_nm", 1.0),
    "torque/controller": ("torque_hat_nm", 1.0),
    "lyapunov/V": ("lyapunov_v", 1.0),
}

PANELS = {
    "Speed ω against reference (rad/s)", "Load pressure p_L (MPa)", "Valve area A_v (mm²)",
    "Valve voltage u (V)", "Torque: true against estimates (N m)",
    "log₁₀ V, V = ½(x₁² + x₂² + x₃²) in SI units (x: rad/s, Pa, m²)",
    "ω measured: lighter (rad/s)", "p_L measured: lighter, α1 desired: darker (MPa)",
    "Â_v reconstructed: lighter (mm²)", "u_cmd before saturation: lighter (V)",
    "Torque estimates ±2σ: lighter (N m)", "Estimate error T̂ − T_L (N m)",
}


@pytest.fixture(autouse=True)
def strict_rerun():
    """Rerun raises on misuse instead of warning, for every test here."""
    before = rr.strict_mode()
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(before)


@pytest.fixture(scope="module")
def runs():
    """Short torque-step runs (0.3 s, torque step at 0.15 s): adaptive-dsc, kf-dsc, pid."""
    import dataclasses

    sc = dataclasses.replace(SCENARIOS["torque-step"], duration_s=0.3,
                             torque_steps=((0.0, -0.7), (0.15, -1.4)))
    return [simulate(sc, c) for c in (AdaptiveDsc(), KfDsc(), Pid())]


def read_recording(path: Path, *, streamed: bool = False
                   ) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], dict]:
    """Series ``entity -> (time ns, values)`` and static components ``entity -> {column: list}``,
    of every recording in the file.

    ``streamed``: the file was written by ``rerun --save`` from a gRPC stream, which
    writes no footer (the reader warns and scans the whole file).
    """
    series: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    static: dict[str, dict] = {}
    with warnings.catch_warnings():
        if streamed:
            warnings.filterwarnings("ignore", message="RRD file has no footer")
        reader = RrdReader(path)
    chunks = [c for store in reader.recordings() for c in reader.stream(store=store)]
    for chunk in chunks:
        rb = chunk.to_record_batch()
        if chunk.is_static:
            static.setdefault(chunk.entity_path, {}).update(
                {n: rb.column(n).to_pylist() for n in rb.schema.names if "RowId" not in n})
            continue
        if "Scalars:scalars" not in rb.schema.names:
            continue
        assert chunk.timeline_names == [rv.TIMELINE]
        col = rb.column("Scalars:scalars")
        assert np.all(np.diff(col.offsets.to_numpy()) == 1)  # one scalar per row
        t = rb.column(rv.TIMELINE).cast(pa.int64()).to_numpy()
        series.setdefault(chunk.entity_path, []).append((t, col.flatten().to_numpy()))
    out = {}
    for path_, parts in series.items():
        t = np.concatenate([p[0] for p in parts])
        v = np.concatenate([p[1] for p in parts])
        order = np.argsort(t, kind="stable")
        out[path_] = (t[order], v[order])
    return out, static


def blueprint_views(path: Path) -> tuple[dict[str, str], list[str], str]:
    """Views of the file's blueprint: ``display name -> class``, all content rules, app id."""
    reader = RrdReader(path)
    (bp,) = reader.blueprints()
    names, kinds, queries = {}, {}, []
    for chunk in reader.stream(store=bp):
        rb = chunk.to_record_batch()
        cols = rb.schema.names
        if "ViewBlueprint:display_name" in cols:
            names[chunk.entity_path] = rb.column("ViewBlueprint:display_name").to_pylist()[-1][0]
            kinds[chunk.entity_path] = rb.column("ViewBlueprint:class_identifier").to_pylist()[-1][0]
        if "ViewContents:query" in cols:
            queries += rb.column("ViewContents:query").to_pylist()[-1]
    return {names[k]: kinds[k] for k in names}, queries, bp.application_id


def save(runs, path: Path, **send_kw) -> Path:
    rec = rv.open_recording("test")
    with rv.RecordingSinks(rec, save=path):
        rv.send_layout(rec, [rv.run_prefix(r) for r in runs])
        for r in runs:
            rv.send_run(rec, r, **send_kw)
    return path


def hue_deg(rgb) -> float:
    """Hue in degrees, 0 to 360."""
    import colorsys

    return 360.0 * colorsys.rgb_to_hls(*(c / 255 for c in rgb))[0]


def hue_gap(a, b) -> float:
    """Angle between the hues of two colours (degrees, 0 to 180)."""
    d = abs(hue_deg(a) - hue_deg(b)) % 360.0
    return min(d, 360.0 - d)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_saved_recording_passes_rerun_verify(runs, tmp_path):
    path = save(runs, tmp_path / "runs.rrd")
    done = subprocess.run([sys.executable, "-m", "rerun_cli", "rrd", "verify", str(path)],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert "verified without error" in done.stderr
    assert not list(tmp_path.glob(".*partial"))  # the temporary file was renamed


def test_values_read_back_equal_the_run_channels(runs, tmp_path):
    series, _ = read_recording(save(runs, tmp_path / "runs.rrd"))
    for run in runs:
        prefix = f"/torque-step/{run.controller.name}"
        t_ns = np.round(run["t_s"] * 1e9).astype(np.int64)
        for rel, (channel, factor) in SERIES.items():
            expected = run[channel] * factor
            if np.all(np.isnan(expected)):  # PID: no Lyapunov function, no torque estimate
                assert f"{prefix}/{rel}" not in series
                continue
            t, v = series[f"{prefix}/{rel}"]
            np.testing.assert_array_equal(t, t_ns)
            np.testing.assert_array_equal(v, expected)  # NaN == NaN here; see module docstring
        if run.controller.name != "pid":
            t, v = series[f"{prefix}/lyapunov/log10_V"]
            np.testing.assert_allclose(10.0 ** v, run["lyapunov_v"], rtol=1e-13)
    # kf-dsc carries its in-loop filter's 2-sigma band
    kf = runs[1]
    _, lo = series["/torque-step/kf-dsc/torque/controller_lo"]
    _, hi = series["/torque-step/kf-dsc/torque/controller_hi"]
    np.testing.assert_allclose(hi - lo, 4.0 * kf["torque_hat_std_nm"], rtol=1e-12, atol=1e-15)
    assert "/torque-step/adaptive-dsc/torque/controller_lo" not in series  # no std: no band


def test_series_are_named_and_coloured_per_run(runs, tmp_path):
    _, static = read_recording(save(runs, tmp_path / "runs.rrd"))
    omega = static["/torque-step/adaptive-dsc/speed/omega"]
    assert omega["SeriesLines:names"] == [["adaptive-dsc"]]  # the plot's title says what
    r, g, b = rv.CONTROLLER_COLORS["adaptive-dsc"]
    assert omega["SeriesLines:colors"] == [[(r << 24) | (g << 16) | (b << 8) | 0xFF]]
    # min-max aggregation: a one-sample voltage spike keeps its height at any zoom
    assert static["/torque-step/pid/valve/u"]["SeriesLines:aggregation_policy"] == [[5]]
    assert rr.components.AggregationPolicy.MinMax.value == 5
    # the true torque and the reference are one light line per scenario, unlabelled by run
    assert static["/torque-step/pid/torque/true"]["SeriesLines:names"] == [["T_L true"]]
    # every line in a run's colours is named by the run (the legend lists it once)
    assert static["/torque-step/kf-dsc/torque/controller"]["SeriesLines:names"] == [["kf-dsc"]]


def test_metrics_panel_is_the_runs_metrics_as_markdown(runs, tmp_path):
    _, static = read_recording(save(runs, tmp_path / "runs.rrd"))
    doc = static["/torque-step/adaptive-dsc/metrics"]
    assert doc["TextDocument:media_type"] == [["text/markdown"]]
    text = doc["TextDocument:text"][0][0]
    m = compute_metrics(runs[0])
    assert text.startswith("## torque-step/adaptive-dsc")
    assert f"| {m.iae:.4f} | {m.ise:.4f} | {m.itae:.4f} " in text
    assert text.count("| reference |") == 1 and text.count("| torque |") == 1


def test_layout_is_embedded_with_every_panel_listing_every_run(runs, tmp_path):
    views, queries, app_id = blueprint_views(save(runs, tmp_path / "runs.rrd"))
    assert app_id == rv.APPLICATION_ID  # the viewer applies a blueprint to its own application
    assert {n for n, k in views.items() if k == "TimeSeries"} == PANELS
    assert {n for n, k in views.items() if k == "TextDocument"} == {
        "torque-step/adaptive-dsc", "torque-step/kf-dsc", "torque-step/pid"}
    for r in runs:
        p = rv.run_prefix(r)
        for rule in ("speed/omega", "speed/measured", "pressure/p_load", "pressure/measured",
                     "pressure/alpha_1", "valve/area", "valve/area_hat", "valve/u",
                     "valve/u_cmd", "torque/controller", "torque/**", "torque_error/**",
                     "lyapunov/log10_V", "events/speed/**", "events/voltage/**"):
            assert f"+ {p}/{rule}" in queries
    # one reference and one true torque for the scenario: the first run's
    assert [q for q in queries if q.endswith("/speed/reference")] == [
        "+ /torque-step/adaptive-dsc/speed/reference"]
    assert [q for q in queries if q.endswith("/torque/true")] == [
        "+ /torque-step/adaptive-dsc/torque/true"]


def test_replay_overlays_run_files_with_their_estimates(runs, tmp_path):
    from ehvs_analysis.estimation.files import TorqueEstimate, write_estimates
    from ehvs_analysis.io.runfile import write_run

    files = [write_run(r, tmp_path / "torque-step" / f"{r.controller.name}.mcap") for r in runs]
    run = runs[0]
    idx = np.arange(0, len(run), 10)  # a 1 kHz estimate of the 10 kHz run
    est = TorqueEstimate(channels={"t_s": run["t_s"][idx],
                                   "torque_hat_nm": run["torque_nm"][idx] + 0.01,
                                   "torque_std_nm": np.full(idx.size, 0.05)},
                         estimator="kf", rate_hz=1000.0, sample_index=idx)
    write_estimates({"kf": est}, files[0].with_name("adaptive-dsc.estimates.mcap"))
    # a shell glob also matches the estimates file: it stands for its run
    inputs = sorted(str(p) for p in (tmp_path / "torque-step").glob("*.mcap"))
    result = rv.replay(inputs)
    assert result.saved == tmp_path / "torque-step" / "adaptive-dsc+kf-dsc+pid.rrd"
    assert [r.prefix for r in result.runs] == [
        "/torque-step/adaptive-dsc", "/torque-step/kf-dsc", "/torque-step/pid"]
    series, static = read_recording(result.saved)
    t, v = series["/torque-step/adaptive-dsc/torque/kf"]
    np.testing.assert_array_equal(t, np.round(run["t_s"][idx] * 1e9).astype(np.int64))
    np.testing.assert_array_equal(v, run["torque_nm"][idx] + 0.01)
    _, hi = series["/torque-step/adaptive-dsc/torque/kf_hi"]
    np.testing.assert_allclose(hi - v, 0.1, rtol=1e-12)
    assert "- offline torque estimates: kf" in static["/torque-step/adaptive-dsc/metrics"][
        "TextDocument:text"][0][0]
    # the file's channels, not just the simulation's, come back: load_run is exact
    _, omega = series["/torque-step/pid/speed/omega"]
    np.testing.assert_array_equal(omega, runs[2]["omega_rad_s"])


def test_replay_of_the_same_run_twice_gives_two_prefixes(runs, tmp_path):
    from ehvs_analysis.io.runfile import write_run

    a = write_run(runs[2], tmp_path / "a" / "pid.mcap")
    b = write_run(runs[2], tmp_path / "b" / "pid.mcap")
    result = rv.replay([a, b], save=tmp_path / "both.rrd")
    assert [(r.prefix, r.label) for r in result.runs] == [
        ("/torque-step/pid", "pid"), ("/torque-step/pid_2", "pid (2)")]
    # the second is a shade of pid's red (it was dsc's blue), never another controller's hue
    assert result.runs[0].color == rv.CONTROLLER_COLORS["pid"]
    assert result.runs[1].color != result.runs[0].color
    assert hue_gap(result.runs[1].color, rv.CONTROLLER_COLORS["pid"]) < 2.0
    series, _ = read_recording(tmp_path / "both.rrd")
    np.testing.assert_array_equal(series["/torque-step/pid_2/speed/omega"][1],
                                  runs[2]["omega_rad_s"])


def test_failure_inside_the_block_leaves_no_recording(runs, tmp_path):
    target = tmp_path / "broken.rrd"
    rec = rv.open_recording()
    with pytest.raises(RuntimeError, match="boom"), rv.RecordingSinks(rec, save=target):
        rv.send_run(rec, runs[0])
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"save": "x.txt"}, "must end in .rrd"),
    ({"save": "/no/such/dir/x.rrd"}, "does not exist"),
    ({"connect": "http://127.0.0.1:9876"}, "not a Rerun gRPC URL"),
    ({}, "no Rerun sink"),
])
def test_bad_sinks_are_one_line_errors(kwargs, match):
    with pytest.raises(EhvsError, match=match):
        rv.RecordingSinks(rv.open_recording(), **kwargs)


def test_connecting_to_no_viewer_says_so():
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    with pytest.raises(rv.ViewerError, match="no Rerun viewer accepts connections"):
        rv.LiveView(["/a/b"], connect=url)
    with pytest.raises(EhvsError, match="give one of them"):
        rv.LiveView(["/a/b"], spawn=True, connect=url)


def test_viewer_and_server_are_told_to_bind_localhost_by_default():
    import inspect

    for fn in (rv.spawn_viewer, rv.start_server, rv.replay):
        assert inspect.signature(fn).parameters["host"].default == "127.0.0.1"
    assert rvp._viewer_args("127.0.0.1", 9876, False)[1:3] == ["--bind", "127.0.0.1"]
    assert rvp._server_args("127.0.0.1", 9876, 9090)[1:3] == ["--bind", "127.0.0.1"]


@pytest.mark.parametrize("fn", [rv.spawn_viewer, rv.start_server])
def test_a_host_that_is_not_an_ip_address_is_refused_before_starting(fn):
    with pytest.raises(EhvsError, match=r"is not an IP address; allowed: .*127\.0\.0\.1"):
        fn(host="999.1.1.1", port=free_port())


@pytest.mark.slow
def test_server_listens_on_localhost_only_and_stops():
    port, web_port = free_port(), free_port()
    server = rv.start_server(port=port, web_port=web_port)
    try:
        procs = [psutil.Process(server.pid), *psutil.Process(server.pid).children(recursive=True)]
        listening = {(c.laddr.ip, c.laddr.port) for p in procs
                     for c in p.net_connections(kind="inet") if c.status == psutil.CONN_LISTEN}
        assert listening == {("127.0.0.1", port), ("127.0.0.1", web_port)}
        assert server.grpc_url == f"rerun+http://127.0.0.1:{port}/proxy"
        assert server.web_url.startswith(f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp")
    finally:
        server.stop()
    assert not psutil.pid_exists(server.pid) or psutil.Process(server.pid).status() == "zombie"
    for p in procs:
        assert not p.is_running() or p.status() == psutil.STATUS_ZOMBIE


def test_cli_simulate_saves_a_recording_with_the_run(tmp_path, capsys):
    out = tmp_path / "live.rrd"
    assert main(["simulate", "constant", "--controller", "dsc", "--no-write",
                 "--set", "scenario.duration_s=0.2", "--rerun-save", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    series, _ = read_recording(out)
    t, _ = series["/constant/dsc/speed/omega"]
    assert t.size == 2001 and t[-1] == 200_000_000
    views, _, _ = blueprint_views(out)
    assert "constant/dsc" in views


def test_cli_replay_saves_and_reports(runs, tmp_path, capsys):
    from ehvs_analysis.io.runfile import write_run

    f = write_run(runs[0], tmp_path / "torque-step" / "adaptive-dsc.mcap")
    assert main(["replay", str(f)]) == 0
    out = capsys.readouterr().out
    assert "replayed torque-step/adaptive-dsc in" in out
    assert (tmp_path / "torque-step" / "adaptive-dsc.rrd").is_file()
    assert main(["replay", str(tmp_path / "missing.mcap")]) == 2
    assert main(["replay", str(f), "--save", str(tmp_path / "x.rrd"), "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 2 and "port = 0" in err


@pytest.mark.slow
def test_live_stream_reaches_a_grpc_receiver(runs, tmp_path):
    """``simulate --rerun-connect``: the runs and the layout arrive over gRPC.

    ``rerun --save`` stands in for the viewer: it listens like one and writes what it
    receives to a file.
    """
    port = free_port()
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    received = tmp_path / "received.rrd"
    receiver = rvp._start_rerun(["--save", str(received), f"--port={port}", "--bind", "127.0.0.1"],
                               "127.0.0.1", [port], url, None, 30.0)
    try:
        assert main(["simulate", "constant", "--controller", "pid", "--no-write",
                     "--set", "scenario.duration_s=0.2", "--rerun-connect", url]) == 0
        with rv.LiveView([rv.run_prefix(r) for r in runs], connect=url) as live:
            for r in runs:
                live.send(r)
        # Let the receiver write what it got before it is stopped: poll the file until
        # the last run's last series is complete (a loaded CI runner may be slow).
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            try:
                got, _ = read_recording(received, streamed=True)
            except Exception:  # a file still being written may not parse yet
                got = {}
            area = got.get("/torque-step/kf-dsc/valve/area")
            if area is not None and area[1].size == len(runs[1]):
                break
            time.sleep(0.2)
    finally:
        receiver.stop()
    series, _ = read_recording(received, streamed=True)
    assert series["/constant/pid/speed/omega"][0].size == 2001
    np.testing.assert_array_equal(series["/torque-step/kf-dsc/valve/area"][1],
                                  runs[1]["valve_area_m2"] * 1e6)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        assert RrdReader(received).blueprints()  # the layout came along


def test_colours_are_the_reports():
    """pid is red in the report and in Rerun (it was orange here); the filters' hues too."""
    from ehvs_analysis.report.figures import COLORS

    def rgb(code):
        return tuple(int(code[i:i + 2], 16) for i in (1, 3, 5))

    for name, color in rv.CONTROLLER_COLORS.items():
        assert color == rgb(COLORS[name]), name
    assert rv.CONTROLLER_COLORS["pid"] == (214, 39, 40)
    assert rv.ESTIMATE_COLORS["kf"] == rgb(COLORS["kf"])
    assert rv.ESTIMATE_COLORS["ukf"] == rgb(COLORS["ukf"])


def test_metrics_header_fields_are_a_list_not_one_run_on_line(runs):
    text = rv.metrics_markdown(runs[0])
    lines = text.splitlines()
    for field in ("- status: ok", "- samples: 3001", "- duration: 0.300 s",
                  "- sample time Ts: 100 µs"):
        assert field in lines
    assert not any(" · " in ln for ln in lines)


@pytest.mark.slow
def test_spawn_reusing_a_listening_viewer_says_so_with_its_address(runs, tmp_path, capsys):
    from ehvs_analysis.io.runfile import write_run

    f = write_run(runs[2], tmp_path / "torque-step" / "pid.mcap")
    port = free_port()
    # Processes other tests of this worker left running (a process pool's resource
    # tracker) are not this test's: compare with what ran before it.
    before = {p.pid for p in psutil.Process().children(recursive=True)}
    viewer = rv.spawn_viewer(port=port, headless=True)
    try:
        assert not viewer.reused and viewer.owned  # started here: it ends with ehvs
        again = rv.spawn_viewer(port=port, headless=True)
        assert again.reused and again.pid == -1 and not again.owned
        assert main(["replay", str(f), "--spawn", "--port", str(port)]) == 0
        err = capsys.readouterr().err
        assert err == (f"ehvs: a Rerun viewer already listens at rerun+http://127.0.0.1:{port}"
                       "/proxy: sending there (not starting one)\n")
    finally:
        viewer.stop()
    assert not viewer.owned
    assert [p for p in psutil.Process().children(recursive=True) if p.pid not in before] == []


# --- runs told apart, legends beside their plots, estimates readable, events marked -------


def views_of(path: Path) -> dict[str, dict]:
    """Each view of the file's blueprint by display name: its content rules, whether its
    own legend shows, its x (ns) and y ranges (None: fitted by the viewer)."""
    reader = RrdReader(path)
    (bp,) = reader.blueprints()
    raw: dict[str, dict] = {}
    for chunk in reader.stream(store=bp):
        rb = chunk.to_record_batch()
        view = chunk.entity_path.removeprefix("/view/").partition("/")[0]
        if not chunk.entity_path.startswith("/view/"):
            continue
        d = raw.setdefault(view, {"queries": [], "legend": None, "y_range": None,
                                  "x_range": None})
        cols = rb.schema.names
        if "ViewBlueprint:display_name" in cols:
            d["name"] = rb.column("ViewBlueprint:display_name").to_pylist()[-1][0]
        if "ViewContents:query" in cols:
            d["queries"] = rb.column("ViewContents:query").to_pylist()[-1]
        if "PlotLegend:visible" in cols:
            d["legend"] = rb.column("PlotLegend:visible").to_pylist()[-1][0]
        if "TimeAxis:view_range" in cols:
            r = rb.column("TimeAxis:view_range").to_pylist()[-1][0]
            d["x_range"] = (r["start"], r["end"])
        if "ScalarAxis:range" in cols:
            d["y_range"] = tuple(rb.column("ScalarAxis:range").to_pylist()[-1][0])
    return {d["name"]: d for d in raw.values() if "name" in d}


def test_replayed_plots_have_their_legend_outside_them_listing_every_series(runs, tmp_path):
    """At 1366x768 a legend inside the plot covered the start-up and listed 11 of 12
    series, and legends beside each of eight small plots were cut at 1280x720: now every
    plot's series are listed in one legend strip of the window's height, a view whose
    time axis is the runs' first instant (every series has a sample there, so every one
    is listed) and whose y axis lies where no value is (none is drawn)."""
    from ehvs_analysis.estimation.files import TorqueEstimate, write_estimates
    from ehvs_analysis.io.runfile import write_run

    files = [write_run(r, tmp_path / "torque-step" / f"{r.controller.name}.mcap") for r in runs]
    idx = np.arange(0, len(runs[2]), 10)
    est = TorqueEstimate(channels={"t_s": runs[2]["t_s"][idx],
                                   "torque_hat_nm": runs[2]["torque_nm"][idx] + 0.01,
                                   "torque_std_nm": np.full(idx.size, 0.05)},
                         estimator="kf", rate_hz=1000.0, sample_index=idx)
    write_estimates({"kf": est}, files[2].with_name("pid.estimates.mcap"))
    result = rv.replay(files, save=tmp_path / "r.rrd")
    views = views_of(result.saved)
    series, static = read_recording(result.saved)
    plots = {n: v for n, v in views.items() if n in PANELS}
    assert set(plots) == PANELS
    assert set(views) == PANELS | {"Legend: legend", "Runs", "adaptive-dsc", "kf-dsc", "pid"}
    strip = views["Legend: legend"]
    assert strip["legend"] is True and strip["x_range"] == (0, 0)
    for name, plot in plots.items():  # no legend of their own; the strip lists what they draw
        assert plot["legend"] is False, name
        assert set(plot["queries"]) <= set(strip["queries"]), name
    swatches = {f"+ {rv.run_prefix(r)}/legend" for r in runs}  # each run's, in its colour
    assert set(strip["queries"]) == swatches.union(*(set(p["queries"]) for p in plots.values()))
    for r in runs:
        legend = static[f"{rv.run_prefix(r)}/legend"]
        assert legend["SeriesLines:names"] == [[r.controller.name]]
        assert legend["SeriesLines:colors"] == static[f"{rv.run_prefix(r)}/speed/omega"][
            "SeriesLines:colors"]
        assert series[f"{rv.run_prefix(r)}/legend"][0].tolist() == [0]  # one sample: no line
    # its y axis lies where no value is: the line from a first sample is not drawn
    lo, hi = strip["y_range"]
    for path, (t, v) in series.items():
        assert t[0] == 0, path  # every series is listed
        assert not np.any((v >= lo - 1.0) & (v <= hi + 1.0)), path
    # the strip lists equal names once: every line in a run's colours carries its label,
    # a filter's estimate, band and error the filter's name
    names = {p: static[p]["SeriesLines:names"][0][0] for p in static
             if "SeriesLines:names" in static[p]}
    for r in runs:
        p = rv.run_prefix(r)
        own = {n for path, n in names.items() if path.startswith(p + "/")
               and not path.startswith((f"{p}/torque/kf", f"{p}/torque_error/kf"))
               and "/events/" not in path
               and not path.endswith(("/speed/reference", "/torque/true"))}
        assert own == {r.controller.name}, (p, own)
    assert {names[f"/torque-step/pid/{p}"] for p in (
        "torque/kf", "torque/kf_lo", "torque/kf_hi", "torque_error/kf")} == {"T̂_L kf"}
    assert len(set(names.values())) == 3 + 1 + 2 + 1  # runs, kf, reference and truth, step
    # the reference heads the speed plot's series, the true torque the torque plot's
    assert plots["Speed ω against reference (rad/s)"]["queries"][0].endswith("/speed/reference")
    assert plots["Torque: true against estimates (N m)"]["queries"][0].endswith("/torque/true")


def test_estimate_error_axis_fits_the_converged_errors_not_a_steps_lag():
    """The filters lag a torque step by 0.7 N m for a few samples: an axis fitted to all
    errors drew the rest (within 0.03 N m) as a line at 0."""
    import dataclasses

    sc = dataclasses.replace(SCENARIOS["torque-step"], duration_s=0.1,
                             torque_steps=((0.0, -0.7), (0.05, -1.4)))
    run = simulate(sc, Pid())
    t = run["t_s"]
    truth = run["torque_nm"]
    err = np.linspace(-0.01, 0.03, t.size)  # converged at once: |error| <= 0.07 N m
    err[t.size // 2: t.size // 2 + 3] = 0.7  # the lag behind the step, 3 of 1001 samples
    ranges = rv.data_ranges([run], [{"kf": {"t_s": t, "torque_hat_nm": truth + err}}])
    lo, hi = ranges["error"]
    # 1st to 99th percentile of the errors (-0.0096, 0.0296) widened by half the width
    assert lo == pytest.approx(-0.0096 - 0.0196, abs=1e-3)
    assert hi == pytest.approx(0.0296 + 0.0196, abs=1e-3)
    assert "error" not in rv.data_ranges([run])


def test_lyapunov_function_is_shown_on_a_log_scale_with_its_unit(runs, tmp_path):
    views, _, _ = blueprint_views(save(runs, tmp_path / "runs.rrd"))
    lyap = [n for n in views if "V" in n and "log" in n]
    assert lyap == ["log₁₀ V, V = ½(x₁² + x₂² + x₃²) in SI units (x: rad/s, Pa, m²)"]
    assert "Lyapunov V (SI)" not in views  # the linear axis: one tick label and one spike


def test_family_colors_keep_the_controllers_hue_and_differ_in_lightness():
    import colorsys

    from ehvs_analysis.viewer.naming import family_colors

    bases = rv.CONTROLLER_COLORS
    for name, base in bases.items():
        shades = family_colors(base, 6)
        assert shades[0] == base and len(set(shades)) == 6, name
        for c in shades:
            assert hue_gap(c, base) < 2.0, (name, c)
            # far from every other controller's hue
            assert min(hue_gap(c, o) for n, o in bases.items() if n != name) > 30.0, (name, c)
        lightness = [colorsys.rgb_to_hls(*(x / 255 for x in c))[1] for c in shades]
        assert min(np.diff(sorted(lightness))) > 0.05, name


def test_estimates_that_agree_still_show_each_a_band_around_the_next(runs, tmp_path):
    """kf, ekf and ukf agree within 0.03 N m: ekf never appeared under ukf's pink. Drawn in
    path order (ekf, kf, ukf), each is narrower than the one under it."""
    import dataclasses

    from ehvs_analysis.estimation.files import TorqueEstimate

    run = runs[2]
    idx = np.arange(0, len(run), 10)
    est = {n: dataclasses.asdict(TorqueEstimate(
        channels={"t_s": run["t_s"][idx], "torque_hat_nm": run["torque_nm"][idx]},
        estimator=n, rate_hz=1000.0, sample_index=idx))["channels"] for n in ("ukf", "kf", "ekf")}
    _, static = read_recording(save([run], tmp_path / "w.rrd", estimates=est))
    widths = {n: static[f"/torque-step/pid/torque/{n}"]["SeriesLines:widths"][0][0]
              for n in est}
    assert sorted(widths, key=widths.get, reverse=True) == sorted(est)  # by path order
    for n in est:
        assert static[f"/torque-step/pid/torque_error/{n}"]["SeriesLines:widths"] == [[widths[n]]]


def test_estimate_colours_are_far_apart():
    """ekf's light brown (196, 156, 148) was hard to tell from ukf's pink."""
    cols = list(rv.ESTIMATE_COLORS.values())
    for i, a in enumerate(cols):
        for b in cols[i + 1:]:
            assert sum((x - y) ** 2 for x, y in zip(a, b, strict=True)) ** 0.5 > 120, (a, b)


SWEEP = {
    "scenario": "torque-step", "controllers": ["pid", "adaptive-dsc"], "samples": 4,
    "seed": 1, "method": "random", "block_size": 64,
    "set": {"scenario.duration_s": "0.3", "scenario.torque_steps": "0:-0.7,0.15:-1.4"},
    "vary": {"plant.bulk_modulus_pa": {"dist": "uniform", "low": 2.45e8, "high": 4.55e8},
             "plant.inertia_kg_m2": {"dist": "uniform", "low": 3.0e-3, "high": 3.8e-3}},
}


def sweep_folder(tmp_path: Path, rows: dict[str, list[tuple[int, dict[str, str]]]]) -> list[Path]:
    """A sweep folder as ``ehvs sweep --worst`` leaves it: ``sweep.json`` and
    ``worst/CONTROLLER/sample-NNNNNNN.mcap`` simulated from the spec and the row's values."""
    import json

    from ehvs_analysis.io.runfile import write_run
    from ehvs_analysis.sweep.spec import parse_spec

    spec = parse_spec(SWEEP)
    (tmp_path / "sweep.json").write_text(json.dumps({"spec": spec.to_dict()}))
    paths = []
    for controller, samples in rows.items():
        for sample, values in samples:
            run = simulate(config=spec.config(controller, values))
            paths.append(write_run(run, tmp_path / "worst" / controller / f"sample-{sample:07d}.mcap"))
    return paths


def test_sweep_rows_are_named_by_sample_and_parameters_over_their_nominal_run(tmp_path):
    """``ehvs replay worst/*/*.mcap`` said `pid_2`, `pid_3` in dsc's and kf-dsc's colours."""
    from ehvs_analysis.sweep.spec import parse_spec

    files = sweep_folder(tmp_path, {
        "pid": [(7, {"plant.bulk_modulus_pa": "300000000.0", "plant.inertia_kg_m2": "0.0031"}),
                (12, {"plant.bulk_modulus_pa": "450000000.0", "plant.inertia_kg_m2": "0.0035"})],
        "adaptive-dsc": [(3, {"plant.bulk_modulus_pa": "250000000.0",
                              "plant.inertia_kg_m2": "0.0036"})]})
    result = rv.replay(files, save=tmp_path / "worst.rrd")
    assert [(r.prefix, r.label, r.source) for r in result.runs] == [
        ("/torque-step/pid", "pid", None),  # the nominal runs, simulated, first
        ("/torque-step/adaptive-dsc", "adaptive-dsc", None),
        ("/torque-step/pid/sample-7", "pid #7 J=0.0031 β_e=3e8",
         files[0]),
        ("/torque-step/pid/sample-12", "pid #12 J=0.0035 β_e=4.5e8",
         files[1]),
        ("/torque-step/adaptive-dsc/sample-3",
         "adaptive-dsc #3 J=0.0036 β_e=2.5e8", files[2]),
    ]
    assert result.runs[3].identity.varied == {  # in the fields' order
        "plant.inertia_kg_m2": "0.0035", "plant.bulk_modulus_pa": "4.5e+08"}
    # colours: each run in its own controller's hue, the nominal in the controller's colour
    for r in result.runs:
        assert hue_gap(r.color, rv.CONTROLLER_COLORS[r.run.controller.name]) < 2.0, r.label
    pid_colors = [r.color for r in result.runs if r.run.controller.name == "pid"]
    assert pid_colors[0] == rv.CONTROLLER_COLORS["pid"] and len(set(pid_colors)) == 3
    # the nominal run is the spec's configuration without the varied values
    series, static = read_recording(result.saved)
    nominal = simulate(config=parse_spec(SWEEP).config("pid"))
    np.testing.assert_array_equal(series["/torque-step/pid/speed/omega"][1],
                                  nominal["omega_rad_s"])
    text = static["/torque-step/pid/sample-12/metrics"]["TextDocument:text"][0][0]
    assert "- sweep sample: 12" in text
    assert "`plant.inertia_kg_m2` = 0.0035, `plant.bulk_modulus_pa` = 4.5e+08" in text
    runs_doc = static["/runs"]["TextDocument:text"][0][0]
    assert "| pid #12 J=0.0035 β_e=4.5e8 | #" in runs_doc
    # and in the recording's properties, one per run
    props = {k: v for k, v in static.items() if k.startswith("/__properties/")}
    prop = next(v for k, v in props.items() if k.endswith("torque-step.pid.sample-12"))
    assert [12] in prop.values() or any(v == [[12]] or v == [12] for v in prop.values())
    assert any("4.5e+08" in str(v) for v in prop.values())


def test_estimate_start_up_is_not_drawn_and_its_error_has_its_own_plot(runs, tmp_path):
    """Filters start at 0: that drew a vertical line from 0 to -0.7 N m at t = 0."""
    from ehvs_analysis.estimation.files import TorqueEstimate, write_estimates
    from ehvs_analysis.io.runfile import write_run

    run = runs[0]
    f = write_run(run, tmp_path / "torque-step" / "adaptive-dsc.mcap")
    idx = np.arange(0, len(run), 10)
    hat = run["torque_nm"][idx] + 0.02
    hat[:4] = np.linspace(0.0, -0.5, 4)  # start-up: from 0 towards the load (-0.7 N m)
    est = TorqueEstimate(channels={"t_s": run["t_s"][idx], "torque_hat_nm": hat,
                                   "torque_std_nm": np.full(idx.size, 0.05)},
                         estimator="ekf", rate_hz=1000.0, sample_index=idx)
    write_estimates({"ekf": est}, f.with_name("adaptive-dsc.estimates.mcap"))
    result = rv.replay([f], save=tmp_path / "e.rrd")
    series, static = read_recording(result.saved)
    t, v = series["/torque-step/adaptive-dsc/torque/ekf"]
    np.testing.assert_array_equal(t, np.round(run["t_s"][idx] * 1e9).astype(np.int64))
    # a gap: nothing drawn (the first sample a lone point at the converged value, for the
    # legend views: a line of one point draws nothing)
    assert np.isnan(v[1:4]).all() and v[0] == hat[4]
    np.testing.assert_array_equal(v[4:], hat[4:])
    _, err = series["/torque-step/adaptive-dsc/torque_error/ekf"]
    np.testing.assert_allclose(err[4:], 0.02, atol=1e-12)  # T_hat - T_L, on its own axis
    assert np.isnan(err[1:4]).all() and err[0] == err[4]
    text = static["/torque-step/adaptive-dsc/metrics"]["TextDocument:text"][0][0]
    assert f"- ekf: start-up not drawn, converged (|T̂ − T_L| ≤ 0.07 N m) at t = {run['t_s'][40]:.4f} s" in text
    assert "+ /torque-step/adaptive-dsc/torque_error/**" in views_of(result.saved)[
        "Estimate error T̂ − T_L (N m)"]["queries"]


def test_events_are_marked_torque_step_saturation_and_an_outcome(runs, tmp_path, monkeypatch):
    import dataclasses

    from ehvs_analysis.viewer import recording

    pid = runs[2]
    events = rv.run_events(pid)
    k = int(np.flatnonzero(pid["t_s"] >= 0.15)[0])
    assert events["torque step"] == [(pid["t_s"][k], pid["omega_rad_s"][k])]
    sat = np.abs(pid["u_cmd_v"]) > pid.config.params.max_voltage_v
    starts = [i for i in range(len(sat)) if sat[i] and (i == 0 or not sat[i - 1])]
    assert [p[0] for p in events.get("saturated", [])] == [pid["t_s"][i] for i in starts]
    assert not any(k.startswith("outcome") for k in events)  # metrics without an outcome
    real = recording.compute_metrics

    def with_outcome(run):
        m = real(run)
        return type("M", (), {**{f.name: getattr(m, f.name) for f in dataclasses.fields(m)},
                              "outcome": "limit-cycle"})()

    monkeypatch.setattr(recording, "compute_metrics", with_outcome)
    assert rv.run_events(pid)["outcome: limit-cycle"] == [(pid["t_s"][-1], pid["omega_rad_s"][-1])]
    series, static = read_recording(save([pid], tmp_path / "ev.rrd"))
    t, v = series["/torque-step/pid/events/speed/outcome_limit-cycle"]
    # a lone sample at 0 for the legend views (a line of one point draws nothing), then a
    # vertical tick of +-5 % of the run's speed range at the marker, ended by a NaN
    t_end = round(pid["t_s"][-1] * 1e9)
    assert t.tolist() == [0, 0, t_end, t_end, t_end]
    w = pid["omega_rad_s"][-1]
    half = 0.05 * (np.nanmax(pid["omega_rad_s"]) - np.nanmin(pid["omega_rad_s"]))
    np.testing.assert_allclose(v[[0, 2, 3]], [w, w - half, w + half], rtol=1e-12)
    assert np.isnan(v[[1, 4]]).all()
    assert static["/torque-step/pid/events/speed/torque_step"]["SeriesLines:names"] == [
        ["torque step"]]
    assert static["/torque-step/pid/events/speed/outcome_limit-cycle"]["SeriesLines:names"] == [
        ["pid outcome: limit-cycle"]]


def test_screenshot_data_check_counts_trace_pixels_only(tmp_path):
    """`nox -s screenshots` fails a page without data: the check finds a controller's colour
    in the plot area and nothing in a blank viewer (its blue buttons are in the bars)."""
    import io

    from PIL import Image

    from ehvs_analysis.viewer.screenshots import MIN_TRACE_SHARE, trace_share

    def png(img):
        buf = io.BytesIO()
        img.save(buf, format="PNG")
        return buf.getvalue()

    blank = Image.new("RGB", (1280, 720), (248, 248, 248))
    for x in range(20, 60):  # the top bar's and time bar's blue controls
        for y in (10, 700):
            blank.putpixel((x, y), (29, 120, 220))
    assert trace_share(png(blank)) == 0.0
    drawn = blank.copy()
    for x in range(100, 900):  # a 2 px line in pid's red across the plots
        for y in (300, 301):
            drawn.putpixel((x, y), rv.CONTROLLER_COLORS["pid"])
    share = trace_share(png(drawn))
    assert share == pytest.approx(1600 / (934 * 640))  # of the 934 columns left of the strip
    assert share > MIN_TRACE_SHARE
    legend_only = blank.copy()
    for x in range(1100, 1110):  # a legend's swatches in the strip are no data
        for y in range(60, 360):
            legend_only.putpixel((x, y), rv.CONTROLLER_COLORS["pid"])
    assert trace_share(png(legend_only)) == 0.0
    # the top bar's latency badge: the viewer still receives data, a capture would miss it
    from ehvs_analysis.viewer.screenshots import receiving

    assert not receiving(png(drawn))
    badge = drawn.copy()
    for x in range(230, 300, 3):  # "73.2 s latency" in dark grey on the light bar
        for y in range(12, 22):
            badge.putpixel((x, y), (90, 90, 90))
    assert receiving(png(badge))
