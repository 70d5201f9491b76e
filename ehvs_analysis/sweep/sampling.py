"""The rows of a sweep: unit points by the spec's method, mapped through each key's distribution.

`unit_points` gives ``samples x len(vary)`` points in (0, 1): ``random`` from
``np.random.default_rng(seed)`` (row i is draws ``i*d .. i*d+d-1`` of that stream,
whatever ``samples`` is), ``sobol`` (scrambled, seeded; balanced for a power-of-2
``samples``) and ``lhs`` (Latin hypercube, seeded) from `scipy.stats.qmc`, ``grid``
the Cartesian product of each key's ``levels`` (the last key varies fastest),
``saltelli`` the pick-freeze design of `saltelli_points`.
`draw` maps them by the inverse distribution function of each key:

* ``uniform``: low + u (high - low); an integer field takes low..high inclusive.
* ``loguniform``: exp(ln low + u (ln high - ln low)).
* ``normal``: mean + std Phi^-1(u), truncated to [low, high] when given (the
  inverse of the truncated distribution, so no draw is rejected or clipped).
* ``lognormal``: median exp(sigma Phi^-1(u)), truncated likewise.
* ``choice``: ``values[i]`` with probabilities ``weights`` (default equal).

Everything is drawn in the parent, before a block runs anywhere, so the rows do not
depend on the executor or the number of workers.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from .spec import SweepSpec, Vary

__all__ = ["draw", "saltelli_points", "unit_points"]

_EPS = 2.0**-53


def unit_points(spec: SweepSpec) -> np.ndarray:
    """Points in [0, 1) of shape ``(samples, len(spec.vary))`` by ``spec.method``."""
    d, n = len(spec.vary), spec.samples
    if d == 0:
        return np.zeros((n, 0))
    if spec.method == "random":
        return np.random.default_rng(spec.seed).random((n, d))
    # scipy.stats takes a second to import: only where a Sobol or LHS design is drawn (a
    # sweep's workers import this module and never draw).
    from scipy.stats import qmc

    if spec.method == "sobol":
        with warnings.catch_warnings():  # balance is best at 2^m points; any count is valid
            warnings.filterwarnings("ignore", message="The balance properties of Sobol",
                                    category=UserWarning)
            return qmc.Sobol(d, scramble=True, rng=np.random.default_rng(spec.seed)).random(n)
    if spec.method == "lhs":
        return qmc.LatinHypercube(d, rng=np.random.default_rng(spec.seed)).random(n)
    if spec.method == "saltelli":
        return saltelli_points(d, n // (d + 2), spec.seed)
    axes = [np.array([0.5]) if v.levels == 1 else np.linspace(0.0, 1.0, v.levels)
            for v in spec.vary]
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([m.ravel() for m in mesh], axis=1)


def saltelli_points(d: int, n: int, seed: int) -> np.ndarray:
    """The pick-freeze (Saltelli) design: ``(d + 2) n`` points in [0, 1)^d.

    Two independent n-point matrices A and B are the two halves of one scrambled
    2d-dimensional Sobol sequence (seeded by ``seed``); the rows are A, then B, then for
    each key i = 0 .. d-1 the matrix AB_i, A with its column i taken from B. Each block
    is ``n`` rows, so outputs split back with ``reshape(d + 2, n)``
    (`ehvs_analysis.sweep.sensitivity.pick_freeze`).
    """
    from scipy.stats import qmc

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="The balance properties of Sobol",
                                category=UserWarning)
        ab = qmc.Sobol(2 * d, scramble=True, rng=np.random.default_rng(seed)).random(n)
    a, b = ab[:, :d], ab[:, d:]
    blocks = [a, b]
    for i in range(d):
        m = a.copy()
        m[:, i] = b[:, i]
        blocks.append(m)
    return np.concatenate(blocks, axis=0)


def _inverse(v: Vary, u: np.ndarray) -> np.ndarray:
    if v.dist == "uniform":
        if v.integer:
            return np.minimum(np.floor(v.low + u * (v.high - v.low + 1.0)), v.high)
        return v.low + u * (v.high - v.low)
    if v.dist == "loguniform":
        a, b = math.log(v.low), math.log(v.high)
        return np.exp(a + u * (b - a))
    if v.dist in ("normal", "lognormal"):
        # scipy.special takes 0.4 s to import: only where a normal is drawn (the parent).
        from scipy.special import ndtr, ndtri

        log = v.dist == "lognormal"
        m, s = (math.log(v.median), v.sigma) if log else (v.mean, v.std)

        def z(x: float | None, inf: float) -> float:
            return inf if x is None else ((math.log(x) if log else x) - m) / s

        pa, pb = ndtr(z(v.low, -math.inf)), ndtr(z(v.high, math.inf))
        p = np.clip(pa + u * (pb - pa), _EPS, 1.0 - _EPS)
        x = m + s * ndtri(p)
        if log:
            x = np.exp(x)
        # Round-off at the ends must not leave the truncation.
        lo = -math.inf if v.low is None else v.low
        hi = math.inf if v.high is None else v.high
        return np.clip(x, lo, hi)
    raise AssertionError(v.dist)  # pragma: no cover - choice is handled by draw


def draw(spec: SweepSpec) -> dict[str, np.ndarray]:
    """The value of each varied key for every sample: float, int64, or object (texts).

    For a key with ``format`` the number drawn is returned (its text is
    ``Vary.text``); for ``choice`` the chosen values themselves.
    """
    u = unit_points(spec)
    out: dict[str, np.ndarray] = {}
    for j, v in enumerate(spec.vary):
        col = u[:, j]
        if v.dist == "choice":
            values = v.values or ()
            w = np.array(v.weights if v.weights else [1.0] * len(values))
            edges = np.cumsum(w) / np.sum(w)
            idx = np.minimum(np.searchsorted(edges, col, side="right"), len(values) - 1)
            if spec.method == "grid":
                idx = np.rint(col * (len(values) - 1)).astype(np.int64)
            if all(isinstance(x, int | float) for x in values):
                arr = np.array(values, dtype=np.int64 if v.integer else float)
            else:
                arr = np.array(values, dtype=object)
            out[v.key] = arr[idx]
        else:
            x = _inverse(v, col)
            out[v.key] = x.astype(np.int64) if v.integer else x.astype(float)
    return out
