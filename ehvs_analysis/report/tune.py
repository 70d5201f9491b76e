"""Every controller family tuned over several seeds, validated out of sample, into ``tuning.json``.

The tuning study's inputs, and so the report application's (``nox -s tune``), not the
library's: the library tunes one family (`ehvs_analysis.tuning.tune`, ``ehvs tune FAMILY``)
and holds the multi-seed machinery (`ehvs_analysis.tuning.fronts`).

``python -m ehvs_analysis.report.tune --out FILE`` (the ``nox -s tune`` session writes
``reports/data/tuning.json``) runs `ehvs_analysis.tuning.fronts.run_fronts` with
`STUDY_SETTINGS` for every family: five seeds, each to convergence on a plant set that grows
towards the plants where the fronts do worst, the seeds' non-dominated union as the family's
front, checked for cheap improvements, every point re-evaluated on 1,024 held-out plants and
fresh noise seeds, and the verdict curves over the budgets of `ehvs_analysis.tuning.budgets`.
It runs on a local process pool (or ``--scheduler tcp://HOST:PORT``) and checkpoints every
generation of every seed under ``--checkpoints`` (default ``runs/tuning/``), so a stopped
study continues where it stopped. Beside it, `ASSESSMENTS_NAME` holds today's default gains
of each family and the front point proposed in their place, both assessed on the family's
tuned plant set and on the held-out set (`defaults_against_fronts`), and `RECHECK_NAME` each
front checked again for cheap improvements with fresh seeds and three step sizes
(`recheck_fronts`; ``--recheck-only`` writes it alone from an existing tuning.json). The report's study
(`ehvs_analysis.report.studies.tuning_study`) reads, compares and presents these three files.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import EhvsError
from ..tuning.fronts import FrontSettings, run_fronts
from ..tuning.objectives import OBJECTIVES
from ..tuning.optimizer import dominates
from ..tuning.space import FAMILIES, family_space
from .studies.tuning_inputs import ASSESSMENTS_NAME, RECHECK_NAME, front_key, read_tuning_file

__all__ = ["ASSESSMENTS_NAME", "RECHECK_NAME", "STUDY_SETTINGS", "defaults_against_fronts", "main", "recheck_fronts",
           "run_study"]

STUDY_SETTINGS = FrontSettings(seeds=(1, 2, 3, 4, 5), population=32, stage_generations=10,
                               max_generations=100, refine_perturbations=2, refine_rounds=24,
                               refine_polish=8, refine_clean=2)
"""How every family is tuned (`ehvs_analysis.tuning.fronts.FrontSettings`): the same budget
for each; the robustness plant set grown once (16 to 24 plants) after 10 generations; the
last stage stops on convergence or after ``max_generations`` (100: the three seeds a
60-generation cap stopped were still gaining); the cheap-improvement check as a sweep, polish
rounds of its finds (8 in a row at most) and verification rounds of the whole front until
two in a row find nothing (24 whole-front rounds at most, about 20 s each: one clean round
was luck as often as not, a fresh re-check still beating 2-7 front points after it). Sized to the 60 minutes
of ``nox -s tune`` on 2 cores: a third stage (32 plants) and 80 generations took 17 minutes
for pid alone and left as many pid points failing held-out plants (110 of 201 against 96 of
195)."""


def run_study(out: str | Path, *, families: Sequence[str] | None = None,
              workers: int | None = None, scheduler: str | None = None,
              checkpoints: str | Path = "runs/tuning") -> Path:
    """Tune, validate and judge every family with `STUDY_SETTINGS` into ``out``, and write
    the assessments beside it."""
    names = list(families) if families else list(FAMILIES)
    for name in names:
        family_space(name)
    if scheduler is None:
        from ..sweep.engine import warm_up
        from ..sweep.executors import warmed

        warmed(warm_up)  # before the fork: the local workers inherit the compiled engine
    out = Path(out)
    path = run_fronts(out, families=names, settings=STUDY_SETTINGS, workers=workers,
                      scheduler=scheduler, checkpoints=checkpoints)
    doc = json.loads(path.read_text())
    for name, make in ((ASSESSMENTS_NAME, defaults_against_fronts), (RECHECK_NAME, recheck_fronts)):
        _write_beside(out.with_name(name), doc, names, make, workers=workers, scheduler=scheduler)
    return path


def _write_beside(path: Path, doc: dict[str, Any], tuned: Sequence[str], make: Any, **kw: Any) -> None:
    """``make(doc)`` for the families just tuned (and any the existing ``path`` lacks); the
    other families' entries kept from ``path``."""
    try:
        old = json.loads(path.read_text()) if path.exists() else {}
    except ValueError:
        old = {}
    need = [n for n in doc["families"] if n in tuned or n not in old]
    new = make({**doc, "families": {n: doc["families"][n] for n in need}}, **kw)
    _write(path, {n: new[n] if n in new else old[n] for n in doc["families"]})


def recheck_fronts(doc: dict[str, Any], *, workers: int | None = None,
                   scheduler: str | None = None) -> dict[str, Any]:
    """Every family's front (as tuning.json holds it, the refinement's finds merged) checked
    again for cheap improvements: `ehvs_analysis.tuning.refine.recheck` on the family's tuned
    plant set, with seeds no refinement round used. ``{FAMILY: {"front_of", "margin",
    "perturbations", "front", "rows"}}``; ``front_of`` is the SHA-256 (16 hex digits) of the
    front it checked, so the report can tell a stale re-check."""
    from ..sweep.executors import open_executor
    from ..tuning.plants import PlantsJob, plants_from_json
    from ..tuning.refine import recheck

    out: dict[str, Any] = {}
    with open_executor(workers, scheduler) as ex:
        for name, entry in doc["families"].items():
            job = PlantsJob(plants_from_json(entry["plants"]["set"]))
            out[name] = {"front_of": front_key(entry["front"]),
                         **recheck(name, entry["front"], job, executor=ex)}
            rows = ", ".join(f"{r['found']} of {r['candidates']}" for r in out[name]["rows"])
            print(f"{name}: re-check found {rows}", file=sys.stderr)
    return out



def _least_gain(p: dict[str, Any], dvec: np.ndarray) -> tuple[float, str]:
    """(smallest relative improvement of p over the defaults, its gains as text for ties)."""
    f = np.array([p["objectives"][k] for k in OBJECTIVES])
    return float(np.min((dvec - f) / dvec)), json.dumps(p["gains"], sort_keys=True)


def _write(path: Path, obj: Any) -> None:
    from ..io.atomic import atomic_output

    with atomic_output(path) as f:
        f.write((json.dumps(obj, indent=1, sort_keys=True, allow_nan=False) + "\n").encode())


def _assessed(family: str, gains: dict[str, float], job: Any) -> dict[str, Any]:
    got = job((family, gains))
    return {"controller": family, "gains": dict(gains), **got}


def defaults_against_fronts(doc: dict[str, Any], *, workers: int | None = None,
                            scheduler: str | None = None) -> dict[str, Any]:
    """Today's default gains of each family assessed, and the front point proposed instead.

    Both are assessed as the front was (`ehvs_analysis.tuning.plants.PlantsJob` on the
    family's tuned plant set ``plants.set``: objectives, constraints, disk margin) and on
    the held-out set (`ehvs_analysis.tuning.validation.validate`). A front point is a
    candidate where some dominate the defaults: among those, the one whose least improved
    objective improves most (relative to the default). It is proposed only if, on the
    held-out plants, it fails no more plants than the defaults and its worst IAE is no
    larger (``proposed``, with ``held_out_check`` saying which held). Nothing is switched:
    the report states the proposal.
    """
    from ..sweep.executors import open_executor
    from ..tuning.plants import PlantsJob, plants_from_json
    from ..tuning.validation import validate

    out: dict[str, Any] = {}
    with open_executor(workers, scheduler) as ex:
        for name, entry in doc["families"].items():
            job = PlantsJob(plants_from_json(entry["plants"]["set"]))
            d = _assessed(name, {}, job)
            dvec = np.array([d["objectives"][k] for k in OBJECTIVES])
            dom = [p for p in entry["front"]
                   if dominates(np.array([p["objectives"][k] for k in OBJECTIVES]), dvec)]
            best = max(dom, key=lambda p, dv=dvec: _least_gain(p, dv)) if dom else None
            pts = [{"gains": {}}] + ([best] if best is not None else [])
            held = validate(name, pts, n=entry["validation"]["plants"],
                            seed=entry["validation"]["seed"],
                            noise_seeds=entry["validation"]["noise_seeds"], executor=ex)["front"]
            row: dict[str, Any] = {"defaults": d, "defaults_held_out": held[0],
                                   "dominated_by": len(dom), "proposal": None,
                                   "proposal_held_out": None, "proposed": False,
                                   "held_out_check": "no front point dominates the defaults"}
            if best is not None:
                p, h = held[1]["objectives"], held[0]["objectives"]
                fails_ok = p["failed_plants"] is not None and p["failed_plants"] <= h["failed_plants"]
                worst_ok = (p["worst_iae_rad"] is not None and h["worst_iae_rad"] is not None
                            and p["worst_iae_rad"] <= h["worst_iae_rad"])
                row.update(proposal=_assessed(name, dict(best["gains"]), job),
                           proposal_held_out=held[1], proposed=bool(fails_ok and worst_ok),
                           held_out_check=(
                               f"held-out failed plants {p['failed_plants']:g} vs "
                               f"{h['failed_plants']:g} ({'ok' if fails_ok else 'worse'}), "
                               f"held-out worst IAE {p['worst_iae_rad']} vs {h['worst_iae_rad']} rad "
                               f"({'ok' if worst_ok else 'worse'})"))
            out[name] = row
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m ehvs_analysis.report.tune [--out FILE] [--families F ...] [--workers N]
    [--scheduler ADDRESS] [--checkpoints DIR] [--recheck-only]``."""
    ap = argparse.ArgumentParser(prog="python -m ehvs_analysis.report.tune",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("reports/data/tuning.json"))
    ap.add_argument("--families", nargs="+", choices=list(FAMILIES), default=None)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT")
    ap.add_argument("--checkpoints", type=Path, default=Path("runs/tuning"))
    ap.add_argument("--recheck-only", action="store_true",
                    help=f"only write {RECHECK_NAME} beside an existing --out (all its families)")
    args = ap.parse_args(argv)
    from .. import interrupt

    try:
        with interrupt.handling():
            if args.recheck_only:
                doc = read_tuning_file(args.out)
                path = args.out.with_name(RECHECK_NAME)
                _write(path, recheck_fronts(doc, workers=args.workers, scheduler=args.scheduler))
            else:
                path = run_study(args.out, families=args.families, workers=args.workers,
                                 scheduler=args.scheduler, checkpoints=args.checkpoints)
    except EhvsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:  # interrupt.Interrupted for SIGINT, SIGTERM, SIGHUP
        print("stopped; the checkpoints keep every finished generation: run again to "
              "continue", file=sys.stderr)
        return interrupt.exit_status(exc)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
