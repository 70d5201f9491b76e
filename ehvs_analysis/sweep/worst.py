"""The worst rows of a sweep, re-simulated into run files that ``ehvs replay`` opens.

Score (`worst_rows`): per controller, runs that diverged come first (``status =
"failed"``), then the others; each group by largest ``iae`` first (the integral of
|omega_ref - omega| over the run, rad, over the samples before a failure; it grows
with a slow start, an overshoot, a deep dip at a torque step and any steady error
alike; a NaN counts as the largest). Ties go to the lower sample.
Rows whose configuration was rejected (``status = "invalid"``) have no run to write
and are left out.

Each is re-simulated with `simulate` from the spec and the row's values (the same
configuration `ehvs simulate --set ...` would build) and written to
``DIR/worst/CONTROLLER/sample-NNNNNNN.mcap``; a re-simulation whose metrics differ
from the row's is an error, since it would mean the row is not what it says.

``DIR/worst/`` is replaced whole: the runs are written into a hidden folder beside it,
which takes its place only when every run is written, so it never mixes the runs of
two calls (``--worst 3`` then ``--worst 1`` leaves one run per controller). At most
`MAX_WORST` runs per controller: each is a simulation and a file of its own.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import TextIO

import pyarrow as pa

from ..analysis.metrics import compute_metrics
from ..errors import EhvsError
from ..io.runfile import write_run
from ..simulation import simulate
from .spec import SweepSpec

__all__ = ["MAX_WORST", "check_worst", "row_values", "worst_rows", "write_worst"]

MAX_WORST = 100
"""Most worst runs per controller that `write_worst` re-simulates."""


def check_worst(k: int) -> int:
    """Refuse a ``--worst`` count outside 0..`MAX_WORST` (before the sweep runs)."""
    if isinstance(k, bool) or not isinstance(k, int) or not 0 <= k <= MAX_WORST:
        raise EhvsError(f"--worst {k!r}; allowed: an integer from 0 to {MAX_WORST} (runs per "
                        "controller, each re-simulated and written)")
    return k


def worst_rows(table: pa.Table, k: int) -> dict[str, list[dict]]:
    """The ``k`` worst rows of each controller (see the module docstring), as dicts."""
    out: dict[str, list[dict]] = {}
    rows = table.select([c for c in table.column_names if not c.startswith("seg")]).to_pylist()
    for row in rows:
        if row["status"] != "invalid":
            out.setdefault(row["controller"], []).append(row)

    def score(row: dict) -> tuple:
        iae = row["iae"]
        return (0 if row["status"] == "failed" else 1,
                -(iae if iae is not None and math.isfinite(iae) else math.inf), row["sample"])

    return {c: sorted(rs, key=score)[:k] for c, rs in out.items()}


def row_values(spec: SweepSpec, row: dict) -> dict[str, str]:
    """The ``--set`` texts of a row's varied keys."""
    return {v.key: (row[v.key] if v.format is not None else v.text(row[v.key]))
            for v in spec.vary if row.get(v.key) is not None}


def write_worst(spec: SweepSpec, table: pa.Table, k: int, out: str | Path,
                progress: TextIO | None = None) -> list[Path]:
    """Re-simulate the `worst_rows` into ``out/CONTROLLER/sample-NNNNNNN.mcap``, replacing
    ``out`` whole (module docstring); return the paths. ``progress``: a stream for a bar."""
    from ..progress import Progress

    check_worst(k)
    out = Path(out)
    chosen = worst_rows(table, k)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    umask = os.umask(0)
    os.umask(umask)
    tmp.chmod(0o777 & ~umask)  # a folder like any other once in place (mkdtemp makes it 0700)
    names = []
    try:
        with contextlib.ExitStack() as stack:
            total = sum(len(rows) for rows in chosen.values())
            bar = (stack.enter_context(Progress(total, progress, "sweep --worst", "run"))
                   if progress is not None and total else None)
            for controller, rows in chosen.items():
                for row in rows:
                    run = simulate(config=spec.config(controller, row_values(spec, row)))
                    iae = compute_metrics(run).iae
                    if run.status != row["status"] or not (iae == row["iae"] or (
                            math.isnan(iae) and math.isnan(row["iae"]))):
                        raise EhvsError(f"sample {row['sample']} ({controller}) re-simulated "
                                        "differs from its row; allowed: a results file of this "
                                        "spec and code")
                    name = Path(controller) / f"sample-{row['sample']:07d}.mcap"
                    write_run(run, tmp / name)
                    names.append(name)
                    if bar is not None:
                        bar.update(1)
        old = out.with_name(f".{out.name}.old.partial")
        shutil.rmtree(old, ignore_errors=True)
        if out.exists():
            os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return [out / name for name in names]
