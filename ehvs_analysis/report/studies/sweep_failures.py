"""How the robustness sweep's runs fail, and what removes it (``sweep_failures.json``).

Every row of the report's sweep names its outcome (``outcome``, ``outcome_cause``:
`analysis.outcomes`, from the engine's tail-window columns). This study counts the
outcomes per controller with their Wilson 95 % intervals, sizes each mode from its tail
window (the offset's steady error, the limit cycle's amplitude and period, never one
sample), explains the stall in numbers (the DSC's pressure-layer cap k2, the flow the
true valve delivers at that cap against the flow the motor and the leak need:
`analysis.authority.stall_test`) and compares that steady-state test's prediction with
the sweep's outcomes; it gives the parameter ranges of each mode's plants beside the
total-order Sobol index of the failure indicator (`sweep`'s ``sobol``), the remedies that
``nox -s sensitivity`` checked by sweeping the same plants again (k2 = 2e9 Pa/s; the
controllers' model on each plant's true valve time constant: committed in
``sensitivity.json``) and, from one extra sweep (`HALF_DIR`), the main shares with every
range shrunk to its middle half (what the set assumes). It proposes; no default changes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ...analysis.authority import plant_arrays, stall_test
from ...sweep.failure_study import design_params, half_range_spec, outcome_counts
from ...sweep.spec import SweepSpec
from ...tables import format_number, markdown_table
from .base import Page, Runs, Study
from .sweep_product import (
    CONTROLLERS,
    LIMITS,
    PARAM_LABELS,
    SWEEP_DIR,
    Share,
    SweepRuns,
    SweepStudy,
    by_controller,
    columns,
    robustness_spec,
    shares,
)
from .sweep_section import WORST_COLUMNS, share_text

__all__ = ["HALF_DIR", "STUDY", "OutcomeCounts", "Remedy", "Spread", "StallMechanism",
           "StalledPlant", "SweepFailures", "half_spec"]

HALF_DIR = "sweeps/robustness-half"
"""The half-range sweep's folder under ``runs/``."""
MAIN_SHARES = ("final_error_pct", "all", "all_but_overshoot")
"""The main shares shown for the half-range set."""


REMEDY_NAMES = {"k2": "wider cap", "true_tau": "true tau_v in the model",
                "k2_true_tau": "both"}


def half_spec() -> SweepSpec:
    """The report's sweep with every range shrunk to its middle half (log-middle for the
    log-uniform leakage), the same seed and plants count."""
    return half_range_spec(robustness_spec())


@dataclass(frozen=True, kw_only=True)
class OutcomeCounts:
    """One controller's runs by outcome: counts, shares (Wilson 95 %), the failure share
    (stall, limit cycle or diverged) and the causes seen (outcome -> cause -> runs)."""

    runs: int
    counts: dict[str, int]
    shares: dict[str, Share]
    failure: Share
    causes: dict[str, dict[str, int]]


@dataclass(frozen=True, kw_only=True)
class Spread:
    """Smallest and largest value of a quantity over some plants (NaN: none)."""

    min: float
    max: float


@dataclass(frozen=True, kw_only=True)
class StalledPlant:
    """One plant a DSC-family controller stalls on: its outcome, the tail-window mean error
    (% of the reference), the parameters that enter the steady state (K_sv and C_L as
    ratios to the design model's), and the steady-state test's numbers at the reference."""

    sample: int
    outcome: str
    tail_error_pct: float
    supply_pressure_pa: float
    valve_gain_ratio: float
    leakage_ratio: float
    torque_nm: float
    deliverable_over_needed: float
    u_at_cap_v: float
    u_needed_v: float


@dataclass(frozen=True, kw_only=True)
class StallMechanism:
    """The steady-state authority test of one DSC-family controller on every plant of the
    sweep, against the sweep's outcomes."""

    k2_pa_s: float
    predicted: int
    stalls: int
    both: int
    predicted_not_stalled: dict[str, str]
    """Sample -> the outcome the sweep gave instead."""
    stalled_not_predicted: tuple[int, ...]
    ratio_of_stalls: Spread
    ratio_of_the_others_min: float
    u_needed_max_v: float
    plants: tuple[StalledPlant, ...]


@dataclass(frozen=True, kw_only=True)
class Remedy:
    """A change checked by sweeping the same plants again (``nox -s sensitivity``)."""

    change: str
    failures: dict[str, Share]
    counts: dict[str, dict[str, int]]


@dataclass(frozen=True, kw_only=True)
class SweepFailures:
    """The failure-mode product (``reports/data/sweep_failures.json``), per controller."""

    outcomes: dict[str, OutcomeCounts]
    offset_pct: dict[str, Spread]
    stall_pct: dict[str, Spread]
    cycle_amplitude_rad_s: dict[str, Spread]
    cycle_period_ms: dict[str, Spread]
    stall: dict[str, StallMechanism]
    region: dict[str, dict[str, Spread]]
    """Mode (stall, limit-cycle, over all DSC-family rows) -> parameter -> its range there."""
    remedies: dict[str, Remedy]
    design_counts_agree: bool
    """Whether ``nox -s sensitivity``'s full set (the same spec) gave the same counts."""
    half_ranges: dict[str, Spread]
    half_shares: dict[str, dict[str, Share]]
    half_outcomes: dict[str, OutcomeCounts]
    convergence_runs: tuple[int, ...]
    """Runs per controller of each prefix of the pick-freeze design (``nox -s sensitivity``)."""
    convergence: dict[str, dict[str, tuple[float, ...]]]
    """Controller -> parameter -> total-order index of IAE at each of `convergence_runs`."""


def runs() -> list[SweepRuns]:
    """The report's sweep and its half-range sweep."""
    return [SweepRuns(), SweepRuns(HALF_DIR, half_spec)]


def _counts(rows: dict[str, np.ndarray]) -> OutcomeCounts:
    c = outcome_counts(rows)
    return OutcomeCounts(runs=c["runs"], counts=c["counts"],
                         shares={o: Share(**f) for o, f in c["fractions"].items()},
                         failure=Share(**c["failure"]), causes=c["causes"])


def _spread(x: np.ndarray) -> Spread:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return Spread(min=float(x.min()), max=float(x.max())) if x.size else Spread(
        min=float("nan"), max=float("nan"))


def _stall(spec: SweepSpec, c: str, rows: dict[str, np.ndarray]) -> StallMechanism:
    cfg = spec.config(c)
    ctl, model = cfg.controller, cfg.controller.model
    plant = plant_arrays(cfg.params, **{k.split(".", 1)[1]: rows[k].astype(float)
                                        for k in rows if k.startswith("plant.")
                                        and not k.endswith(":value")})
    ref = cfg.scenario.reference_steps[-1][1]
    tl = rows["scenario.torque_steps:value"].astype(float)
    t = stall_test(plant, ctl, omega_rad_s=ref, torque_nm=tl)
    oc = rows["outcome"].astype(str)
    stall, pred = oc == "stall", np.asarray(t.stalls, dtype=bool)
    err = 100.0 * rows["tail_mean_error_rad_s"].astype(float) / ref
    plants = tuple(StalledPlant(
        sample=int(rows["sample"][i]), outcome=str(oc[i]), tail_error_pct=float(err[i]),
        supply_pressure_pa=float(plant["supply_pressure_pa"][i]),
        valve_gain_ratio=float(plant["valve_gain_m2_v"][i] / model.valve_gain_m2_v),
        leakage_ratio=float(plant["leakage_m5_n_s"][i] / model.leakage_m5_n_s),
        torque_nm=float(tl[i]), deliverable_over_needed=float(t.ratio[i]),
        u_at_cap_v=float(t.u_at_cap_v[i]), u_needed_v=float(t.u_needed_v[i]))
        for i in np.flatnonzero(stall | pred))
    return StallMechanism(
        k2_pa_s=ctl.dsc.k2_pa_s, predicted=int(pred.sum()), stalls=int(stall.sum()),
        both=int((pred & stall).sum()),
        predicted_not_stalled={str(int(rows["sample"][i])): str(oc[i])
                               for i in np.flatnonzero(pred & ~stall)},
        stalled_not_predicted=tuple(int(s) for s in rows["sample"][stall & ~pred]),
        ratio_of_stalls=_spread(t.ratio[stall]),
        ratio_of_the_others_min=float(np.min(t.ratio[~stall & ~pred])),
        u_needed_max_v=float(np.max(t.u_needed_v)), plants=plants)


def _remedies(sens: Mapping[str, Any]) -> dict[str, Remedy]:
    out = {}
    for name, r in sens["remedies"].items():
        change = ", ".join(f"{k} = {format_number(v, '.3g') if isinstance(v, float) else v}"
                           for k, v in r["change"].items())
        out[name] = Remedy(change=change,
                           failures={c: Share(**o["failure"]) for c, o in r["outcomes"].items()},
                           counts={c: o["counts"] for c, o in r["outcomes"].items()})
    return out


def compute(runs: Runs, done: Mapping[str, Any]) -> SweepFailures:
    """Outcome counts, mode sizes, the stall test, the regions, remedies and the half set."""
    import json

    spec = robustness_spec()
    per = by_controller(columns(runs[SWEEP_DIR]))
    half = by_controller(columns(runs[HALF_DIR]))
    sens = json.loads((runs.data_dir / "sensitivity.json").read_text())
    dsc_family = [c for c in CONTROLLERS if getattr(spec.config(c).controller, "dsc", None)]
    outcomes = {c: _counts(r) for c, r in per.items()}
    full = sens["sets"]["full"]["outcomes"]

    def sel(rows: dict[str, np.ndarray], mode: str) -> np.ndarray:
        return rows["outcome"].astype(str) == mode

    def over(mode: str, f: Any) -> dict[str, Spread]:
        return {c: _spread(f(r)[sel(r, mode)]) for c, r in per.items()}

    params = [p for p in PARAM_LABELS if p in per["dsc"]]
    region = {mode: {p: _spread(np.concatenate([per[c][p][sel(per[c], mode)].astype(float)
                                                for c in dsc_family])) for p in params}
              for mode in ("stall", "limit-cycle")}
    return SweepFailures(
        outcomes=outcomes,
        offset_pct=over("offset", lambda r: 100 * np.abs(r["tail_mean_error_rad_s"].astype(float)
                                                        / r["tail_reference_rad_s"].astype(float))),
        stall_pct=over("stall", lambda r: 100 * r["tail_mean_error_rad_s"].astype(float)
                       / r["tail_reference_rad_s"].astype(float)),
        cycle_amplitude_rad_s=over("limit-cycle", lambda r: r["tail_amplitude_rad_s"]),
        cycle_period_ms=over("limit-cycle", lambda r: 1e3 * r["tail_period_s"].astype(float)),
        stall={c: _stall(spec, c, per[c]) for c in dsc_family},
        region=region, remedies=_remedies(sens),
        design_counts_agree=all(full[c]["counts"] == outcomes[c].counts for c in CONTROLLERS),
        half_ranges={v.key: Spread(min=v.low, max=v.high) for v in half_spec().vary},
        half_shares={c: {k: v for k, v in shares(r).items() if k in MAIN_SHARES}
                     for c, r in half.items()},
        half_outcomes={c: _counts(r) for c, r in half.items()},
        convergence_runs=tuple(int(x["runs"]) for x in sens["convergence"]["pid"]["iae"]),
        convergence={c: {p: tuple(math.nan if x["total"][i] is None else x["total"][i]
                                  for x in sens["convergence"][c]["iae"])
                         for i, p in enumerate(design_params(spec))} for c in CONTROLLERS},
    )


def _plot_convergence(data: SweepFailures) -> Any:
    from ..figures import new_figure

    fig, axes = new_figure(1, len(CONTROLLERS), figsize=(12, 3.6), layout="constrained")
    runs = np.asarray(data.convergence_runs, dtype=float)
    for ax, c in zip(np.atleast_1d(axes), CONTROLLERS, strict=True):
        for p, y in data.convergence[c].items():
            ax.plot(runs, np.asarray(y, dtype=float), marker="o", ms=3, lw=1,
                    label=PARAM_LABELS[p].split(" (")[0])
        ax.set_xscale("log")
        ax.set_xlabel("runs of the design (per controller)", fontsize=8)
        ax.set_ylabel("Sobol total of IAE", fontsize=8)
        ax.set_title(c, fontsize=10)
    np.atleast_1d(axes)[0].legend(fontsize=6)
    return fig



def _g(x: float, spec: str = ".3g") -> str:
    return format_number(x, spec)


def _range(s: Spread, scale: float = 1.0, spec: str = ".3g") -> str:
    return "–" if not np.isfinite(s.min) else (
        _g(s.min * scale, spec) if s.min == s.max else
        f"{_g(s.min * scale, spec)} to {_g(s.max * scale, spec)}")


def _count_text(o: OutcomeCounts, mode: str) -> str:
    s = o.shares[mode]
    return f"{o.counts[mode]} ({100 * s.lo:.1f}-{100 * s.hi:.1f} %)"


def section(data: SweepFailures, page: Page) -> str:
    """The failure modes, the stall mechanism, the remedies and the half-range set."""
    sweep: SweepStudy = page.products["sweep"]
    modes = ("tracks", "offset", "limit-cycle", "stall", "diverged")
    counts = [[c, *(_count_text(data.outcomes[c], m) for m in modes),
               share_text(data.outcomes[c].failure)] for c in CONTROLLERS]
    sizes = "; ".join(
        f"{c}: offsets {_range(data.offset_pct[c])} %, stalls at {_range(data.stall_pct[c])} %, "
        f"limit cycles of amplitude {_range(data.cycle_amplitude_rad_s[c])} rad/s and period "
        f"{_range(data.cycle_period_ms[c])} ms" for c in CONTROLLERS if c != "pid")
    st = data.stall
    k2 = _g(next(iter(st.values())).k2_pa_s)
    stall_rows = [[c, p.sample, p.outcome, _g(p.tail_error_pct), _g(p.supply_pressure_pa / 1e6),
                   _g(p.valve_gain_ratio, ".2f"), _g(p.leakage_ratio, ".2f"), _g(p.torque_nm),
                   _g(p.deliverable_over_needed), _g(p.u_at_cap_v), _g(p.u_needed_v)]
                  for c, m in st.items() for p in m.plants]
    test = "; ".join(
        f"{c}: predicts {m.predicted}, the sweep has {m.stalls} stalls, {m.both} of them "
        "predicted"
        + (f"; predicted but not stalled: {', '.join(f'{s} ({o})' for s, o in m.predicted_not_stalled.items())}"
           if m.predicted_not_stalled else "")
        + (f"; stalled unpredicted: {', '.join(map(str, m.stalled_not_predicted))}"
           if m.stalled_not_predicted else "")
        + f"; deliverable/needed {_range(m.ratio_of_stalls)} on the stalls, at least "
        f"{_g(m.ratio_of_the_others_min)} on the plants with neither"
        for c, m in st.items())
    scale = {k: s for k, _, s in WORST_COLUMNS}
    heads = {k: h for k, h, _ in WORST_COLUMNS}
    family = [c for c in CONTROLLERS if c in st]
    region = [[heads[p], _range(Spread(min=sweep.ranges[p.split(":")[0]].low,
                                       max=sweep.ranges[p.split(":")[0]].high), scale[p]),
               _range(data.region["stall"][p], scale[p]),
               _range(data.region["limit-cycle"][p], scale[p]),
               *(_g(sweep.sobol[c]["failure"][p].total.value, ".2f") for c in family)]
              for p in data.region["stall"]]
    rem = [[REMEDY_NAMES.get(name, name), r.change, *(f"{share_text(r.failures[c])}; offsets {r.counts[c]['offset']}"
                              for c in family)] for name, r in data.remedies.items()]
    base = [["as drawn", "", *(f"{share_text(data.outcomes[c].failure)}; offsets "
                               f"{data.outcomes[c].counts['offset']}" for c in family)]]
    half = [[c, *(f"{share_text(sweep.fractions[c][k])} -> {share_text(data.half_shares[c][k])}"
                  for k in MAIN_SHARES),
             f"{share_text(data.outcomes[c].failure)} -> {share_text(data.half_outcomes[c].failure)}"]
            for c in CONTROLLERS]
    conv = page.figure(_plot_convergence(data), "sweep-sobol-convergence.png")
    lc_tau = data.region["limit-cycle"]["plant.valve_time_constant_s"]
    u_need = max(m.u_needed_max_v for m in st.values())
    return "\n".join([
        f"## {STUDY.title}",
        "",
        "Each run of the sweep above is named by what its last 0.2 s show (`outcome` in "
        "`results.parquet`): it tracks (mean error within 0.5 % of the reference), holds an "
        "offset (within the 2 % settling band), holds a limit cycle (at least four "
        "reversals with an amplitude beyond 0.5 %), stalls (beyond 2 % for good) or diverges. "
        "Runs per outcome and controller, with the Wilson 95 % interval of the share "
        "(failure: stall, limit cycle or diverged)"
        + (", the same counts as `nox -s sensitivity` found on the same spec" if
           data.design_counts_agree else "; `nox -s sensitivity` found other counts on the "
           "same spec: its committed data is out of date") + ":",
        "",
        markdown_table(["controller", *modes, "failure"], counts),
        "",
        f"Sizes from the tail window: {sizes}. The offsets are the boundary layer's steady "
        "error (inside the 2 % band); a limit cycle's final error is one sample of its "
        "oscillation, so the window's amplitude and period size it instead.",
        "",
        "### The stall: the pressure layer's cap",
        "",
        "Outside its pressure layer the DSC's correction k2 s(x2/phi_2) is capped at k2 = "
        f"{k2} Pa/s. With the speed far below the reference both surfaces leave their layers, "
        "and the valve-area target is the nominal model's flow inverse at that cap; in "
        "steady state the true valve then delivers the flow below (`stall_test`), against "
        "the flow the motor and the leak need at the reference (40 rad/s) under the plant's "
        "load. Where the deliverable flow falls short the loop cannot hold the reference "
        "however long it waits, though no voltage limit is reached: the plant needs at "
        f"most {_g(u_need)} V on every plant of the sweep (u_max 10 V), and PID, which has "
        "no such cap, tracks them all. The steady-state test against the sweep's outcomes: "
        f"{test}.",
        "",
        markdown_table(["controller", "sample", "outcome", "tail error %", "P_s MPa",
                        "K_sv / K_sv'", "C_L / C_L'", "T_L N m", "deliverable / needed",
                        "u at cap V", "u needed V"], stall_rows),
        "",
        "Where each mode lies: the range of each parameter over the DSC-family plants that "
        "stall or hold a limit cycle, beside the full range and the total-order Sobol index "
        "of the failure indicator (what drives failure, from the pick-freeze design):",
        "",
        markdown_table(["parameter", "sweep range", "stall plants", "limit-cycle plants",
                        *(f"Sobol total of failure, {c}" for c in family)], region),
        "",
        "The stall plants sit where the four parameters of the steady-state test meet: a "
        "weak valve, a low supply and a large load, most with high leakage; bulk modulus, "
        "inertia and the valve time constant do not enter the test. The limit cycles lie at "
        f"slow valves (tau_v {_range(lc_tau, 1e3)} ms; the design model assumes "
        f"{_g(robustness_spec().config('dsc').controller.model.valve_time_constant_s * 1e3)} ms).",
        "",
        "The total-order indices of IAE against the number of runs of the pick-freeze "
        "design (its prefixes of 2^k base points): where a few tail plants hold most of the "
        "variance (DSC, adaptive DSC) the estimates settle slowly and can exceed 1, and their "
        "bootstrap intervals above are wide; PID's settle early. The indices of log IAE and of "
        "the failure indicator are in `reports/data/sobol.json`.",
        "",
        f"![convergence]({conv})",
        "",
        "### Remedies, checked by a second sweep of the same plants",
        "",
        "Each change below ran every DSC-family row of the sweep again (`nox -s "
        "sensitivity`, committed in `reports/data/sensitivity.json`); failure share with its "
        "Wilson 95 % interval, and the offsets that remain:",
        "",
        markdown_table(["remedy", "change", *family], base + rem),
        "",
        "Proposed, not switched: k2 = 2e9 Pa/s lies inside the tuning bounds and widens the "
        "cap past every stall of the set; a design model holding the plant's true valve "
        "time constant removes the limit cycles. The defaults stay as the paper gives them, "
        "and every other table of this report uses them.",
        "",
        "### What the set assumes",
        "",
        "Every share above holds for the plausible set as drawn (independent parameters, "
        "uniform or log-uniform within docs/model.md's ranges). With every range shrunk to "
        "its middle half (one extra sweep of the same size and seed: "
        + "; ".join(f"{PARAM_LABELS.get(k, PARAM_LABELS.get(f'{k}:value', k))} "
                    f"{_range(r)}" for k, r in data.half_ranges.items())
        + "), the main shares move as follows (full -> half):",
        "",
        markdown_table(["controller", *(LIMITS[k][0] if k in LIMITS else
                                        {"all": "all four"}.get(k, k.replace("_", " "))
                                        for k in MAIN_SHARES), "failure"], half),
        "",
    ])


STUDY = Study(name="sweep_failures",
              title="Failure modes over the plausible plants (sweep)",
              product=SweepFailures, runs=runs, compute=compute, section=section,
              after=("sweep",),
              # committed by `nox -s sensitivity` (remedies, and its own count of the set)
              inputs=("sensitivity",))
