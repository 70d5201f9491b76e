"""Sensitivity by variance: Sobol indices from a pick-freeze sweep, rank correlations beside.

A sweep with ``method = "saltelli"`` runs (d + 2) N plants (`sampling.saltelli_points`):
blocks A, B and AB_i (A with key i from B). For an output y (per plant, one controller)
with f_A, f_B, f_AB_i its values on those blocks, centred by the mean of f_A and f_B,
and V the variance of f_A and f_B together (the independent blocks):

* first order (Saltelli et al. 2010): S_i = mean(f_B (f_AB_i - f_A)) / V, the share of
  V that key i explains alone;
* total order (Jansen 1999): S_Ti = mean((f_A - f_AB_i)^2) / (2 V), the share that
  involves key i at all (alone or with others). sum S_i <= 1 <= sum S_Ti; the gap is
  interactions.

The 95 % intervals are percentile bootstrap intervals over the N base points (the
rows j of all d + 2 blocks resampled together, `BOOTSTRAP` resamples, seeded). An
output without variance has no indices (None in the JSON).

`partial_rank_correlation` (PRCC) is the correlation of the ranks of x_i and y once the
ranks of the other keys are regressed out of both; `spearman` the plain rank
correlation. Both measure monotone association, not variance shares: a parameter that
acts only through an interaction can have a small rank correlation and a large total
index.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ..errors import ParameterError

__all__ = ["BOOTSTRAP", "convergence", "partial_rank_correlation", "pick_freeze",
           "sobol_indices", "sobol_table", "spearman"]

BOOTSTRAP = 1000
"""Bootstrap resamples of the intervals."""
CONFIDENCE = 0.95


def pick_freeze(y: Any, d: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split a saltelli design's outputs (length (d + 2) N, rows in design order) into
    f_A (N,), f_B (N,) and f_AB (d, N)."""
    y = np.asarray(y, dtype=float).ravel()
    if d < 1 or y.size % (d + 2) or y.size // (d + 2) < 2:
        raise ParameterError(f"{y.size} outputs for d = {d}; allowed: (d + 2) N, N >= 2")
    blocks = y.reshape(d + 2, -1)
    return blocks[0], blocks[1], blocks[2:]


def _indices(fa: np.ndarray, fb: np.ndarray, fab: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First and total order along the last axis (rows of the bootstrap in front)."""
    mean = 0.5 * (fa.mean(axis=-1, keepdims=True) + fb.mean(axis=-1, keepdims=True))
    fa, fb = fa - mean, fb - mean
    fab = fab - mean[..., None, :]
    var = 0.5 * (np.mean(fa * fa, axis=-1) + np.mean(fb * fb, axis=-1))
    with np.errstate(divide="ignore", invalid="ignore"):
        first = np.mean(fb[..., None, :] * (fab - fa[..., None, :]), axis=-1) / var[..., None]
        total = 0.5 * np.mean((fa[..., None, :] - fab) ** 2, axis=-1) / var[..., None]
    return first, total


def sobol_indices(y: Any, d: int, *, bootstrap: int = BOOTSTRAP, seed: int = 0,
                  confidence: float = CONFIDENCE) -> dict[str, np.ndarray]:
    """First- and total-order indices of each of the d keys, with bootstrap intervals.

    Returns ``first``, ``first_lo``, ``first_hi``, ``total``, ``total_lo``, ``total_hi``
    (arrays of d; NaN when y has no variance).
    """
    fa, fb, fab = pick_freeze(y, d)
    if not (np.all(np.isfinite(fa)) and np.all(np.isfinite(fb)) and np.all(np.isfinite(fab))):
        raise ParameterError("outputs hold NaN or inf; allowed: finite values (impute first)")
    first, total = _indices(fa, fb, fab)
    n = fa.size
    rng = np.random.default_rng(seed)
    fs, ts = [], []
    for start in range(0, bootstrap, 50):
        idx = rng.integers(0, n, size=(min(50, bootstrap - start), n))
        f, t = _indices(fa[idx], fb[idx], np.moveaxis(fab[:, idx], 0, 1))
        fs.append(f)
        ts.append(t)
    q = [(1.0 - confidence) / 2.0, (1.0 + confidence) / 2.0]
    out = {"first": first, "total": total}
    for name, samples in (("first", fs), ("total", ts)):
        s = np.concatenate(samples, axis=0)
        if np.all(np.isfinite(out[name])):
            lo, hi = np.quantile(s, q, axis=0)
        else:
            lo = hi = np.full(d, math.nan)
        out[f"{name}_lo"], out[f"{name}_hi"] = lo, hi
    return out


def _interval(v: float, lo: float, hi: float) -> dict[str, float | None]:
    def f(x: float) -> float | None:
        return float(x) if math.isfinite(x) else None

    return {"value": f(v), "lo": f(lo), "hi": f(hi)}


def sobol_table(outputs: Mapping[str, Any], parameters: Sequence[str], *,
                bootstrap: int = BOOTSTRAP, seed: int = 0) -> dict[str, dict[str, Any]]:
    """``{OUTPUT: {PARAMETER: {"first": {"value", "lo", "hi"}, "total": {...}}}}`` for each
    output (values in design order) and the d ``parameters`` (the design's key order)."""
    d = len(parameters)
    table: dict[str, dict[str, Any]] = {}
    for name, y in outputs.items():
        r = sobol_indices(y, d, bootstrap=bootstrap, seed=seed)
        table[name] = {p: {"first": _interval(r["first"][i], r["first_lo"][i], r["first_hi"][i]),
                           "total": _interval(r["total"][i], r["total_lo"][i], r["total_hi"][i])}
                       for i, p in enumerate(parameters)}
    return table


def convergence(y: Any, d: int, sizes: Sequence[int], *, bootstrap: int = 200,
                seed: int = 0) -> list[dict[str, Any]]:
    """The indices from the first n base points of each block, for each n of ``sizes``
    (a Sobol design's prefix is itself balanced at powers of 2): a list of
    ``{"n": n, "runs": (d + 2) n, "first": [...], "total": [...], intervals}``."""
    fa, fb, fab = pick_freeze(y, d)
    out = []
    for n in sizes:
        if not 2 <= n <= fa.size:
            raise ParameterError(f"size {n}; allowed: 2 .. {fa.size} base points")
        yy = np.concatenate([fa[:n], fb[:n], fab[:, :n].ravel()])
        r = sobol_indices(yy, d, bootstrap=bootstrap, seed=seed)
        out.append({"n": int(n), "runs": int((d + 2) * n),
                    **{k: [None if not math.isfinite(x) else float(x) for x in v]
                       for k, v in r.items()}})
    return out


def _ranks(x: np.ndarray) -> np.ndarray:
    from scipy.stats import rankdata

    return rankdata(x, axis=0)


def spearman(x: Any, y: Any) -> np.ndarray:
    """Spearman rank correlation of each column of x (n, d) with y (n,)."""
    rx, ry = _ranks(np.asarray(x, dtype=float)), _ranks(np.asarray(y, dtype=float))
    rx = rx - rx.mean(axis=0)
    ry = ry - ry.mean()
    with np.errstate(divide="ignore", invalid="ignore"):
        return (rx * ry[:, None]).sum(axis=0) / np.sqrt((rx * rx).sum(axis=0) * (ry @ ry))


def partial_rank_correlation(x: Any, y: Any) -> np.ndarray:
    """PRCC of each column of x (n, d) with y (n,): the correlation of the residuals of
    rank(x_i) and rank(y) after a least-squares fit on the ranks of the other columns."""
    x = np.asarray(x, dtype=float)
    rx, ry = _ranks(x), _ranks(np.asarray(y, dtype=float))
    n, d = rx.shape
    out = np.empty(d)
    for i in range(d):
        others = np.column_stack([np.ones(n), np.delete(rx, i, axis=1)])
        res_x = rx[:, i] - others @ np.linalg.lstsq(others, rx[:, i], rcond=None)[0]
        res_y = ry - others @ np.linalg.lstsq(others, ry, rcond=None)[0]
        den = math.sqrt(float(res_x @ res_x) * float(res_y @ res_y))
        out[i] = float(res_x @ res_y) / den if den > 0 else math.nan
    return out
