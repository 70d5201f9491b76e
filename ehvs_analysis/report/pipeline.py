"""The report pipeline: ``simulate`` -> ``analyze`` -> ``write``, each a stage of its own,
each a loop over the studies (`ehvs_analysis.report.studies.STUDIES`).

``python -m ehvs_analysis.report simulate --runs runs`` writes every run the studies ask
for into ``runs/``; ``analyze --runs runs --data reports/data`` reads them back from the
files and writes each study's product to ``reports/data/NAME.json``; ``write --runs runs
--data reports/data --out reports`` draws the figures and writes ``reports/README.md``
from those files alone. The nox sessions of the same names call these stages.

Determinism: JSON is written with sorted keys and numbers rounded to 4 significant
digits (`products.rounded`); figures are PNG without software or time stamps; no
timings, dates or commit ids go into ``reports/README.md`` or ``reports/data/``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tqdm import tqdm

from ..errors import EhvsError
from .products import json_form, read, rounded
from .studies import STUDIES, Runs, Study

__all__ = ["analyze_stage", "compute_order", "main", "read_products", "simulate_stage",
           "write_stage"]


def _progress(items: Sequence[Any], desc: str) -> tqdm:
    # Shown in CI logs too (no TTY there), where it updates at most every 2 s.
    tty = sys.stderr.isatty()
    return tqdm(items, desc=desc, unit="step" if desc == "analyze" else "run", file=sys.stderr,
                dynamic_ncols=tty, mininterval=0.1 if tty else 2.0, leave=True)


# ---------------------------------------------------------------------------
# Stage 1: simulate


def simulate_stage(runs_dir: Path) -> list[Path]:
    """Write every study's runs under ``runs_dir`` (each path once); return the paths."""
    todo = list({e.relpath: e for s in STUDIES for e in s.runs()}.values())
    with _progress(todo, "simulate") as bar:  # closed (its line ended) on an error too
        return [e.write(Path(runs_dir)) for e in bar]


# ---------------------------------------------------------------------------
# Stage 2: analyze


def _write_json(path: Path, obj: Any) -> str:
    """Write ``obj`` (a JSON form) rounded, with sorted keys, atomically; return the text."""
    from ..io.atomic import atomic_output  # a unique temporary: concurrent writers, signals

    text = json.dumps(rounded(obj), indent=1, sort_keys=True, allow_nan=False) + "\n"
    with atomic_output(path) as f:
        f.write(text.encode())
    return text


def compute_order(studies: Sequence[Study] = STUDIES) -> list[Study]:
    """The studies in their order, each moved after the studies it names in ``after``."""
    by_name = {s.name: s for s in studies}
    order: list[Study] = []

    def visit(s: Study, path: tuple[str, ...]) -> None:
        if s in order:
            return
        if s.name in path:
            raise EhvsError(f"studies {' -> '.join((*path, s.name))} read each other")
        for name in s.after:
            visit(by_name[name], (*path, s.name))
        order.append(s)

    for s in studies:
        visit(s, ())
    return order


def analyze_stage(runs_dir: Path, data_dir: Path,
                  only: Sequence[str] | None = None) -> list[Path]:
    """Reduce the run files to ``data_dir/NAME.json``, one per study; return the files
    written. ``only``: those studies (the others' products read from ``data_dir``)."""
    data_dir = Path(data_dir)
    cache: dict[str, Any] = {}
    done: dict[str, Any] = {}
    written = []
    todo = compute_order()
    if only is not None:
        unknown = set(only) - {s.name for s in STUDIES}
        if unknown:
            raise EhvsError(f"no study {', '.join(sorted(unknown))}; allowed: "
                            + ", ".join(s.name for s in STUDIES))
        done = read_products(_read_data(data_dir, [s for s in STUDIES if s.name not in only]))
        todo = [s for s in todo if s.name in only]
    for study in _progress(todo, "analyze"):
        runs = Runs(study.runs(), runs_dir, data_dir, cache)
        product = study.compute(runs, {name: done[name] for name in study.after})
        path = data_dir / f"{study.name}.json"
        # What a later study reads is the file as written: the numbers the tables show.
        done[study.name] = read(study.product, json.loads(_write_json(path, json_form(product))))
        written.append(path)
        for name, text in study.files.items():
            from ..io.atomic import atomic_output  # as _write_json: never half a file

            with atomic_output(data_dir / name) as f:
                f.write(text.encode())
            written.append(data_dir / name)
    return written


def _read_data(data_dir: Path, studies: Sequence[Study]) -> dict[str, Any]:
    """The studies' data files (their inputs too) by stem; `EhvsError` naming the missing."""
    names = [n for s in studies for n in (s.name, *s.inputs)]
    missing = [n for n in names if not (Path(data_dir) / f"{n}.json").exists()]
    if missing:
        raise EhvsError(
            f"{data_dir} lacks {', '.join(sorted(missing))}.json; run the analyze stage first "
            "(nox -s analyze)"
        )
    return {n: json.loads((Path(data_dir) / f"{n}.json").read_text()) for n in names}


def read_products(data: dict[str, Any]) -> dict[str, Any]:
    """Each study's product, typed, from its JSON form in ``data`` (by name; absent: left out)."""
    return {s.name: read(s.product, data[s.name]) for s in STUDIES if s.name in data}


# ---------------------------------------------------------------------------
# Stage 3: write


def write_stage(runs_dir: Path, data_dir: Path, out_dir: Path) -> Path:
    """Draw the figures and write ``out_dir/README.md`` from runs/ and data/ alone."""
    from .writer import write_report

    products = read_products(_read_data(data_dir, STUDIES))
    return write_report(runs_dir, products, data_dir, out_dir)


def _main(argv: Sequence[str] | None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ehvs_analysis.report",
                                 description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="stage", required=True)
    for name in ("simulate", "analyze", "write"):
        p = sub.add_parser(name)
        p.add_argument("--runs", type=Path, default=Path("runs"))
        if name != "simulate":
            p.add_argument("--data", type=Path, default=Path("reports/data"))
        if name == "analyze":
            p.add_argument("--study", nargs="+", default=None, metavar="NAME",
                           help="only these studies (the others' products are read from --data)")
        if name == "write":
            p.add_argument("--out", type=Path, default=Path("reports"))
    args = ap.parse_args(argv)
    try:
        if args.stage == "simulate":
            paths = simulate_stage(args.runs)
            runs = [p for p in paths if p.suffix == ".mcap"]  # as many as the bar counted
            other = [os.path.relpath(p, args.runs) for p in paths if p.suffix != ".mcap"]
            print(f"wrote {len(runs)} runs{''.join(f' and {o}' for o in other)} under {args.runs}/")
        elif args.stage == "analyze":
            files = analyze_stage(args.runs, args.data, args.study)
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
