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


def test_readme_layers_are_the_import_linter_contract():
    """The README's numbered list of layers is the layers contract of ``pyproject.toml``,
    layer for layer, in its order, each with the same modules."""
    import re
    import tomllib

    contract = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    layers = next(c for c in contract["contracts"] if c["type"] == "layers")["layers"]
    text = (ROOT / "README.md").read_text()
    section = text.split("\n## Layout", 1)[1].split("```", 1)[0]
    listed = [line.split(". ", 1)[1] for line in section.splitlines()
              if re.match(r"\d+\. ", line)]
    assert [set(re.split(r"[\s|()]+", layer)) - {""} for layer in layers] == [
        set(item.split(", ")) for item in listed]


def test_report_modules_stay_short_and_the_writer_is_a_frame():
    """No module of the report application over 600 lines; writer.py (the page frame)
    under 400: a study that grows splits into modules of its own (margins_*, claims_*)."""
    report = ROOT / "ehvs_analysis" / "report"
    lines = {p.relative_to(report).as_posix(): len(p.read_text().splitlines())
             for p in report.rglob("*.py")}
    assert len(lines) > 20 and {k: n for k, n in lines.items() if n > 600} == {}
    assert lines["writer.py"] < 400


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
    """What the analyze stage writes (the generic JSON form of a product) reads back as that
    product: NaN in a float field as None and back, None fields marked omit_none left out."""
    import dataclasses
    import json

    from ehvs_analysis import SCENARIOS, simulate
    from ehvs_analysis.analysis.metrics import RunMetrics, compute_metrics
    from ehvs_analysis.io.json_safe import from_json, json_safe
    from ehvs_analysis.report.products import json_form, read
    from ehvs_analysis.report.studies.gamma_sweep import GammaSweepRow
    from ehvs_analysis.report.studies.lyapunov import LyapunovEpisode, LyapunovRow, LyapunovStudy

    sc = dataclasses.replace(SCENARIOS["torque-step"], duration_s=0.3,
                             torque_steps=((0.0, -0.7), (0.2, -1.4)))
    m = compute_metrics(simulate(sc, "pid"))
    back = from_json(RunMetrics, json.loads(json.dumps(m.to_dict())))
    assert back.segments[1].kind == "torque"
    assert json_safe(dataclasses.asdict(back)) == m.to_dict() == json_form(m)
    row = GammaSweepRow(run="r", gamma=0.3, startup_overshoot_pct=float("nan"),
                        final_error_pct=1.0, torque_hat_min_nm=-2.0, torque_hat_at_step_nm=-1.0,
                        time_to_5pct_s=None, learning_time_constant_s=0.05,
                        peak_deviation_rad_s=0.4)
    again = read(GammaSweepRow, json.loads(json.dumps(json_form(row))))
    assert again.time_to_5pct_s is None and again.startup_overshoot_pct != again.startup_overshoot_pct
    assert dataclasses.replace(again, startup_overshoot_pct=0.0) == dataclasses.replace(
        row, startup_overshoot_pct=0.0)
    # A row with optional fields: None stays None, and the lyapunov row's adaptive-only
    # fractions, None for a non-adaptive controller, are left out of its JSON.
    ly = LyapunovStudy(rows=(LyapunovRow(
        run="r", controller="dsc", scenario="s", dv_dt_positive_fraction=0.01,
        dv_dt_positive_fraction_scaled=0.02, dv_dt_positive_fraction_transients=None,
        dv_dt_positive_fraction_steady=0.0, v_share_x1=0.1, v_share_x2=0.9, v_share_x3=0.0,
        episodes=(LyapunovEpisode(start_s=0.05, duration_s=0.001, growth=2.0,
                                  growth_of_peak=0.1),)),), transient_window_s=0.2)
    text = json.dumps(json_form(ly))
    assert "dva_dt_positive_fraction" not in text
    assert read(LyapunovStudy, json.loads(text)) == ly


def test_resolution_rounds_a_field_to_its_decimals_then_to_its_digits():
    from dataclasses import dataclass, field

    from ehvs_analysis.report.products import json_form, resolution, rounded

    @dataclass(frozen=True)
    class Scores:
        bias_nm: float | None = field(metadata=resolution(6))
        nees: float | None = field(metadata=resolution(3, 3))
        plain: float = 0.0

    form = json_form(Scores(bias_nm=1.3e-13, nees=1.23412, plain=1.23456e-13))
    assert form == {"bias_nm": 0.0, "nees": 1.23, "plain": 1.23456e-13}
    assert rounded(json_form(Scores(bias_nm=float("nan"), nees=None))) == {
        "bias_nm": None, "nees": None, "plain": 0.0}


def test_studies_are_the_table_of_contents_and_name_every_data_file():
    """`STUDIES` is ordered, each study with a name, a title and a product type; every
    ``reports/data/*.json`` is one study's product or a declared input of one."""
    import dataclasses

    from ehvs_analysis.report.studies import STUDIES

    names = [s.name for s in STUDIES]
    assert names[0] == "claims" and len(set(names)) == len(names) == 17
    assert all(s.title and dataclasses.is_dataclass(s.product) for s in STUDIES)
    inputs = {n for s in STUDIES for n in s.inputs}
    files = {p.stem for p in (ROOT / "reports" / "data").glob("*.json")}
    assert files == set(names) | inputs
    assert inputs == {"tuning", "tuning_assessments", "tuning_recheck", "sobol", "sensitivity"}


@pytest.mark.parametrize("name", [
    "claims", "metrics", "margins", "estimation", "noise_study", "kf_dsc", "chattering",
    "lyapunov", "torque_learning", "adaptation", "gamma_sweep", "robustness", "sample_rate",
    "sweep", "sweep_failures", "tuning_study", "provenance"])
def test_committed_products_read_back_typed_and_write_again_as_themselves(name):
    """Each committed ``reports/data/NAME.json`` read as its study's product and written
    again the analyze stage's way (generic JSON form, then `rounded`) is the same JSON:
    no field lost or added, no number moved."""
    import json

    from ehvs_analysis.report.products import json_form, read, rounded
    from ehvs_analysis.report.studies import STUDIES

    study = next(s for s in STUDIES if s.name == name)
    committed = json.loads((ROOT / "reports" / "data" / f"{name}.json").read_text())
    assert rounded(json_form(read(study.product, committed))) == committed
