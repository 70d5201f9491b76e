"""The report pipeline end to end: simulate -> analyze -> write, deterministic, from files."""


from __future__ import annotations

import dataclasses
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from ehvs_analysis import SCENARIOS, PlantParams, simulate
from ehvs_analysis.analysis.rate_limit import RETUNED_PHI3_M2
from ehvs_analysis.report.pipeline import analyze_stage, read_products, simulate_stage, write_stage
from ehvs_analysis.report.products import json_form, rounded
from ehvs_analysis.report.studies import STUDIES, claims, gamma_sweep, sample_rate

REPORTS = Path(__file__).parents[1] / "reports"
INPUT_FILES = [REPORTS / "data" / f"{name}.json" for name in sorted({n for s in STUDIES for n in s.inputs})]
"""The studies' inputs (nox -s tune and nox -s sensitivity write them), not products:
tests/test_layout.py holds the list."""


def test_rounded_is_deterministic_and_json_safe():
    data = {"a": 0.123456789, "b": [float("nan"), float("inf"), 1e-30, -0.0], "c": 3}
    assert rounded(data) == {"a": 0.1235, "b": [None, None, 1e-30, 0.0], "c": 3}
    json.dumps(rounded(data), allow_nan=False)


def test_rounded_writes_round_off_errors_as_zero():
    # Errors below the integrator's resolution are 0 on every machine; other tiny
    # numbers (a Lyapunov share, a Nyquist point) keep their value.
    data = {"steady_state_error_rad_s": -1.42e-13, "final_error_pct": {"dsc": 3e-14, "pid": 0.3},
            "torque_hat_late_drift_nm_s": 5e-17, "v_share_x3": 1.2e-27,
            "metrics": {"omega_rms_error_steady_rad_s": [2e-10, 2e-9]}}
    assert rounded(data) == {"steady_state_error_rad_s": 0.0,
                             "final_error_pct": {"dsc": 0.0, "pid": 0.3},
                             "torque_hat_late_drift_nm_s": 0.0, "v_share_x3": 1.2e-27,
                             "metrics": {"omega_rms_error_steady_rad_s": [0.0, 2e-9]}}


def _pinned_environment() -> bool:
    """Whether every distribution of constraints.txt is installed at its pinned version (the
    environment the committed report was built in: ``nox -s tests``, not ``tests-latest``)."""
    from importlib.metadata import PackageNotFoundError, version

    pins = [line.split("==") for line in
            (REPORTS.parent / "constraints.txt").read_text().splitlines()
            if line and not line.startswith("#")]
    try:
        return all(version(name) == pin for name, pin in pins)
    except PackageNotFoundError:
        return False


def _products(data: Path, out: Path) -> dict[str, bytes]:
    """The report's files by name: data/*, figures/* and README.md (not figures/viewer/:
    the web viewer's screenshots, machine-dependent, from `nox -s screenshots`)."""
    files = {f"data/{p.name}": p.read_bytes() for p in data.iterdir()}
    files |= {f"figures/{p.name}": p.read_bytes() for p in (out / "figures").iterdir()
              if p.is_file()}
    return files | {"README.md": (out / "README.md").read_bytes()}


@pytest.fixture(scope="module")
def simulated_runs(tmp_path_factory) -> Path:
    """Every run of the report, simulated once for the module (the simulate stage)."""
    runs = tmp_path_factory.mktemp("report") / "runs"
    simulate_stage(runs)
    return runs


@pytest.mark.xdist_group("report-pipeline")  # one worker: the simulated runs are shared
@pytest.mark.slow(cost_s=65)  # CPU seconds: it runs first (tests/conftest.py)
def test_pipeline_rebuilds_the_committed_report_byte_for_byte(simulated_runs, tmp_path,
                                                               monkeypatch):
    """simulate, then analyze and write from runs/ alone (simulation disabled): the files are
    the committed reports/ byte for byte, so the report is deterministic across processes
    and machines and reports/ is what `nox -s report` regenerates. In an environment other
    than the pinned one (``nox -s tests-latest``) the committed bytes need not hold: there
    the check is a second analyze and write in a separate process, giving the same bytes."""
    import subprocess
    import sys

    from ehvs_analysis import simulation

    runs = simulated_runs
    data, out = tmp_path / "data", tmp_path / "reports"
    data.mkdir()
    for f in INPUT_FILES:
        shutil.copy(f, data)
    pinned = _pinned_environment()
    if not pinned:
        script = ("import sys; from pathlib import Path; "
                  "from ehvs_analysis.report.pipeline import analyze_stage, write_stage; "
                  "r, d, o = map(Path, sys.argv[1:]); analyze_stage(r, d); write_stage(r, d, o)")
        data1, out1 = tmp_path / "data1", tmp_path / "reports1"
        shutil.copytree(data, data1)
        other = subprocess.Popen([sys.executable, "-c", script, str(runs), str(data1),
                                  str(out1)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)

    def no_simulation(*args, **kwargs):
        raise AssertionError("the analyze and write stages must read runs/, not simulate")

    monkeypatch.setattr(simulation, "engine_one", no_simulation)
    try:
        analyze_stage(runs, data)
        readme = write_stage(runs, data, out)
    finally:
        if not pinned:
            _, err = other.communicate(timeout=900)
    got = _products(data, out)
    if pinned:
        expected = _products(REPORTS / "data", REPORTS)
    else:
        assert other.returncode == 0, err.decode()[-2000:]
        expected = _products(data1, out1)
    assert sorted(got) == sorted(expected)
    differ = [name for name in sorted(got) if got[name] != expected[name]]
    assert not differ, f"not byte for byte the {'committed' if pinned else 'other'} report: " \
        f"{differ} (nox -s report regenerates reports/)"

    # Every claim has a verdict from the allowed three, and the table is in the report.
    text = readme.read_text()
    claims = json.loads((data / "claims.json").read_text())["claims"]
    assert len(claims) >= 7
    assert {c["verdict"] for c in claims} <= {"holds", "does not hold", "depends on tuning"}
    assert "## The paper's claims" in text
    for case in ("constant", "reference-change", "torque-step"):
        assert f"figures/case-{case}.png" in text
    products = {p.stem: json.loads(p.read_bytes()) for p in data.glob("*.json")}
    assert _claims_of(products) == products["claims"]


def _claims_of(data: dict) -> dict:
    """The claims' JSON form computed from the other products' JSON forms."""
    return rounded(json_form(claims.compute(None, read_products(data))))


HELLO_STUDY = '''"""A throwaway study: how many claims the report judges."""

from __future__ import annotations

from dataclasses import dataclass

from .base import Study


@dataclass(frozen=True, kw_only=True)
class Hello:
    claims: int
    share_held: float


def compute(runs, done):
    verdicts = [c.verdict for c in done["claims"].claims]
    return Hello(claims=len(verdicts), share_held=verdicts.count("holds") / len(verdicts))


def section(product, page):
    return f"## Hello\\n\\n{product.claims} claims judged, {product.share_held:.0%} hold.\\n"


STUDY = Study(name="hello", title="Hello", product=Hello, compute=compute, section=section,
              after=("claims",))
'''


@pytest.mark.xdist_group("report-pipeline")
@pytest.mark.slow(cost_s=40)
def test_a_new_study_is_one_module_and_its_line_in_studies(simulated_runs, tmp_path):
    """As the README's "How to add a study" says: in a copy of the package, one new module
    under report/studies/ and its line in STUDIES; the analyze stage writes its data file
    (named after it) and the write stage puts its section in the report, before the
    reproducibility."""
    import subprocess
    import sys

    pkg = tmp_path / "pkg"
    shutil.copytree(REPORTS.parent / "ehvs_analysis", pkg / "ehvs_analysis",  # keeps the mtimes
                    ignore=shutil.ignore_patterns("__pycache__"))
    # The package's numba cache too, where it is beside the sources (not under NUMBA_CACHE_DIR):
    # the compiled loops' files are unchanged, so the copy loads them instead of compiling
    # them all again (numba checks an entry against its source file's time stamp and size).
    cache = REPORTS.parent / "ehvs_analysis" / "__pycache__"
    (pkg / "ehvs_analysis" / "__pycache__").mkdir()
    for f in cache.glob("*.nb[ic]") if cache.is_dir() else ():
        shutil.copy2(f, pkg / "ehvs_analysis" / "__pycache__" / f.name)
    studies = pkg / "ehvs_analysis" / "report" / "studies"
    (studies / "hello.py").write_text(HELLO_STUDY)
    init = studies / "__init__.py"
    text = init.read_text()
    assert "    tuning_study.STUDY,\n)" in text and "    gamma_sweep,\n" in text
    init.write_text(text.replace("    gamma_sweep,\n", "    gamma_sweep,\n    hello,\n")
                        .replace("    tuning_study.STUDY,\n)", "    tuning_study.STUDY,\n    hello.STUDY,\n)"))
    data, out = tmp_path / "data", tmp_path / "reports"
    shutil.copytree(REPORTS / "data", data)
    env = {**__import__("os").environ, "PYTHONPATH": str(pkg)}
    # Both stages by the command's own entry point, in one process of the copy (one start-up
    # instead of two); each stage's exit status is checked, and the process's.
    runs = ["--runs", str(simulated_runs)]
    # The estimation study's analyze stage writes the estimates beside the runs that the
    # write stage reads: run here too, the test does not rely on another test having run it.
    stages = [["analyze", *runs, "--data", str(data), "--study", "hello", "estimation"],
              ["write", *runs, "--data", str(data), "--out", str(out)]]
    script = ("import json, sys; import ehvs_analysis.report.pipeline as p; "
              "assert p.__file__.startswith(sys.argv[1]), p.__file__; "
              "codes = [p.main(stage) for stage in json.loads(sys.argv[2])]; "
              "print(json.dumps(codes)); sys.exit(max(codes))")
    done = subprocess.run([sys.executable, "-c", script, str(pkg), json.dumps(stages)], env=env,
                          cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(done.stdout.strip().splitlines()[-1]) == [0, 0]
    claims = json.loads((data / "claims.json").read_text())["claims"]
    held = sum(c["verdict"] == "holds" for c in claims)
    assert json.loads((data / "hello.json").read_text()) == {
        "claims": len(claims), "share_held": float(f"{held / len(claims):.4g}")}
    page = (out / "README.md").read_text()
    expected = f"## Hello\n\n{len(claims)} claims judged, {held / len(claims):.0%} hold.\n"
    assert expected in page
    assert page.index("## Tuning every family") < page.index(expected) < page.index(
        "## Reproducibility")



def _png_is_whole(data: bytes) -> bool:
    """Whether ``data`` is a complete PNG: the signature, then chunks whose CRCs hold, the
    last one IEND, nothing after it."""
    import struct
    import zlib

    if not data.startswith(b"\x89PNG\r\n\x1a\n"):
        return False
    i = 8
    while i + 12 <= len(data):
        (n,) = struct.unpack(">I", data[i:i + 4])
        kind, body = data[i + 4:i + 8], data[i + 8:i + 8 + n]
        if len(body) != n or data[i + 8 + n:i + 12 + n] != struct.pack(
                ">I", zlib.crc32(kind + body)):
            return False
        i += 12 + n
        if kind == b"IEND":
            return i == len(data)
    return False


def test_png_is_whole_refuses_a_cut_or_damaged_figure():
    good = (REPORTS / "figures" / "case-constant.png").read_bytes()
    assert _png_is_whole(good)
    assert not _png_is_whole(good[:len(good) // 2]) and not _png_is_whole(good[:-1])
    assert not _png_is_whole(good + b"\0")
    damaged = bytearray(good)
    damaged[len(good) // 2] ^= 0xFF
    assert not _png_is_whole(bytes(damaged))


@pytest.mark.xdist_group("report-pipeline")
@pytest.mark.slow
def test_sigterm_to_the_write_stage_leaves_whole_figures_and_no_partial_file(simulated_runs,
                                                                               tmp_path):
    """SIGTERM to ``python -m ehvs_analysis.report write`` once its first figure is under
    its name (the event waited for, with a bound): exit 143 with one line naming the signal;
    no temporary (``.NAME.XXXX.partial``) anywhere under the output; every figure written
    a whole PNG, the first the committed one byte for byte (in the pinned environment);
    no page (``README.md`` comes after every figure)."""
    import os
    import subprocess
    import sys

    from test_signals import _sigterm_when, leftovers

    data, out = tmp_path / "data", tmp_path / "reports"
    shutil.copytree(REPORTS / "data", data)
    figures = out / "figures"
    env = dict(os.environ, PYTHONPATH=str(REPORTS.parent))
    proc = subprocess.Popen([sys.executable, "-m", "ehvs_analysis.report", "write", "--runs",
                             str(simulated_runs), "--data", str(data), "--out", str(out)],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    err = _sigterm_when(proc, lambda: figures.is_dir() and any(
        p.suffix == ".png" for p in figures.iterdir()), "no figure was written", poll_s=0.005)
    assert proc.returncode == 143, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        "python -m ehvs_analysis.report: interrupted by SIGTERM"), err
    assert leftovers(tmp_path) == []
    written = sorted(figures.glob("*.png"))
    assert written and not (out / "README.md").exists()
    for f in written:
        assert _png_is_whole(f.read_bytes()), f.name
    first = figures / "case-constant.png"  # the report's first figure (the metrics section)
    assert first in written
    if _pinned_environment():
        assert first.read_bytes() == (REPORTS / "figures" / first.name).read_bytes()

def _committed_data() -> dict:
    d = REPORTS / "data"
    return {name: json.loads((d / f"{name}.json").read_text())
            for name in ("metrics", "torque_learning", "lyapunov", "adaptation", "margins",
                         "gamma_sweep", "chattering")}


def _verdicts(data: dict) -> list[str]:
    return [c["verdict"] for c in _claims_of(data)["claims"]]


def test_each_claim_rule_flips_at_its_threshold():
    """Fast, no simulation: the committed data with one number moved across a rule's
    threshold changes that claim's verdict, and only that one."""
    import copy

    base = _committed_data()
    v0 = _verdicts(base)
    assert v0 == ["holds", "holds", "does not hold", "holds", "holds", "holds", "holds",
                  "depends on tuning", "holds", "does not hold", "does not hold", "holds"]

    def verdict(edit, i: int) -> str:
        """Claim i's verdict after ``edit``; every other claim's must be unchanged."""
        data = copy.deepcopy(base)
        edit(data)
        v = _verdicts(data)
        assert v[:i] + v[i + 1:] == v0[:i] + v0[i + 1:]
        return v[i]

    m = "metrics"

    def seg(data, run, kind, i=0):
        return [s for s in data[m][run]["segments"] if s["kind"] == kind][i]

    def track(pct):
        return lambda d: d[m]["constant/pid.mcap"].update(final_error_pct=pct)

    assert verdict(track(0.49), 0) == "holds"
    assert verdict(track(0.51), 0) == "does not hold"

    def slower_pid_rise(d):  # PI rising slower than DSC everywhere: DSC faster holds
        for case in ("constant", "reference-change"):
            for s in d[m][f"{case}/pid.mcap"]["segments"]:
                if s["kind"] == "reference":
                    s["rise_time_s"] = 1.0
    assert verdict(slower_pid_rise, 2) == "holds"

    def slower_dsc_settling(d):  # one DSC step settling after the PI's: depends on tuning
        seg(d, "constant/dsc.mcap", "reference").update(settling_time_s=1.0)
    assert verdict(slower_dsc_settling, 1) == "depends on tuning"

    def os_third(factor):
        return lambda d: seg(d, "constant/dsc.mcap", "reference").update(
            overshoot_pct=factor * seg(d, "constant/pid.mcap", "reference")["overshoot_pct"])
    assert verdict(os_third(0.33), 3) == "holds"
    assert verdict(os_third(0.34), 3) == "depends on tuning"

    def recovery(t):
        return lambda d: seg(d, "torque-step/pid.mcap", "torque").update(recovery_10pct_s=t)
    assert verdict(recovery(0.5), 4) == "holds"
    assert verdict(recovery(0.51), 4) == "does not hold"

    def peak(x):
        return lambda d: seg(d, "torque-step/pid.mcap", "torque").update(peak_deviation_rad_s=x)
    adaptive_peak = seg(base, "torque-step/adaptive-dsc.mcap", "torque")["peak_deviation_rad_s"]
    assert verdict(peak(adaptive_peak * 0.99), 5) == "does not hold"

    def learned(x):
        return lambda d: d["torque_learning"]["adaptive-dsc"].update(final_torque_hat_nm=x)
    assert verdict(learned(-1.387), 6) == "holds"
    assert verdict(learned(-1.385), 6) == "does not hold"

    def ungated(pct):  # the paper's law at every gamma of the sweep
        def edit(d):
            for r in d["gamma_sweep"]["rows"]:
                r.update(final_error_pct=pct, startup_overshoot_pct=5.0)
        return edit
    assert verdict(ungated(0.49), 7) == "holds"
    assert verdict(ungated(0.51), 7) == "does not hold"

    def sign_rms(x):
        def edit(d):
            row = next(r for r in d["chattering"]["rows"]
                       if r["switching"] == "sign" and r["scenario"] == "constant")
            row["omega_rms_error_steady_rad_s"] = x
        return edit
    assert verdict(sign_rms(0.19), 8) == "holds"  # 0.475 % of 40 rad/s
    assert verdict(sign_rms(0.21), 8) == "does not hold"

    def no_growth(key):
        def edit(d):
            for r in d["lyapunov"]["rows"]:
                if key in r:
                    r[key] = 0.0
        return edit
    assert verdict(no_growth("dv_dt_positive_fraction"), 9) == "holds"
    assert verdict(no_growth("dva_dt_positive_fraction"), 10) == "holds"

    def kf_final(pct):
        return lambda d: d[m]["torque-step/kf-dsc.mcap"].update(final_error_pct=pct)
    assert verdict(kf_final(0.49), 11) == "holds"
    assert verdict(kf_final(0.51), 11) == "does not hold"

# --- The report's gamma sweep of the paper's ungated law and the sample-rate study, against ---

# gamma -> (start-up overshoot %, final error %) of the independent re-run; None: not given.
REVIEW = {0.3: (57.6, None), 0.03: (55.0, None), 0.01: (9.9, 0.04), 0.003: (3.8, None)}


@pytest.fixture(scope="module")
def sweep():
    runs = {sr.relpath: simulate(config=sr.config) for sr in gamma_sweep.runs()}
    return json_form(gamma_sweep.compute(runs, {}))


def test_ungated_law_over_gamma_matches_the_independent_rerun(sweep):
    rows = {r["gamma"]: r for r in sweep["rows"]}
    assert set(rows) == set(REVIEW)
    for g, (os_pct, final) in REVIEW.items():
        assert rows[g]["startup_overshoot_pct"] == pytest.approx(os_pct, abs=0.6), g
        if final is not None:
            assert rows[g]["final_error_pct"] == pytest.approx(final, abs=0.02), g
    p = PlantParams()
    for g, tau in ((0.01, 1.5), (0.003, 5.0)):
        assert rows[g]["learning_time_constant_s"] == pytest.approx(tau, rel=0.05)
        assert rows[g]["learning_time_constant_s"] == pytest.approx(
            p.inertia_kg_m2 ** 2 * 800.0 / (g * 0.6), rel=1e-12)


def test_retuned_layer_runs_at_2_khz_and_1_khz_is_judged_on_a_window():
    runs = {sr.relpath: simulate(config=sr.config) for sr in sample_rate.runs()
            if "phi3" in sr.relpath or sr.relpath.startswith("studies/sample-rate/1000hz/dsc")}
    data = json_form(sample_rate.compute(runs, {}))
    retuned = next(r for r in data["rows"]
                   if r["controller"] == "dsc" and r["phi_3_m2"] == RETUNED_PHI3_M2)
    assert retuned["rate_hz"] == 2000
    assert retuned["u_total_variation_v"] == pytest.approx(42.0, rel=0.03)
    assert retuned["startup_overshoot_pct"] == pytest.approx(2.4, abs=0.1)
    assert retuned["startup_settling_s"] == pytest.approx(0.057, abs=0.001)
    assert retuned["window_max_error_pct"] < 0.5
    slow = next(r for r in data["rows"] if r["rate_hz"] == 1000)
    # A limit cycle: the window's worst sample is far outside the rule whatever the last one.
    assert slow["window_max_error_pct"] > 2 * slow["window_mean_error_pct"]
    assert slow["window_max_error_pct"] > 0.5
    assert data["linear"]["default"]["linear_limit_hz"] == pytest.approx(4480.0, rel=0.005)

# --- Figure labels against the data they draw. ---

# channel -> (unit in a label, factor from the run's SI value)
UNITS = {"rad/s": 1.0, "V": 1.0, "N m": 1.0}


@pytest.fixture(scope="module")
def case_runs():
    sc = dataclasses.replace(SCENARIOS["torque-step"], duration_s=0.4,
                             torque_steps=((0.0, -0.7), (0.2, -1.4)))
    return {c: simulate(sc, c) for c in ("pid", "dsc", "adaptive-dsc")}


def lines_of(ax):
    return [(ln.get_label(), np.asarray(ln.get_xdata(), float), np.asarray(ln.get_ydata(), float))
            for ln in ax.get_lines()]


def _matches(x, y, t, values):
    idx = np.searchsorted(t, x)
    return idx.size > 0 and np.all(idx < t.size) and np.allclose(y, values[idx], rtol=0,
                                                                   atol=1e-12, equal_nan=True)


def test_case_figure_axes_draw_their_channels_in_their_units(case_runs):
    from ehvs_analysis.report.studies.metrics import plot_case

    fig = plot_case("torque-step", case_runs, {})
    axes = np.array(fig.axes).reshape(4, 2)
    rows = {  # row: ylabel, the channel each controller's line is, in the label's unit
        0: ("speed (rad/s)", "omega_rad_s"),
        2: ("valve voltage u (V)", "u_v"),
    }
    for r, (label, channel) in rows.items():
        assert axes[r, 0].get_ylabel() == label
        unit = re.search(r"\(([^),]+)", label).group(1)
        for col in range(2):
            drawn = {lbl: (x, y) for lbl, x, y in lines_of(axes[r, col])}
            for ctrl, run in case_runs.items():
                x, y = drawn[ctrl]
                assert _matches(x, y, run["t_s"], run[channel] * UNITS[unit]), (label, ctrl)
    assert axes[3, 0].get_ylabel() == "torque (N m)"
    first = next(iter(case_runs.values()))
    for col in range(2):
        drawn = {lbl: (x, y) for lbl, x, y in lines_of(axes[3, col])}
        assert _matches(*drawn["true T_L"], first["t_s"], first["torque_nm"])
        assert axes[3, col].get_xlabel() == "time (s)"
        x, _ = drawn["true T_L"]
        assert x.min() >= 0.0 and x.max() <= first.scenario.duration_s  # seconds, not ms


def test_estimates_figure_title_states_the_runs_noise_and_the_band_is_labelled():
    from ehvs_analysis.estimation import estimate_torque
    from ehvs_analysis.report.studies.estimation import plot_estimates

    sc = dataclasses.replace(SCENARIOS["torque-step"], duration_s=0.4,
                             torque_steps=((0.0, -0.7), (0.2, -1.4)),
                             omega_noise_std_rad_s=0.1, pressure_noise_std_pa=5e4)
    run = simulate(sc, "adaptive-dsc")
    fig = plot_estimates(run, {"kf": estimate_torque(run, "kf")}, zoom_s=0.1)
    top, zoom = fig.axes[:2]
    m = re.search(r"σω = ([\d.e+-]+) rad/s, σp = ([\d.e+-]+) kPa", top.get_title())
    assert m, top.get_title()
    assert float(m.group(1)) == pytest.approx(sc.omega_noise_std_rad_s)
    assert float(m.group(2)) * 1e3 == pytest.approx(sc.pressure_noise_std_pa)  # kPa means kPa
    assert top.get_ylabel() == zoom.get_ylabel() == "torque (N m)"
    drawn = {lbl: (x, y) for lbl, x, y in lines_of(top)}
    assert _matches(*drawn["true torque"], run["t_s"], run["torque_nm"])
    # the grey ±5 % band is drawn in the zoom, and its legend is there
    assert [t.get_text() for t in zoom.get_legend().get_texts()] == ["±5 % of the true torque"]
    assert "±2σ" in top.get_title() and "each estimate" in top.get_title()
