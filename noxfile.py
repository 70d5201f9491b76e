"""Sessions of ehvs-analysis: tests, lint, and the report pipeline simulate -> analyze -> report.

All sessions share one virtual environment, ``.nox/ehvs-env``, installed from
``constraints.txt`` (the pinned versions the committed report was built with) and
reinstalled only when ``pyproject.toml`` or ``constraints.txt`` change. That keeps
``nox -s report`` to one install, and makes another machine rebuild the same numbers.
"""

from __future__ import annotations

import hashlib
import importlib.util
import sys
from pathlib import Path

import nox

ROOT = Path(__file__).parent
ENV = ROOT / ".nox" / "ehvs-env"
RUNS = "runs"
DATA = "reports/data"

nox.options.sessions = ["lint", "tests"]

# numpy's and OpenBLAS's AVX-512 kernels round differently from their AVX2 ones: every
# session's processes get the AVX2 kernels, so the report rebuilds the same bits on any
# x86-64 machine. The package's own rule (ehvs_analysis/_cpu.py, which imports only the
# standard library) is run from its file, since nox's Python has no ehvs installed.
_spec = importlib.util.spec_from_file_location("_ehvs_cpu", ROOT / "ehvs_analysis" / "_cpu.py")
_spec.loader.exec_module(importlib.util.module_from_spec(_spec))

nox.options.default_venv_backend = "none"


def _env(session: nox.Session) -> str:
    """Create or reuse the shared environment; return its python."""
    bindir = "Scripts" if sys.platform == "win32" else "bin"
    python = str(ENV / bindir / "python")
    stamp = ENV / ".ehvs-stamp"
    key = hashlib.sha256(
        (ROOT / "pyproject.toml").read_bytes() + (ROOT / "constraints.txt").read_bytes()
    ).hexdigest()
    if not (stamp.exists() and stamp.read_text() == key and Path(python).exists()):
        session.log(f"installing the pinned environment into {ENV} (once)")
        session.run(sys.executable, "-m", "venv", "--clear", str(ENV), external=True)
        session.run(python, "-m", "pip", "install", "-q", "--upgrade", "pip", external=True)
        session.run(python, "-m", "pip", "install", "-q", "-c", "constraints.txt",
                    "-e", ".[test,lint]", external=True)
        stamp.write_text(key)
    return python


@nox.session
def tests(session: nox.Session) -> None:
    """Run the test suite on every core (slow end-to-end tests included; ``-- -m 'not slow'``
    skips them; any arguments replace the defaults)."""
    python = _env(session)
    defaults = ["-q", "-n", "auto", "--dist", "loadgroup"]
    session.run(python, "-m", "pytest", *(session.posargs or defaults), external=True)


@nox.session(name="tests-latest")
def tests_latest(session: nox.Session) -> None:
    """Run the suite against the newest versions ``pyproject.toml``'s bounds allow.

    A fresh environment of its own, ``.nox/latest-env``, installed without
    ``constraints.txt`` (``--upgrade-strategy eager``), so a release inside the bounds
    that breaks ehvs shows here before a user finds it; the versions used are logged.
    """
    bindir = "Scripts" if sys.platform == "win32" else "bin"
    venv = ROOT / ".nox" / "latest-env"
    python = str(venv / bindir / "python")
    session.run(sys.executable, "-m", "venv", "--clear", str(venv), external=True)
    session.run(python, "-m", "pip", "install", "-q", "--upgrade", "pip", external=True)
    session.run(python, "-m", "pip", "install", "-q", "--upgrade", "--upgrade-strategy", "eager",
                "-e", ".[test]", external=True)
    session.run(python, "-m", "pip", "list", "--format=freeze", "--exclude-editable",
                external=True)
    session.run(python, "-m", "pytest", *(session.posargs or ["-q"]), external=True)


@nox.session
def mutants(session: nox.Session) -> None:
    """Hand-written mutants (tests/mutants/mutants.toml), each a plausible slip made in a copy
    of the repository, against the tests: the score and the survivors into reports/mutants.md.

    Run by hand, not in CI nor in ``tests``: it runs each mutant's own tests (about half a
    minute each on 2 cores). ``-- --only ID ...`` runs some (no report); ``-- --suite``
    also runs a mutant that survives its own tests against the fast suite (minutes each).
    """
    python = _env(session)
    session.run(python, "tests/mutants/run.py", *session.posargs, external=True)


@nox.session
def lint(session: nox.Session) -> None:
    """Ruff over the package, tests, benchmarks and this file; the import layers (import-linter)."""
    python = _env(session)
    session.run(python, "-m", "ruff", "check", "ehvs_analysis", "tests", "benchmarks",
                "noxfile.py", external=True)
    bindir = Path(python).parent
    session.run(str(bindir / "lint-imports"), "--no-cache", external=True)


@nox.session
def simulate(session: nox.Session) -> None:
    """Simulate every paper case with every controller, and the studies' runs, into runs/."""
    python = _env(session)
    session.log("simulating the paper cases x controllers and the studies' runs into runs/")
    session.run(python, "-m", "ehvs_analysis.report", "simulate", "--runs", RUNS, external=True)


@nox.session(requires=["simulate"])
def analyze(session: nox.Session) -> None:
    """Every study's product (ehvs_analysis.report.studies.STUDIES) from runs/ into reports/data/."""
    python = _env(session)
    session.log("reading runs/ back: each study of STUDIES -> reports/data/NAME.json")
    session.run(python, "-m", "ehvs_analysis.report", "analyze", "--runs", RUNS,
                "--data", DATA, external=True)


@nox.session(requires=["analyze"])
def report(session: nox.Session) -> None:
    """Write reports/README.md and its figures from runs/ and reports/data/ alone."""
    python = _env(session)
    session.log("drawing figures and writing reports/README.md from runs/ and reports/data/")
    session.run(python, "-m", "ehvs_analysis.report", "write", "--runs", RUNS, "--data", DATA,
                "--out", "reports", external=True)


@nox.session
def tune(session: nox.Session) -> None:
    """Tune every controller family over five seeds, to convergence, on a growing plant set;
    validate the fronts on 1,024 held-out plants; write reports/data/tuning.json and
    tuning_assessments.json, and the fronts checked again with fresh seeds into
    tuning_recheck.json (`-- --recheck-only`: that alone, from the committed tuning.json).

    Not part of ``report``, which reads the committed files. Resumable: checkpoints under
    runs/tuning/ are replayed. ``-- --scheduler tcp://HOST:PORT`` evaluates on a dask cluster.
    """
    python = _env(session)
    session.log("tuning pid, dsc, adaptive-dsc, kf-dsc over 5 seeds (checkpoints in runs/tuning/)")
    session.run(python, "-m", "ehvs_analysis.report.tune", "--out", f"{DATA}/tuning.json",
                "--checkpoints", f"{RUNS}/tuning", *session.posargs, external=True)


@nox.session
def sensitivity(session: nox.Session) -> None:
    """Sobol indices of the report's sweep, the half-range set and the remedies into
    reports/data/sobol.json and reports/data/sensitivity.json.

    Not part of ``report``, which reads the committed files. ``-- --base N`` sets the
    design's base points ((d + 2) N plants); sweeps go to runs/sensitivity/ (resumable).
    """
    python = _env(session)
    session.log("Sobol design, half-range set and remedies of the report's sweep")
    session.run(python, "-m", "ehvs_analysis.sweep.failure_study", "--spec",
                f"{DATA}/robustness-sweep.toml", "--runs", f"{RUNS}/sensitivity", "--data", DATA,
                *session.posargs, external=True)


def _targets_module():
    """benchmarks/targets.py (standard library only), loaded from its file."""
    spec = importlib.util.spec_from_file_location("_ehvs_targets", ROOT / "benchmarks" / "targets.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


BENCHMARK_MD = ROOT / "reports" / "benchmark.md"
BENCHMARK_FIGURES = ROOT / "reports" / "benchmark.json"
"""The figures of the last ``nox -s benchmark`` that its targets table shows."""
MILLION_RECORD = ROOT / "reports" / "benchmark-million.json"
"""The last ``nox -s benchmark-million`` record (its commit inside)."""


def _load_json(path: Path) -> dict | None:
    import json

    return json.loads(path.read_text()) if path.exists() else None


@nox.session
def benchmark(session: nox.Session) -> None:
    """Time the engine, the closed loop, the sweeps and the filters side by side; write
    reports/benchmark.md, its targets table first (issue 20's targets as shares of their
    budgets) and the million-run record of ``nox -s benchmark-million`` last.

    Timings depend on the machine, so they live outside the deterministic report.
    """
    import json
    import os
    import tempfile

    targets = _targets_module()
    python = _env(session)
    load0 = os.getloadavg()[0]
    ticks = [targets.cpu_ticks()]  # the host's steal over each part (the tables' noise)
    session.log("timing the lockstep engine against the engine it replaced and the floors")
    with tempfile.TemporaryDirectory() as tmp:
        engine_json = Path(tmp) / "engine.json"
        engine = session.run(python, "benchmarks/bench_engine.py", "--json", str(engine_json),
                             external=True, silent=True)
        engine_fig = json.loads(engine_json.read_text())
    ticks.append(targets.cpu_ticks())
    session.log("timing the closed loop three ways (this package, scipy, python-control)")
    text = session.run(python, "benchmarks/bench_closed_loop.py", *session.posargs,
                       external=True, silent=True)
    files = session.run(python, "benchmarks/bench_runfile.py", external=True, silent=True)
    ticks.append(targets.cpu_ticks())
    session.log("timing 10,000-run sweeps: local pool and a 2-worker dask cluster")
    sweeps = session.run(python, "benchmarks/bench_sweep.py", external=True, silent=True)
    ticks.append(targets.cpu_ticks())
    # The Kalman filters: compiled against filterpy's step per sample (issue 20).
    session.log("timing the KF, EKF and UKF: compiled and filterpy, alternating")
    filters = session.run(python, "benchmarks/bench_filters.py", external=True, silent=True)
    ticks.append(targets.cpu_ticks())
    fig = targets.figures(engine_fig, str(sweeps), str(filters))
    fig["load"] = [load0, os.getloadavg()[0]]
    fig["steal"] = {part: targets.steal_pct(a, b) for part, a, b in
                    zip(("engine", "closed loop and run files", "sweeps", "filters"), ticks,
                        ticks[1:], strict=False)}
    BENCHMARK_FIGURES.write_text(json.dumps(fig, indent=2, sort_keys=True) + "\n")
    million = _load_json(MILLION_RECORD)
    BENCHMARK_MD.write_text(
        "# Benchmarks\n\nMachine-dependent timings from `nox -s benchmark` (the million-run "
        "record from `nox -s benchmark-million`); not part of the deterministic report.\n\n"
        f"## {targets.TARGETS}\n\n" + targets.targets_table(fig, million)
        + "\n\n## Engine\n\n```\n" + str(engine).strip()
        + "\n```\n\n## Closed loop\n\n```\n" + str(text).strip()
        + "\n```\n\n## Run files\n\n```\n" + str(files).strip() + "\n```\n"
        + "\n## Sweeps\n\n```\n" + str(sweeps).strip() + "\n```\n"
        + "\n## Kalman filters\n\n```\n" + str(filters).strip() + "\n```\n"
        + f"\n## {targets.MILLION}\n\n" + targets.million_section(million)
    )
    session.log(BENCHMARK_MD.read_text())


@nox.session(name="benchmark-million")
def benchmark_million(session: nox.Session) -> None:
    """A million two-second runs through ``ehvs sweep`` on a local dask cluster (started and
    stopped by benchmarks/bench_million.py): wall time, runs/s, the client's and workers'
    peak memory, 1 -> 2 worker scaling into reports/benchmark.md's million-run record
    (and its targets table). Not in ``tests`` nor ``benchmark``: 3 minutes of both
    cores at 688c849 (8 at 687eb8a). ``-- --runs N`` runs N instead (the record then says it extrapolates).
    """
    import tempfile

    targets = _targets_module()
    python = _env(session)
    session.log("a local dask cluster on 127.0.0.1; ehvs sweep --scheduler on it")
    with tempfile.TemporaryDirectory() as tmp:
        record = Path(tmp) / "million.json"
        session.run(python, "benchmarks/bench_million.py", "--json", str(record),
                    *session.posargs, external=True)
        MILLION_RECORD.write_text(record.read_text())
    million = _load_json(MILLION_RECORD)
    text = BENCHMARK_MD.read_text() if BENCHMARK_MD.exists() else "# Benchmarks\n"
    fig = _load_json(BENCHMARK_FIGURES) or {}
    text = targets.splice(text, targets.TARGETS, targets.targets_table(fig, million),
                          after="Engine")
    BENCHMARK_MD.write_text(targets.splice(text, targets.MILLION,
                                           targets.million_section(million)))
    session.log(BENCHMARK_MD.read_text())


@nox.session
def screenshots(session: nox.Session) -> None:
    """Screenshots of the Rerun web viewer (the paper runs, a small sweep's worst runs) at
    1280x720, 1366x768, 1600x1000 and 1920x1080 into reports/figures/viewer/.

    Needs Debian's chromium (not installed from here); simulates the paper runs into runs/
    unless ``nox -s simulate`` did. Machine-dependent, so not part of ``nox -s report``.
    """
    import shutil

    python = _env(session)
    if shutil.which("chromium") is None:
        session.error("chromium is not installed; install it with: sudo apt-get install -y chromium")
    if not all((ROOT / RUNS / "torque-step" / f"{c}.mcap").is_file()
               for c in ("pid", "dsc", "adaptive-dsc")):
        session.log("no paper runs in runs/: simulating them first (nox -s simulate)")
        session.run(python, "-m", "ehvs_analysis.report", "simulate", "--runs", RUNS,
                    external=True)
    session.run(python, "-m", "ehvs_analysis.viewer.screenshots", "--runs", RUNS,
                "--out", "reports/figures/viewer", external=True)
