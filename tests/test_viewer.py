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
    "Valve voltage u (V)", "Torque: true against estimates (N m)", "log10 V",
    "Lyapunov V (SI)", "ω measured (rad/s)", "p_L measured, α1 desired (MPa)",
    "Â_v reconstructed (mm²)", "u_cmd before saturation (V)", "Torque estimates ±2σ (N m)",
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
    assert omega["SeriesLines:names"] == [["adaptive-dsc ω (rad/s)"]]
    r, g, b = rv.CONTROLLER_COLORS["adaptive-dsc"]
    assert omega["SeriesLines:colors"] == [[(r << 24) | (g << 16) | (b << 8) | 0xFF]]
    # min-max aggregation: a one-sample voltage spike keeps its height at any zoom
    assert static["/torque-step/pid/valve/u"]["SeriesLines:aggregation_policy"] == [[5]]
    assert rr.components.AggregationPolicy.MinMax.value == 5
    # the true torque and the reference are one light line per scenario, unlabelled by run
    assert static["/torque-step/pid/torque/true"]["SeriesLines:names"] == [["T_L true (N m)"]]
    assert static["/torque-step/kf-dsc/torque/controller"]["SeriesLines:names"] == [
        ["kf-dsc T̂_L in-loop KF (N m)"]]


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
                     "valve/u_cmd", "torque/controller", "torque/**", "lyapunov/V",
                     "lyapunov/log10_V"):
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
        ("/torque-step/pid", "pid"), ("/torque-step/pid_2", "pid_2")]
    assert result.runs[0].color != result.runs[1].color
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


def test_replay_plots_leave_room_above_the_data_for_their_legends(runs, tmp_path):
    """Seen in the web viewer: legends covered the traces; now each main plot's y axis spans
    its data with the top third or more free, where the legend (top left) sits."""
    from ehvs_analysis.io.runfile import write_run

    files = [write_run(r, tmp_path / "torque-step" / f"{r.controller.name}.mcap") for r in runs]
    result = rv.replay(files, save=tmp_path / "r.rrd")
    reader = RrdReader(result.saved)
    (bp,) = reader.blueprints()
    names, ranges = {}, {}
    for chunk in reader.stream(store=bp):
        rb = chunk.to_record_batch()
        if "ViewBlueprint:display_name" in rb.schema.names:
            names[chunk.entity_path] = rb.column("ViewBlueprint:display_name").to_pylist()[-1][0]
        if "ScalarAxis:range" in rb.schema.names:
            ranges[chunk.entity_path.removesuffix("/ScalarAxis")] = tuple(
                rb.column("ScalarAxis:range").to_pylist()[-1][0])
    by_name = {names[k]: v for k, v in ranges.items()}
    drawn = {  # plot -> (what it draws, legend lines)
        "Speed ω against reference (rad/s)": (
            np.concatenate([r[c] for r in runs for c in ("omega_rad_s", "omega_ref_rad_s")]), 4),
        "Load pressure p_L (MPa)": (np.concatenate([r["p_load_pa"] * 1e-6 for r in runs]), 3),
        "Valve voltage u (V)": (np.concatenate([r["u_v"] for r in runs]), 3),
    }
    for name, (values, lines) in drawn.items():
        lo, hi = by_name[name]
        top = float(np.nanmax(values))
        assert lo <= float(np.nanmin(values)) and top < hi, name
        assert (hi - top) / (hi - lo) >= min(0.8, 0.1 * lines + 0.1), name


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
