"""README.md and runs/README.md say what a fresh clone does.

Checked where a test can: the replay's default file name for the runs `nox -s report`
leaves in runs/torque-step/, how many there are, the rerun-sdk versions named against
pyproject.toml's bounds, the Python example's imports, and that nothing links outside
the repository.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
RUNS_README = (ROOT / "runs" / "README.md").read_text()


def test_replay_default_name_after_the_report_is_the_one_the_readme_gives():
    from ehvs_analysis.report.studies.estimation import ESTIMATED_RUNS
    from ehvs_analysis.report.studies.metrics import paper_runs
    from ehvs_analysis.viewer import default_save_path

    # What `nox -s report` writes under runs/torque-step/, as the shell glob lists it.
    folder = Path("runs/torque-step")
    names = {Path(sr.relpath).name for sr in paper_runs() if sr.relpath.startswith("torque-step/")}
    names |= {Path(r).name.replace(".mcap", ".estimates.mcap") for r in ESTIMATED_RUNS
              if r.startswith("torque-step/")}
    glob = sorted(str(folder / n) for n in names)
    runs = [n for n in names if not n.endswith(".estimates.mcap")]
    assert len(runs) == 4  # "four", not "the three paper cases"
    expected = default_save_path(glob)
    m = re.search(r"ehvs replay runs/torque-step/\*\.mcap +# -> (\S+\.rrd)", README)
    assert m and m.group(1) == str(expected) == "runs/torque-step/adaptive-dsc+dsc+kf-dsc+pid.rrd"
    assert "holds four: pid, dsc, adaptive-dsc and kf-dsc" in README


def test_the_rerun_sdk_versions_named_are_the_bounds():
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    (spec,) = [d for d in deps if d.startswith("rerun-sdk")]
    low, major, minor = re.fullmatch(r"rerun-sdk>=(\d+\.\d+),<(\d+)\.(\d+)", spec).groups()
    newest = f"{major}.{int(minor) - 1}"  # <0.47: the newest allowed minor is 0.46
    assert f"rerun-sdk {low} to {newest}" in README
    pinned = re.search(r"^rerun-sdk==(\S+)$", (ROOT / "constraints.txt").read_text(), re.M).group(1)
    assert f"built with {pinned}" in README


@pytest.mark.parametrize("text", [README, RUNS_README], ids=["README", "runs/README"])
def test_no_link_outside_the_repository(text):
    assert not re.findall(r"\]\((?!#)(?![\w./-]+(?:#[\w-]+)?\))[^)]*\)", text)
    assert not re.findall(r"https?://(?!127\.0\.0\.1)", text)
    assert "../shared" not in text and "/work/" not in text
    for target in re.findall(r"\]\(([\w./-]+)(?:#[\w-]+)?\)", text):
        base = ROOT if text is README else ROOT / "runs"
        assert (base / target).exists(), target


def test_the_python_example_imports_what_exists():
    import importlib

    block = re.search(r"```python\n(.*?)```", README, re.S).group(1)
    for module, names in re.findall(r"^from (\S+) import (.+)$", block, re.M):
        mod = importlib.import_module(module)
        for name in (n.strip() for n in names.split(",")):
            assert hasattr(mod, name), f"{module}.{name}"


def test_every_verb_and_flag_of_the_cli_is_in_the_readme_table():
    from ehvs_analysis.cli import _build_parser

    parser = _build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    for verb, p in sub.choices.items():
        rows = [ln for ln in README.splitlines() if ln.startswith(f"| `ehvs {verb}")]
        assert rows, verb
        text = " ".join(rows) + " " + README
        for action in p._actions:
            for flag in action.option_strings:
                if flag.startswith("--") and flag != "--help":
                    assert flag in " ".join(rows) or (verb == "simulate" and flag in text), \
                        f"{verb} {flag}"
    assert "ehvs --version" in README
