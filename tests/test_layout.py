"""The package's shape: no import cycle, the report application on top, a true Layout section."""

from __future__ import annotations

from pathlib import Path

import grimp
import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def graph():
    return grimp.build_graph("ehvs_analysis", cache_dir=None)


def _cycle(graph) -> list[str] | None:
    """A cycle of module imports (each module imports the next), or None. Imports of the
    root package itself (``from .. import x``) are left out: every module is inside it."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph.find_modules_directly_imported_by(m)):
            if n == "ehvs_analysis":
                continue
            if state.get(n) == 1:
                return [*stack[stack.index(n):], n]
            if n not in state and (found := visit(n)):
                return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph.modules):
        if m not in state and (found := visit(m)):
            return found
    return None


def test_no_import_cycle_anywhere_in_the_package(graph):
    assert _cycle(graph) is None


def test_the_cycle_finder_finds_a_planted_cycle(graph):
    graph.add_import(importer="ehvs_analysis.model.params", imported="ehvs_analysis.run",
                     line_number=1, line_contents="planted")
    try:
        assert _cycle(graph) is not None
    finally:
        graph.remove_import(importer="ehvs_analysis.model.params", imported="ehvs_analysis.run")


def test_nothing_outside_the_report_application_imports_it(graph):
    app = {m for m in graph.modules if m == "ehvs_analysis.report" or m.startswith("ehvs_analysis.report.")}
    for m in sorted(graph.modules - app - {"ehvs_analysis"}):
        assert not (graph.find_modules_directly_imported_by(m) & app), m


def test_no_module_imports_another_modules_private_name():
    """``from .x import _name`` across modules is a private name made shared: make it public
    (tests may reach private names; the package may not)."""
    import ast

    found = []
    for path in sorted((ROOT / "ehvs_analysis").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").startswith(
                    "ehvs_analysis")):
                found += [f"{path.relative_to(ROOT)}: {a.name}" for a in node.names
                          if a.name.startswith("_") and not a.name.startswith("__")]
    assert found == []


def test_readme_layout_lists_every_file_of_the_package():
    """The README's Layout section names each module of the package, and nothing that is gone."""
    text = (ROOT / "README.md").read_text()
    section = text.split("\n## Layout", 1)[1].split("\n## ", 1)[0]
    tree = section.split("```\n", 2)[1]
    listed, folders = set(), []
    for line in tree.splitlines()[1:]:  # below "ehvs_analysis/"
        depth = (len(line) - len(line.lstrip())) // 2 - 1
        name = line.split()[0]
        folders[depth:] = [name.rstrip("/")] if name.endswith("/") else []
        if name.endswith(".py"):
            listed.add("/".join([*folders[:depth], name]))
    pkg = ROOT / "ehvs_analysis"
    files = {p.relative_to(pkg).as_posix() for p in pkg.rglob("*.py") if "__pycache__" not in p.parts}
    assert files - listed == set(), "not in the README's Layout"
    assert listed - files == set(), "in the README's Layout, but not in the package"


def test_public_api_is_small_and_lazy_names_are_visible():
    import subprocess
    import sys
    from importlib import metadata

    import ehvs_analysis

    assert 20 <= len(ehvs_analysis.__all__) <= 26
    assert set(ehvs_analysis.__all__) <= set(dir(ehvs_analysis))
    for name in ehvs_analysis.__all__:
        assert getattr(ehvs_analysis, name) is not None, name
    assert ehvs_analysis.__version__ == metadata.version("ehvs-analysis")
    # The lazy names are not imported by `import ehvs_analysis` (python-control, filterpy).
    code = "import sys, ehvs_analysis; print('control' in sys.modules, 'filterpy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_typed_results_round_trip_through_their_json():
    """What the analyze stage writes (json_safe of a dataclass) reads back as that dataclass."""
    import dataclasses
    import json

    from ehvs_analysis import SCENARIOS, simulate
    from ehvs_analysis.analysis.metrics import RunMetrics, compute_metrics
    from ehvs_analysis.io.json_safe import from_json, json_safe
    from ehvs_analysis.report.studies import GammaSweepRow

    sc = dataclasses.replace(SCENARIOS["torque-step"], duration_s=0.3,
                             torque_steps=((0.0, -0.7), (0.2, -1.4)))
    m = compute_metrics(simulate(sc, "pid"))
    back = from_json(RunMetrics, json.loads(json.dumps(m.to_dict())))
    assert back.segments[1].kind == "torque"
    assert json_safe(dataclasses.asdict(back)) == m.to_dict()
    row = GammaSweepRow(run="r", gamma=0.3, startup_overshoot_pct=float("nan"),
                        final_error_pct=1.0, torque_hat_min_nm=-2.0, torque_hat_at_step_nm=-1.0,
                        time_to_5pct_s=None, learning_time_constant_s=0.05,
                        peak_deviation_rad_s=0.4)
    again = from_json(GammaSweepRow, json.loads(json.dumps(json_safe(dataclasses.asdict(row)))))
    assert again.time_to_5pct_s is None and again.startup_overshoot_pct != again.startup_overshoot_pct
    assert dataclasses.replace(again, startup_overshoot_pct=0.0) == dataclasses.replace(
        row, startup_overshoot_pct=0.0)
    # A row with optional fields: None stays None, and the lyapunov row's adaptive-only
    # fractions, None for a non-adaptive controller, are left out of its JSON.
    from ehvs_analysis.report.studies import LyapunovEpisode, LyapunovRow, LyapunovStudy

    ly = LyapunovStudy(rows=(LyapunovRow(
        run="r", controller="dsc", scenario="s", dv_dt_positive_fraction=0.01,
        dv_dt_positive_fraction_scaled=0.02, dv_dt_positive_fraction_transients=None,
        dv_dt_positive_fraction_steady=0.0, v_share_x1=0.1, v_share_x2=0.9, v_share_x3=0.0,
        episodes=(LyapunovEpisode(start_s=0.05, duration_s=0.001, growth=2.0,
                                  growth_of_peak=0.1),)),), transient_window_s=0.2)
    text = json.dumps(ly.to_dict())
    assert "dva_dt_positive_fraction" not in text
    assert from_json(LyapunovStudy, json.loads(text)) == ly


def _products():
    """(data file, how the report reads it typed, how the analyze stage writes the typed
    form) for each typed product."""
    from dataclasses import asdict

    from ehvs_analysis.io.json_safe import from_json
    from ehvs_analysis.report import claims, linear_study, studies, sweep_study, tuning_study
    from ehvs_analysis.report import estimation_study as est

    def by_key(items):
        return {k: asdict(v) for k, v in items.items()}

    return [
        ("claims", lambda d: from_json(claims.ClaimsStudy, d), lambda p: p.to_dict()),
        ("chattering", lambda d: from_json(studies.ChatteringStudy, d), lambda p: p.to_dict()),
        ("adaptation", lambda d: from_json(studies.AdaptationStudy, d), lambda p: p.to_dict()),
        ("gamma_sweep", lambda d: from_json(studies.GammaSweepStudy, d), lambda p: p.to_dict()),
        ("lyapunov", lambda d: from_json(studies.LyapunovStudy, d), lambda p: p.to_dict()),
        ("margins", lambda d: from_json(linear_study.MarginsStudy, d), lambda p: p.to_dict()),
        ("provenance", lambda d: from_json(studies.Provenance, d), lambda p: p.to_dict()),
        ("robustness", lambda d: from_json(studies.RobustnessStudy, d), lambda p: p.to_dict()),
        ("sample_rate", lambda d: from_json(studies.SampleRateStudy, d), lambda p: p.to_dict()),
        ("sweep", lambda d: from_json(sweep_study.SweepStudy, d), lambda p: p.to_dict()),
        ("tuning_study", lambda d: from_json(tuning_study.TuningStudy, d),
         lambda p: p.to_dict()),
        ("noise_study", lambda d: from_json(est.NoiseStudy, d), lambda p: p.to_dict()),
        ("estimation", lambda d: {rel: est.read_comparison(c) for rel, c in d.items()},
         lambda p: {rel: by_key(c) for rel, c in p.items()}),
        ("kf_dsc", est.read_kf_dsc, by_key),
    ]


@pytest.mark.parametrize("name, read, written", _products(),
                         ids=lambda x: x if isinstance(x, str) else "")
def test_committed_products_read_back_typed_and_write_again_as_themselves(name, read, written):
    """Each committed ``reports/data/NAME.json`` read as its dataclasses and written again
    the analyze stage's way (then `rounded`) is the same JSON: no field lost or added."""
    import json

    from ehvs_analysis.report.studies import rounded

    committed = json.loads((ROOT / "reports" / "data" / f"{name}.json").read_text())
    assert rounded(written(read(committed))) == committed
