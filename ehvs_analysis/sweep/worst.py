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
"""

from __future__ import annotations

import math
from pathlib import Path

import pyarrow as pa

from ..analysis.metrics import compute_metrics
from ..errors import EhvsError
from ..io.runfile import write_run
from ..simulation import simulate
from .spec import SweepSpec

__all__ = ["row_values", "worst_rows", "write_worst"]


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
            for v in spec.vary}


def write_worst(spec: SweepSpec, table: pa.Table, k: int, out: str | Path) -> list[Path]:
    """Re-simulate the `worst_rows` into ``out/CONTROLLER/sample-NNNNNNN.mcap``; return the paths."""
    paths = []
    for controller, rows in worst_rows(table, k).items():
        for row in rows:
            run = simulate(config=spec.config(controller, row_values(spec, row)))
            iae = compute_metrics(run).iae
            if run.status != row["status"] or not (iae == row["iae"] or (
                    math.isnan(iae) and math.isnan(row["iae"]))):
                raise EhvsError(f"sample {row['sample']} ({controller}) re-simulated differs "
                                "from its row; allowed: a results file of this spec and code")
            path = Path(out) / controller / f"sample-{row['sample']:07d}.mcap"
            paths.append(write_run(run, path))
    return paths
