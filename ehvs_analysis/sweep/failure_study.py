"""The sweep study's heavy part: Sobol indices, the half-range set and the remedies.

``python -m ehvs_analysis.sweep.failure_study --spec reports/data/robustness-sweep.toml``
(``nox -s sensitivity``) runs, each through `run_sweep` (the engine, on the executors):

1. the pick-freeze design (`sampling.saltelli_points`) over the spec's ranges, N base
   points (``--base``), and writes ``sobol.json``: ``{CONTROLLER: {OUTPUT: {PARAMETER:
   {"first": {"value", "lo", "hi"}, "total": {...}}}}}`` for OUTPUT ``iae``, ``log_iae``
   and ``failure`` (the outcome is ``stall``, ``limit-cycle`` or ``diverged``), PARAMETER
   the sweep's column names;
2. the same set with each range shrunk to its middle half ("what the set assumes");
3. the remedies on the spec's own plants: k2 = 2e9 Pa/s (`REMEDY_K2`), and the
   controllers' model holding each plant's true valve time constant;

and writes ``sensitivity.json`` beside: the convergence of the indices against N, the
Spearman and partial rank correlations of each output on the design's A block, the
outcome counts (with Wilson 95 % intervals) of the full set, the half-range set and
each remedy, and the steady-state stall test against the outcomes.

Outcomes are the rows' own ``outcome`` columns (`outcomes.row_outcomes`: classified by
the sweep from the engine's tail columns); only the remedies simulate rows again.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from ..analysis.authority import plant_arrays, stall_test
from ..analysis.fractions import fraction
from ..analysis.outcomes import OUTCOMES
from ..errors import EhvsError
from ..io.atomic import atomic_output
from ..io.json_safe import json_safe
from .outcomes import resimulated_outcomes, row_outcomes
from .runner import run_sweep
from .sensitivity import convergence, partial_rank_correlation, sobol_table, spearman
from .spec import SweepSpec, Vary, load_spec, parse_spec

__all__ = ["FAILURES", "OUTPUTS", "REMEDY_K2", "design_params", "half_range_spec", "main",
           "outcome_counts",
           "saltelli_spec", "sobol_outputs"]

OUTPUTS = ("iae", "log_iae", "failure")
FAILURES = ("stall", "limit-cycle", "diverged")
"""The outcomes that count as a failure: the loop lost the reference."""
REMEDY_K2 = 2e9
"""The widened pressure-layer cap (Pa/s), inside the tuning bounds."""
TRUE_TAU = {"model.valve_time_constant_s": "plant.valve_time_constant_s"}


def _respec(spec: SweepSpec, **changes: Any) -> SweepSpec:
    """``spec`` with top-level fields replaced, validated again."""
    d = spec.to_dict() | changes
    return parse_spec(d, "derived spec")


def saltelli_spec(spec: SweepSpec, base: int) -> SweepSpec:
    """The pick-freeze design over ``spec``'s ranges: (d + 2) ``base`` plants, its seed."""
    return _respec(spec, method="saltelli", samples=(len(spec.vary) + 2) * base)


def _half(v: Vary) -> dict[str, Any]:
    d = v.to_dict()
    if v.dist == "uniform":
        mid, half = (v.low + v.high) / 2.0, (v.high - v.low) / 4.0
        d["low"], d["high"] = mid - half, mid + half
    elif v.dist == "loguniform":
        a, b = math.log(v.low), math.log(v.high)
        mid, half = (a + b) / 2.0, (b - a) / 4.0
        d["low"], d["high"] = math.exp(mid - half), math.exp(mid + half)
    else:
        raise EhvsError(f'[vary."{v.key}"] dist = {v.dist!r}; allowed for the half-range set: '
                        "uniform, loguniform")
    return d


def half_range_spec(spec: SweepSpec) -> SweepSpec:
    """``spec`` with every range shrunk to its middle half (log-middle for a loguniform)."""
    return _respec(spec, vary={v.key: _half(v) for v in spec.vary})


def _by_controller(table: pa.Table, extra: dict[str, np.ndarray]) -> dict[str, dict[str, Any]]:
    cols = {k: np.asarray(table.column(k).to_numpy(zero_copy_only=False))
            for k in table.column_names if not k.startswith("seg")} | extra
    out = {}
    for c in dict.fromkeys(cols["controller"].tolist()):
        idx = np.nonzero(cols["controller"] == c)[0]
        idx = idx[np.argsort(cols["sample"][idx], kind="stable")]
        out[c] = {k: v[idx] for k, v in cols.items()}
    return out


def sobol_outputs(rows: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """One controller's outputs per plant: ``iae``, ``log_iae``, ``failure`` (0/1).

    A run that diverged or was rejected has no meaningful IAE: it takes the largest
    IAE of the runs that finished (as bad as the worst), so the design stays complete.
    """
    ok = (rows["status"] == "ok") & np.isfinite(rows["iae"].astype(float))
    iae = rows["iae"].astype(float).copy()
    worst = float(np.max(iae[ok])) if np.any(ok) else 1.0
    iae[~ok] = worst
    return {"iae": iae, "log_iae": np.log(np.maximum(iae, 1e-300)),
            "failure": np.isin(rows["outcome"].astype(str), FAILURES).astype(float)}


def outcome_counts(rows: dict[str, np.ndarray]) -> dict[str, Any]:
    """Counts and shares (Wilson 95 %) of each outcome, and the causes seen."""
    oc = rows["outcome"].astype(str)
    n = oc.size
    causes: dict[str, dict[str, int]] = {}
    for o, c in zip(oc, rows["outcome_cause"].astype(str), strict=True):
        if c:
            causes.setdefault(o, {}).setdefault(c, 0)
            causes[o][c] += 1
    return {"runs": n, "counts": {o: int(np.sum(oc == o)) for o in OUTCOMES},
            "fractions": {o: fraction(int(np.sum(oc == o)), n) for o in OUTCOMES},
            "failure": fraction(int(np.isin(oc, FAILURES).sum()), n),
            "causes": causes}


def _sweep(spec: SweepSpec, out: Path, workers: int | None, log: Any) -> tuple[pa.Table, float]:
    t0 = time.monotonic()
    res = run_sweep(spec, out, workers=workers, force=True, progress=log)
    return res.table, time.monotonic() - t0


def design_params(spec: SweepSpec) -> list[str]:
    """The design's parameters in its key order: the sweep's column names (``KEY:value``
    for a formatted key)."""
    return [f"{v.key}:value" if v.format is not None else v.key for v in spec.vary]


def _stall_check(spec: SweepSpec, per: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The steady-state stall test of each DSC-family controller against its outcomes."""
    torque = [v for v in spec.vary if v.key == "scenario.torque_steps"]
    out = {}
    for c, rows in per.items():
        ctl = spec.config(c).controller
        if getattr(ctl, "dsc", None) is None:
            continue
        plant = plant_arrays(spec.config(c).params, **{
            k.split(".", 1)[1]: rows[k].astype(float) for k in rows if k.startswith("plant.")})
        tl = rows["scenario.torque_steps:value"].astype(float) if torque else \
            spec.config(c).scenario.torque_steps[-1][1]
        ref = spec.config(c).scenario.reference_steps[-1][1]
        test = stall_test(plant, ctl, omega_rad_s=ref, torque_nm=tl)
        stall = rows["outcome"].astype(str) == "stall"
        pred = np.asarray(test.stalls, dtype=bool)
        out[c] = {"predicted": int(pred.sum()), "stalls": int(stall.sum()),
                  "both": int((pred & stall).sum()),
                  "predicted_not_stalled": [int(s) for s in rows["sample"][pred & ~stall]],
                  "stalled_not_predicted": [int(s) for s in rows["sample"][stall & ~pred]],
                  "ratio_of_stalls": [float(np.min(test.ratio[stall])) if stall.any() else None,
                                      float(np.max(test.ratio[stall])) if stall.any() else None],
                  "u_needed_max_v": float(np.max(test.u_needed_v))}
    return out


def _write(path: Path, data: Any) -> None:
    text = json.dumps(json_safe(data), indent=1, sort_keys=True, allow_nan=False) + "\n"
    with atomic_output(path) as f:
        f.write(text.encode())


def _sig(x: Any, digits: int = 4) -> Any:
    """Numbers rounded to ``digits`` significant digits (the committed file's resolution)."""
    if isinstance(x, dict):
        return {k: _sig(v, digits) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_sig(v, digits) for v in x]
    if isinstance(x, float) and math.isfinite(x) and x != 0.0:
        return float(f"{x:.{digits}g}")
    return x


def run_study(spec: SweepSpec, runs: Path, data: Path, *, base: int, workers: int | None = None,
              log: Any = sys.stderr) -> dict[str, Any]:
    """Run the study (module docstring) into ``runs`` and write ``data/sobol.json`` and
    ``data/sensitivity.json``; return what was written to the second and the timings."""
    timing: dict[str, float] = {}
    params = design_params(spec)
    d = len(params)
    sens: dict[str, Any] = {"spec_sha256": spec.hash, "base": base,
                            "design_runs": (d + 2) * base * len(spec.controllers)}

    # 1. The pick-freeze design.
    sspec = saltelli_spec(spec, base)
    table, timing["sobol_sweep_s"] = _sweep(sspec, runs / "sobol", workers, log)
    t0 = time.monotonic()
    oc = row_outcomes(sspec, table, workers=workers)
    timing["sobol_outcomes_s"] = time.monotonic() - t0
    per = _by_controller(table, {"outcome": oc["outcome"], "outcome_cause": oc["outcome_cause"]})
    sobol: dict[str, Any] = {}
    sens["convergence"], sens["correlation"], sens["design_outcomes"] = {}, {}, {}
    sizes = [n for n in (2 ** k for k in range(5, 20)) if n < base] + [base]
    for c, rows in per.items():
        ys = sobol_outputs(rows)
        sobol[c] = sobol_table(ys, params)
        sens["convergence"][c] = {o: convergence(y, d, sizes) for o, y in ys.items()}
        x = np.column_stack([rows[p].astype(float) for p in params])[:base]
        sens["correlation"][c] = {
            o: {"spearman": dict(zip(params, map(float, spearman(x, y[:base])), strict=True)),
                "prcc": dict(zip(params, map(float, partial_rank_correlation(x, y[:base])),
                                 strict=True))}
            for o, y in ys.items()}
        sens["design_outcomes"][c] = outcome_counts(rows)

    # 2. The full set as drawn and its middle half.
    sens["sets"] = {}
    for name, s in (("full", spec), ("half", half_range_spec(spec))):
        table, timing[f"{name}_sweep_s"] = _sweep(s, runs / f"set-{name}", workers, log)
        t0 = time.monotonic()
        oc = row_outcomes(s, table, workers=workers)
        timing[f"{name}_outcomes_s"] = time.monotonic() - t0
        per = _by_controller(table, {"outcome": oc["outcome"],
                                     "outcome_cause": oc["outcome_cause"]})
        sens["sets"][name] = {"ranges": {v.key: {"dist": v.dist, "low": v.low, "high": v.high}
                                         for v in s.vary},
                              "outcomes": {c: outcome_counts(r) for c, r in per.items()}}
        if name == "full":
            full_table, full_per = table, per
            sens["stall_test"] = _stall_check(spec, per)

    # 3. The remedies on the same plants (each row simulated again with the change).
    sens["remedies"] = {}
    dsc_family = [c for c in spec.controllers if getattr(spec.config(c).controller, "dsc", None)
                  is not None]
    keep = np.isin(np.asarray(full_table.column("controller").to_pylist()), dsc_family)
    sub = full_table.filter(pa.array(keep))
    k2 = _respec(spec, set=dict(spec.fixed) | {"dsc.k2_pa_s": REMEDY_K2})
    for name, s, tie in (("k2", k2, None), ("true_tau", spec, TRUE_TAU),
                         ("k2_true_tau", k2, TRUE_TAU)):
        t0 = time.monotonic()
        oc = resimulated_outcomes(s, sub, workers=workers, tie=tie)
        timing[f"remedy_{name}_s"] = time.monotonic() - t0
        per = _by_controller(sub, {"outcome": oc["outcome"], "outcome_cause": oc["outcome_cause"]})
        sens["remedies"][name] = {
            "change": ({"dsc.k2_pa_s": REMEDY_K2} if s is k2 else {})
            | ({k: f"each plant's {v}" for k, v in tie.items()} if tie else {}),
            "outcomes": {c: outcome_counts(r) for c, r in per.items()},
            "still_failing": {c: {o: [int(x) for x in r["sample"][r["outcome"] == o]]
                                  for o in FAILURES if np.any(r["outcome"] == o)}
                              for c, r in per.items()},
            "was_failing": {c: {o: [int(x) for x in full_per[c]["sample"][
                full_per[c]["outcome"] == o]] for o in FAILURES
                if np.any(full_per[c]["outcome"] == o)} for c in per}}
    data.mkdir(parents=True, exist_ok=True)
    _write(data / "sobol.json", _sig(sobol))
    _write(data / "sensitivity.json", _sig(sens))
    return {"sensitivity": sens, "timing_s": timing}


def main(argv: list[str] | None = None) -> int:
    """Command line of the study (``nox -s sensitivity``)."""
    ap = argparse.ArgumentParser(prog="python -m ehvs_analysis.sweep.failure_study",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--spec", default="reports/data/robustness-sweep.toml")
    ap.add_argument("--runs", default="runs/sensitivity", help="sweep folders (not committed)")
    ap.add_argument("--data", default="reports/data", help="where sobol.json goes")
    ap.add_argument("--base", type=int, default=BASE, help=f"N base points (default {BASE})")
    ap.add_argument("--workers", type=int, default=None)
    args = ap.parse_args(argv)
    try:
        spec = load_spec(args.spec)
        if args.base < 2:
            raise EhvsError(f"--base {args.base}; allowed: an integer >= 2 (a power of 2)")
        t0 = time.monotonic()
        res = run_study(spec, Path(args.runs), Path(args.data), base=args.base,
                        workers=args.workers)
    except EhvsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"wall_s": round(time.monotonic() - t0, 1),
                      **{k: round(v, 1) for k, v in res["timing_s"].items()}}), file=sys.stderr)
    return 0


BASE = 256
"""Default N: (d + 2) N = 2,304 plants, 6,912 runs for the report's spec."""

if __name__ == "__main__":
    sys.exit(main())

