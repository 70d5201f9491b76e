"""Every controller family tuned in turn, with one budget and seed, into one ``tuning.json``.

The tuning study's inputs, and so the report application's (``nox -s tune``), not the
library's: the library tunes one family (`ehvs_analysis.tuning.tune`, ``ehvs tune FAMILY``).

``python -m ehvs_analysis.report.tune --out FILE`` (the ``nox -s tune`` session writes
``reports/data/tuning.json``) runs `ehvs_analysis.tuning.tune` for each family with
`STUDY_SETTINGS` and `STUDY_SEED`, on a local process pool (or ``--scheduler
tcp://HOST:PORT``), checkpointing each family under ``--checkpoints`` (default
``runs/tuning/``), so a stopped study continues where it stopped. Beside it,
`ASSESSMENTS_NAME` holds today's default gains of each family and the front point
proposed in their place, assessed (`defaults_against_fronts`). The report's study
(`ehvs_analysis.report.studies.tuning_study`) reads, compares and presents these two
files.

Budget: a family's evaluation is 20 two- to three-second closed-loop runs (one batched
call) and a linearization, about 0.1 s of CPU on this 2-core machine at the default
step; 32 individuals for 25 generations (800 evaluations) take 1 to 4 minutes per family
on 2 workers (the machine is shared), within the 10-minute budget, and the four families
well under 30 minutes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import EhvsError
from ..progress import Progress
from ..tuning.objectives import OBJECTIVES, assess
from ..tuning.optimizer import Front, checkpoint_matches, dominates, tune
from ..tuning.space import FAMILIES, family_space

__all__ = ["ASSESSMENTS_NAME", "STUDY_SEED", "STUDY_SETTINGS", "defaults_against_fronts", "main",
           "run_study"]

STUDY_SETTINGS: dict[str, tuple[int, int]] = {name: (32, 25) for name in FAMILIES}
"""(population, generations) of each family (`ehvs_analysis.tuning.space.FAMILIES`): the
same budget for every one."""
STUDY_SEED = 14
"""The optimizer's seed, every family."""


def run_study(out: str | Path, *, families: Sequence[str] | None = None,
              workers: int | None = None, scheduler: str | None = None,
              checkpoints: str | Path = "runs/tuning") -> Path:
    """Tune each family with `STUDY_SETTINGS` and write ``out`` in the tuning.json shape.

    Families not tuned this time keep their entry of an existing ``out``.
    """
    from ..sweep.executors import open_executor

    names = list(families) if families else list(STUDY_SETTINGS)
    for name in names:
        family_space(name)
    out = Path(out)
    fronts: dict[str, Any] = {}
    if out.exists():
        try:
            fronts = dict(json.loads(out.read_text())["families"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise EhvsError(f"{out} is not a tuning.json ({exc}); allowed: a file written by "
                            "this study, or a new path") from None
    if scheduler is None:
        from ..sweep.engine import warm_up
        from ..sweep.executors import warmed

        warmed(warm_up)  # before the fork: the local workers inherit the compiled engine
    with open_executor(workers, scheduler) as ex:
        for name in names:
            pop, gens = STUDY_SETTINGS[name]
            ck = Path(checkpoints) / f"{name}.json"
            if ck.exists() and not checkpoint_matches(ck, name, pop, STUDY_SEED):
                print(f"{name}: {ck} is truncated or unreadable, or was written by other code "
                      "or settings; starting afresh", file=sys.stderr)
                ck.unlink()
            start = time.perf_counter()
            with Progress(pop * gens, sys.stderr, f"tune {name}", "eval",
                          where=ex.description) as bar:
                front: Front = tune(name, generations=gens, population=pop, seed=STUDY_SEED,
                                    executor=ex, checkpoint=ck,
                                    progress=bar.update)
            fronts[name] = front.to_dict()
            print(f"{name}: {len(front.points)} front points from {front.evaluations} "
                  f"evaluations ({front.feasible_evaluations} feasible) in "
                  f"{time.perf_counter() - start:.0f} s on {ex.description}", file=sys.stderr)
    doc = {"families": {k: fronts[k] for k in FAMILIES if k in fronts}}
    _write(out, doc)
    _write(out.with_name(ASSESSMENTS_NAME), defaults_against_fronts(doc))
    return out


def _least_gain(p: dict[str, Any], dvec: np.ndarray) -> tuple[float, str]:
    """(smallest relative improvement of p over the defaults, its gains as text for ties)."""
    f = np.array([p["objectives"][k] for k in OBJECTIVES])
    return float(np.min((dvec - f) / dvec)), json.dumps(p["gains"], sort_keys=True)


ASSESSMENTS_NAME = "tuning_assessments.json"
"""Written beside tuning.json: today's defaults and the proposed front points, assessed."""


def _write(path: Path, obj: Any) -> None:
    from ..io.atomic import atomic_output

    with atomic_output(path) as f:
        f.write((json.dumps(obj, indent=1, sort_keys=True, allow_nan=False) + "\n").encode())


def defaults_against_fronts(doc: dict[str, Any]) -> dict[str, Any]:
    """Today's default gains of each family assessed, and the front point proposed instead.

    A front point is proposed where some dominate the defaults: among those, the one whose
    least improved objective improves most (relative to the default), so it is better
    everywhere by as much as possible. It is assessed again for its constraints and disk
    margin. Nothing is switched: the report states the proposal.
    """
    out: dict[str, Any] = {}
    for name, entry in doc["families"].items():
        d = assess(name, {})
        dvec = np.array([d.objectives[k] for k in OBJECTIVES])
        dom = [p for p in entry["front"]
               if dominates(np.array([p["objectives"][k] for k in OBJECTIVES]), dvec)]
        proposal = None
        if dom:
            best = max(dom, key=lambda p, dv=dvec: _least_gain(p, dv))
            proposal = assess(name, best["gains"]).to_dict()
        out[name] = {"defaults": d.to_dict(), "dominated_by": len(dom), "proposal": proposal}
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m ehvs_analysis.report.tune [--out FILE] [--families F ...] [--workers N]
    [--scheduler ADDRESS] [--checkpoints DIR]``."""
    ap = argparse.ArgumentParser(prog="python -m ehvs_analysis.report.tune",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("reports/data/tuning.json"))
    ap.add_argument("--families", nargs="+", choices=list(FAMILIES), default=None)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT")
    ap.add_argument("--checkpoints", type=Path, default=Path("runs/tuning"))
    args = ap.parse_args(argv)
    from .. import interrupt

    try:
        with interrupt.handling():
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
