"""Verdicts as curves over the stated budgets (`budgets`), holding only where every seed agrees.

For each family and measure, a curve gives the best value of the measure among the front
points whose TV(u) is within each cap of `budgets.TV_CAPS_V` (every front point already
meets the disk-margin floor, a constraint of the tuning):

``iae_rad``, ``torque_dip_rad_s``
    The tuned objectives, on each seed's own front (``seeds``: one curve per seed, the
    band) and on the union front (``union``); TV(u) as tuned.
``settling_s``, ``held_out_worst_iae_rad``
    Settling time of the start-up and the worst IAE over the held-out plants
    (`validation`), on the union front (validated; no seed band), with TV(u) the mean over
    the fresh noise seeds.

A claim compares two families on one measure at each cap: ``"A"`` where family A's worst
seed is better than family B's best seed (for the union-only measures: A's union value is
better), ``"B"`` the other way round, ``"seeds disagree"`` otherwise, and ``"not found in
N evaluations: FAMILY"`` where a family has no front point within the cap (N: all its
seeds' evaluations).
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from typing import Any

from .budgets import ALPHA_FLOOR, FAIL_PCT, TV_CAPS_V

__all__ = ["MEASURES", "best_under_caps", "claim", "family_curves", "verdict_document"]

MEASURES = ("iae_rad", "torque_dip_rad_s", "settling_s", "held_out_worst_iae_rad")
"""The measures a verdict curve is drawn for (module docstring)."""
_TUNED = ("iae_rad", "torque_dip_rad_s")


def best_under_caps(points: Sequence[Mapping[str, Any]], measure: str, tv_key: str = "tv_u_noise_v",
                    caps: Sequence[float] = TV_CAPS_V) -> list[float | None]:
    """The smallest ``measure`` among ``points`` (objective dicts) with ``tv_key`` <= each
    cap; None where none is within a cap (or none has the measure)."""
    out = []
    for cap in caps:
        vals = [p[measure] for p in points
                if p.get(tv_key) is not None and p[tv_key] <= cap and p.get(measure) is not None]
        out.append(min(vals) if vals else None)
    return out


def family_curves(entry: Mapping[str, Any], caps: Sequence[float] = TV_CAPS_V) -> dict[str, Any]:
    """``{MEASURE: {"union": [...], "seeds": {SEED: [...]} or None}}`` of a family's entry."""
    union = [p["objectives"] for p in entry["front"]]
    validated = [v["objectives"] for v in entry.get("validation", {}).get("front", [])]
    out: dict[str, Any] = {}
    for m in _TUNED:
        out[m] = {"union": best_under_caps(union, m, caps=caps),
                  "seeds": {s: best_under_caps(pts, m, caps=caps)
                            for s, pts in entry.get("seed_fronts", {}).items()}}
    out["settling_s"] = {"union": best_under_caps(validated, "settling_s", caps=caps), "seeds": None}
    out["held_out_worst_iae_rad"] = {"union": best_under_caps(validated, "worst_iae_rad", caps=caps),
                                     "seeds": None}
    return out


def claim(a: str, b: str, ca: Mapping[str, Any], cb: Mapping[str, Any], evals_a: int,
          evals_b: int) -> list[str]:
    """Per cap, which family is better on a measure's curves ``ca``, ``cb`` (module docstring)."""
    out = []
    for k in range(len(ca["union"])):
        missing = [f"{n}" for n, c in ((a, ca), (b, cb)) if c["union"][k] is None]
        if missing:
            n = {a: evals_a, b: evals_b}
            out.append("not found in " + ", ".join(f"{n[f]} evaluations: {f}" for f in missing))
            continue
        if not ca["seeds"] or not cb["seeds"]:
            va, vb = [ca["union"][k]], [cb["union"][k]]
        else:
            va, vb = [v[k] for v in ca["seeds"].values()], [v[k] for v in cb["seeds"].values()]
        if any(v is None for v in va + vb):
            out.append("seeds disagree")
        elif max(va) < min(vb):
            out.append(a)
        elif max(vb) < min(va):
            out.append(b)
        else:
            out.append("seeds disagree")
    return out


def verdict_document(doc: Mapping[str, Any], caps: Sequence[float] = TV_CAPS_V) -> dict[str, Any]:
    """``{"budgets": {...}, "verdicts": {"curves": {FAMILY: ...}, "claims": [...]}}`` of a
    tuning document whose families carry ``front``, ``seed_fronts``, ``evaluations`` and
    ``validation``."""
    fams = doc["families"]
    curves = {name: family_curves(e, caps) for name, e in fams.items()}
    evals = {name: int(sum(e.get("evaluations", {}).values())) for name, e in fams.items()}
    claims = []
    for m in MEASURES:
        for a, b in itertools.combinations(fams, 2):
            claims.append({"measure": m, "families": [a, b],
                           "better": claim(a, b, curves[a][m], curves[b][m], evals[a], evals[b])})
    return {"budgets": {"tv_caps_v": list(caps), "alpha_floor": ALPHA_FLOOR, "fail_pct": FAIL_PCT},
            "verdicts": {"curves": curves, "claims": claims}}
