"""The report pipeline: ``simulate`` -> ``analyze`` -> ``write``, each a stage of its own.

``python -m ehvs_analysis.report simulate --runs runs`` writes every run the report
uses into ``runs/``; ``analyze --runs runs --data reports/data`` reads them back
from the files and writes ``reports/data/*.json``; ``write --runs runs --data
reports/data --out reports`` draws the figures and writes ``reports/README.md`` from
those files alone. The nox sessions of the same names call these stages.

Determinism: JSON is written with sorted keys and numbers rounded to 4 significant
digits (`studies.rounded`); figures are PNG without software or time stamps; no
timings, dates or commit ids go into ``reports/README.md`` or ``reports/data/``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from tqdm import tqdm

from ..errors import EhvsError
from ..io.provenance import library_versions
from ..run import Run
from .studies import (
    Provenance,
    RunProvenance,
    rounded,
)

__all__ = ["analyze_stage", "main", "simulate_stage", "write_stage"]


def _progress(items: Sequence[Any], desc: str) -> Iterable[Any]:
    # Shown in CI logs too (no TTY there), where it updates at most every 2 s.
    tty = sys.stderr.isatty()
    return tqdm(items, desc=desc, unit="step" if desc == "analyze" else "run", file=sys.stderr,
                dynamic_ncols=tty, mininterval=0.1 if tty else 2.0, leave=True)


# ---------------------------------------------------------------------------
# Stage 1: simulate


def simulate_stage(runs_dir: Path) -> list[Path]:
    """Simulate and write every study run under ``runs_dir``; return the paths."""
    from ..io.runfile import write_run
    from ..simulation import simulate
    from .runsets import all_study_runs  # the studies' run lists import every study

    todo = list({sr.relpath: sr for group in all_study_runs().values() for sr in group}.values())
    paths = []
    for sr in _progress(todo, "simulate"):
        run = simulate(config=sr.config)
        paths.append(write_run(run, sr.path(runs_dir)))
    from .sweep_study import run_robustness_sweep

    paths.append(run_robustness_sweep(runs_dir))
    return paths


# ---------------------------------------------------------------------------
# Stage 2: analyze


def _write_json(path: Path, obj: Any) -> None:
    from ..io.atomic import atomic_output  # a unique temporary: concurrent writers, signals

    text = json.dumps(rounded(obj), indent=1, sort_keys=True, allow_nan=False) + "\n"
    with atomic_output(path) as f:
        f.write(text.encode())


def analyze_stage(runs_dir: Path, data_dir: Path) -> list[Path]:
    """Reduce the run files to ``data_dir/*.json``; return the files written."""
    from ..analysis.metrics import compute_metrics
    from . import estimation_study, linear_study, sweep_study, tuning_study
    from .runsets import ESTIMATED_RUNS, all_study_runs, load_runs
    from .studies import (
        adaptation_study,
        chattering_study,
        gamma_sweep_study,
        lyapunov_study,
        robustness_study,
        sample_rate_study,
        torque_learning_study,
    )

    groups = all_study_runs()
    steps: list[tuple[str, Callable[[], Any]]] = []
    loaded: dict[str, dict[str, Run]] = {}

    def runs_of(name: str) -> dict[str, Run]:
        if name not in loaded:
            loaded[name] = load_runs(runs_dir, groups[name])
        return loaded[name]

    def paper_metrics() -> dict[str, Any]:
        return {rel: compute_metrics(r).to_dict() for rel, r in runs_of("paper").items()}

    def provenance() -> dict[str, Any]:
        rows = {}
        for name in groups:
            for rel, r in runs_of(name).items():
                rows[rel] = RunProvenance(
                    scenario=r.scenario.name, controller=r.controller.name,
                    seed=r.scenario.seed, samples=len(r), status=r.status,
                    data_sha256=r.data_hash()[:16],
                    counters=dict(sorted(r.counters.items())),
                )
        return Provenance(
            runs=rows,
            libraries=dict(library_versions(REPORT_LIBRARIES, python="minor",
                                            missing="not installed")),
            hash="SHA-256 of the channels' float64 bytes, names sorted (first 16 hex digits)",
        ).to_dict()

    def estimation() -> dict[str, Any]:
        # Offline KF / EKF / UKF on the runs' measurements; traces written beside each run
        # (FILE.estimates.mcap) for replay and the report's figure.
        from ..estimation.compare import compare_estimates
        from ..estimation.estimate import estimate_torque
        from ..estimation.files import estimates_path, write_estimates

        out = {}
        for rel in ESTIMATED_RUNS:
            group = "paper" if rel.startswith("torque-step/") else "noise"
            run = runs_of(group)[rel]
            est = {f: estimate_torque(run, f) for f in ("kf", "ekf", "ukf")}
            write_estimates(est, estimates_path(runs_dir / rel), source=rel,
                            source_sha256=run.data_hash())
            out[rel] = estimation_study.comparison_dict(compare_estimates(run, est))
        return out

    steps = [
        ("metrics", paper_metrics),
        ("margins", lambda: linear_study.margins_study(runs_of("linear"))),
        ("estimation", estimation),
        ("noise_study", lambda: estimation_study.noise_study(runs_of("noise"))),
        ("kf_dsc", lambda: estimation_study.kf_dsc_study(runs_of("kf_dsc"))),
        ("chattering", lambda: chattering_study(runs_of("chattering"))),
        ("lyapunov", lambda: lyapunov_study(runs_of("paper"))),
        ("torque_learning", lambda: torque_learning_study(runs_of("paper"))),
        ("adaptation", lambda: adaptation_study(runs_of("adaptation"))),
        ("gamma_sweep", lambda: gamma_sweep_study(runs_of("gamma_sweep"))),
        ("robustness", lambda: robustness_study(runs_of("robustness"))),
        ("sample_rate", lambda: sample_rate_study(runs_of("sample_rate"))),
        ("sweep", lambda: sweep_study.sweep_study(runs_dir)),
        # Reads the committed fronts and assessments (nox -s tune writes them).
        ("tuning_study", lambda: tuning_study.tuning_study(
            tuning_study.read_tuning(data_dir), tuning_study.read_assessments(data_dir))),
        ("provenance", provenance),
    ]
    written = []
    for name, fn in _progress(steps, "analyze"):
        path = data_dir / f"{name}.json"
        _write_json(path, fn())
        written.append(path)
    from .claims import claims_study

    path = data_dir / "robustness-sweep.toml"
    path.write_text(sweep_study.SPEC_TOML)
    written.append(path)
    path = data_dir / "claims.json"
    _write_json(path, claims_study(_read_data(data_dir)))
    written.append(path)
    return written


REPORT_LIBRARIES = ("numpy", "scipy", "numba", "control", "filterpy", "mcap", "protobuf",
                    "rerun-sdk", "matplotlib")
"""The libraries whose versions the report's provenance records."""


def _read_data(data_dir: Path) -> dict[str, Any]:
    data = {}
    for p in sorted(Path(data_dir).glob("*.json")):
        data[p.stem] = json.loads(p.read_text())
    return data


# ---------------------------------------------------------------------------
# Stage 3: write


def write_stage(runs_dir: Path, data_dir: Path, out_dir: Path) -> Path:
    """Draw the figures and write ``out_dir/README.md`` from runs/ and data/ alone."""
    from .writer import write_report

    data = _read_data(data_dir)
    missing = {"metrics", "margins", "estimation", "noise_study", "chattering", "lyapunov",
               "adaptation", "gamma_sweep", "robustness", "sample_rate", "provenance", "claims",
               "torque_learning", "kf_dsc", "sweep", "tuning",
               "tuning_assessments", "tuning_study"} - set(data)
    if missing:
        raise EhvsError(
            f"{data_dir} lacks {', '.join(sorted(missing))}.json; run the analyze stage first "
            "(nox -s analyze)"
        )
    return write_report(runs_dir, data, out_dir)


def _main(argv: Sequence[str] | None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ehvs_analysis.report",
                                 description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="stage", required=True)
    for name in ("simulate", "analyze", "write"):
        p = sub.add_parser(name)
        p.add_argument("--runs", type=Path, default=Path("runs"))
        if name != "simulate":
            p.add_argument("--data", type=Path, default=Path("reports/data"))
        if name == "write":
            p.add_argument("--out", type=Path, default=Path("reports"))
    args = ap.parse_args(argv)
    try:
        if args.stage == "simulate":
            paths = simulate_stage(args.runs)
            runs = [p for p in paths if p.suffix == ".mcap"]  # as many as the bar counted
            print(f"wrote {len(runs)} runs and the robustness sweep under {args.runs}/")
        elif args.stage == "analyze":
            files = analyze_stage(args.runs, args.data)
            print(f"wrote {len(files)} data files under {args.data}/")
        else:
            path = write_stage(args.runs, args.data, args.out)
            print(f"wrote {path}")
    except EhvsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m ehvs_analysis.report {simulate,analyze,write}``.

    SIGINT, SIGTERM and SIGHUP stop a stage cleanly (`ehvs_analysis.interrupt`): every
    file is written through a temporary, so none is left half-written under its name;
    exit 130, 143 or 129 with one line.
    """
    from .. import interrupt

    with interrupt.handling():
        try:
            return _main(argv)
        except interrupt.Interrupted as exc:
            return exc.report("python -m ehvs_analysis.report")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
