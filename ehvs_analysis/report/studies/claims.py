"""The paper's claims, checked case by case with the other studies' products (``claims.json``).

Each claim gets a verdict, ``holds``, ``does not hold`` or ``depends on tuning``, and
the numbers that decide it. The rules are stated next to each claim so the verdict can
be recomputed by hand from the tables of the report; each claim says how its numbers
read in the table (`claims_numbers`: the claims' words and `NUMBERS`, by those words). The
products are those read back from ``reports/data`` (rounded as the tables show them).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

from ...analysis.metrics import RunMetrics, SegmentMetrics
from ...controllers import DSC_FAMILY, PAPER_CONTROLLERS, PAPER_DSC
from ...estimation.noise import SETTLE_BAND
from ...model.scenarios import SCENARIOS
from ...tables import markdown_table
from ..products import omit_none
from .adaptation import AdaptationStudy
from .base import TRACK_PCT, Page, Study
from .chattering import ChatteringStudy
from .claims_numbers import (
    DEVIATES,
    LEARNS,
    NUMBERS,
    OVERSHOOT,
    PAPER_LAW,
    RECOVERS,
    RISES,
    SETTLES,
    SIGN,
    STABLE,
    TRACKS,
    V_DECREASES,
    VA_DECREASES,
)
from .gamma_sweep import GammaSweepRow, GammaSweepStudy
from .lyapunov import LyapunovStudy
from .margins import MarginsStudy
from .metrics import CASES
from .torque_learning import TorqueLearningStudy

__all__ = ["STUDY", "Claim", "ClaimsStudy"]


@dataclass(frozen=True, kw_only=True)
class Claim:
    """One of the paper's claims: its words, the rule that decides it, the verdict
    (``holds``, ``does not hold``, ``depends on tuning``), the numbers the rule read (their
    shape is the claim's own) and a note (None: none, and absent from the JSON)."""

    claim: str
    rule: str
    verdict: str
    numbers: dict[str, Any]
    note: str | None = field(default=None, metadata=omit_none())


@dataclass(frozen=True, kw_only=True)
class ClaimsStudy:
    """The claims product (``reports/data/claims.json``), in the claims' order, and the
    cases and thresholds its rules use (their words read them from here)."""

    STEP_CASES: ClassVar[tuple[str, ...]] = ("constant", "reference-change")
    """The cases whose reference steps the speed and overshoot claims pair, DSC beside PID."""
    MARKED_RATIO: ClassVar[float] = 3.0
    """"Markedly less overshoot": PID's at least this many times DSC's, at every step."""
    RECOVERY_LIMIT_S: ClassVar[float] = 0.5
    """"Recover quickly": back within 10 % of the peak deviation for good within this (s)."""
    LEARNT_TORQUE_NM: ClassVar[float] = SCENARIOS["torque-step"].torque_steps[-1][1]
    """The torque the adaptive law is to take in: the torque-step case's after its step."""
    LEARNT_WITHIN_NM: ClassVar[float] = 0.014
    """How close (N m) its final estimate must come: 1 % of the learnt torque."""

    claims: tuple[Claim, ...]


def _m(data: Mapping[str, Any], case: str, ctrl: str) -> RunMetrics:
    """A paper run's metrics."""
    return data["metrics"].of(case, ctrl)


def _ref_segments(m: RunMetrics) -> list[SegmentMetrics]:
    return [s for s in m.segments if s.kind == "reference"]


def _torque_segment(m: RunMetrics) -> SegmentMetrics:
    return next(s for s in m.segments if s.kind == "torque")


def _margins(data: Mapping[str, Any]) -> MarginsStudy | None:
    """The margins product; None if absent."""
    return data.get("margins")


def _num(x: float | None) -> float:
    return float("nan") if x is None else float(x)


def _verdict(passes: Iterable[bool]) -> str:
    """``holds`` where every case passes, ``depends on tuning`` where some do, else ``does
    not hold``."""
    passes = list(passes)
    return "holds" if all(passes) else "depends on tuning" if any(passes) else "does not hold"


def _step_pairs(data: Mapping[str, Any]) -> Iterator[tuple[str, SegmentMetrics, SegmentMetrics]]:
    """Every reference step of the paper's DSC controllers in the step cases beside PID's
    same step: (``CASE@STARTs/CONTROLLER``, its segment, PID's)."""
    for case in ClaimsStudy.STEP_CASES:
        for ctrl in PAPER_DSC:
            for sd, sp in zip(_ref_segments(_m(data, case, ctrl)),
                              _ref_segments(_m(data, case, "pid")), strict=True):
                yield f"{case}@{sd.start_s:g}s/{ctrl}", sd, sp


def _integrated_error_note(data: Mapping[str, Any]) -> str:
    """IAE of PI against DSC per case: the integrated error the claim's rule leaves out."""
    parts = []
    for case in CASES:
        p, d = _m(data, case, "pid").iae, _m(data, case, "dsc").iae
        parts.append(f"{case} {_num(p):.3g} vs {_num(d):.3g} rad")
    return ("On integrated error the order is the PI's (IAE, PI vs DSC: " + "; ".join(parts)
            + "): the ramp at k1 accumulates error. ")


def _bandwidth_note(data: Mapping[str, Any]) -> str:
    """Crossovers at each loop's worst break point (the margins the report leads with)."""
    margins = _margins(data)
    if margins is None or not {"pid", "dsc"} <= set(margins.loops):
        return ""
    pid, dsc = margins.loops["pid"], margins.loops["dsc"]
    wp, wd = pid.margins.crossover_rad_s, dsc.margins.crossover_rad_s
    bp = pid.break_point, dsc.break_point
    return (f"At their worst break points (PI: {bp[0]}, DSC: {bp[1]}) the PI crosses over at "
            f"{wp:.4g} rad/s, DSC at {wd:.4g} rad/s ({wd / wp:.2g} times higher, with a "
            "pressure sensor and the plant model inside): much of the factor is bandwidth. ")


def _structural_offset_pct(phi_1: float, k1: float, step_nm: float = 0.7,
                           ref_rad_s: float = 40.0) -> float:
    """The non-adaptive DSC's boundary-layer offset phi_1 dT/(J k1), % of the reference."""
    from ...model.params import PlantParams

    return 100.0 * phi_1 * step_nm / (PlantParams().inertia_kg_m2 * k1) / ref_rad_s


def _pid_form_note(data: Mapping[str, Any], what: str) -> str:
    """The same comparison against the tuner's PID form (crossover 4.4 times higher)."""
    margins = _margins(data)
    design = None if margins is None else margins.pid_tuning.designs.get("PID")
    if design is None:
        return ""
    cases = design.paper_cases
    wc = design.margins.crossover_rad_s
    if what == "settling":
        s = cases["constant"].settling_time_s
        dsc = _num(_ref_segments(_m(data, "constant", "dsc"))[0].settling_time_s)
        return (f"Against the tuner's PID form (crossover {wc:.3g} rad/s, section *Linear "
                f"analysis*) start-up settling is {s:.3g} s vs DSC {dsc:.3g} s: about a tie.")
    peak = cases["torque-step"].peak_deviation_rad_s
    ad = _num(_torque_segment(_m(data, "torque-step", "adaptive-dsc")).peak_deviation_rad_s)
    return (f"Against the tuner's PID form (crossover {wc:.3g} rad/s) the peak deviation is "
            f"{peak:.3g} rad/s, {peak / ad:.3g} times adaptive DSC's {ad:.3g} rad/s.")


def _tracking_note(finals: dict[str, float]) -> str:
    from ...controllers import DscGains

    g, wide = DscGains(), ChatteringStudy.PROTOTYPE_LAYER
    dsc = max((v for k, v in finals.items() if k.endswith("/dsc")), default=float("nan"))
    return (f"Plain DSC passes ({dsc:.3g} %) because its speed layer phi_1 was narrowed to "
            f"{g.phi_1_rad_s:g} rad/s to meet this very {TRACK_PCT:g} % rule: after the torque "
            "step it keeps the boundary layer's offset phi_1 dT/(J k1) = "
            f"{_structural_offset_pct(g.phi_1_rad_s, g.k1_rad_s2):.3g} %, a structural error, "
            f"not a tracking one. With the prototype's layer (phi_1 = {wide['phi_1_rad_s']:g} "
            f"rad/s, k1 = {wide['k1_rad_s2']:g}) it is "
            f"{_structural_offset_pct(wide['phi_1_rad_s'], wide['k1_rad_s2']):.2g} % and the row "
            "fails. The PI and "
            "adaptive DSC have integral action and no such offset.")


def _gamma_note(sweep: tuple[GammaSweepRow, ...], passes: dict[str, bool], lim: float) -> str:
    def row(r: GammaSweepRow) -> str:
        return (f"gamma {r.gamma:g}: overshoot {_num(r.startup_overshoot_pct):.3g} %, "
                f"final error {_num(r.final_error_pct):.2g} %, learning time constant "
                f"{_num(r.learning_time_constant_s):.2g} s")

    ok = [r for r in sweep if passes[f"{r.gamma:g}"]]
    text = "; ".join(row(r) for r in sweep) + ". "
    if ok:
        fast = max(ok, key=lambda r: r.gamma)
        text += (f"The trade-off: the ungated law passes only at gamma <= {fast.gamma:g}, "
                 "where it learns slowly (time constant J^2 k1/(gamma phi_1)); the passes are "
                 "partly luck: the start-up wind-up had already pushed the estimate to "
                 f"{_num(fast.torque_hat_at_step_nm):.3g} N m before the step to "
                 f"{ClaimsStudy.LEARNT_TORQUE_NM:g} N m. "
                 "A larger gamma learns fast but winds up on the start-up error and "
                 "oscillates. The gate (the row above) gets both: gamma 0.3 without the "
                 "wind-up.")
    else:
        text += "No gamma of the sweep passes: the wind-up wins at every one."
    return text


def _tracking_claims(data: Mapping[str, Any]) -> list[Claim]:
    """Every controller tracks."""
    claims: list[Claim] = []
    paper = PAPER_CONTROLLERS
    # 1. Every controller tracks.
    finals = {f"{c}/{ctrl}": _num(_m(data, c, ctrl).final_error_pct)
              for c in CASES for ctrl in paper}
    worst = max(finals, key=finals.get)
    claims.append(Claim(
        claim=TRACKS,
        rule=f"final |error| < {TRACK_PCT} % of the reference in each of the {len(finals)} runs",
        verdict="holds" if all(v < TRACK_PCT for v in finals.values()) else "does not hold",
        numbers={"worst_run": worst, "worst_final_error_pct": finals[worst],
                 "final_error_pct": finals},
        note=_tracking_note(finals),
    ))
    return claims


def _speed_claims(data: Mapping[str, Any]) -> list[Claim]:
    """DSC is faster than PID: on settling and on rise, apart."""
    claims: list[Claim] = []
    # 2. DSC is faster than PID, by each measure apart: (claim, measure, its words, note).
    measures = (
        (SETTLES, "settling", "2 % settling time",
         "Outside its boundary layer DSC accelerates at k1 (rad/s^2) and lands inside "
         "its layer without overshoot, so it settles sooner. "
         + _integrated_error_note(data) + _pid_form_note(data, "settling")),
        (RISES, "rise", "10-90 % rise time",
         "The PI rises faster on a larger first voltage and pays for it in overshoot "
         "and settling; DSC's rise is set by k1 and by the pressure the supply can "
         "give. Which controller is 'faster' depends on the measure: DSC on settling, "
         "the PI on rise, in every pair."),
    )
    pairs = list(_step_pairs(data))
    for claim, measure, words, note in measures:
        field = f"{measure}_time_s"
        times = {key: [getattr(sd, field), getattr(sp, field)] for key, sd, sp in pairs}
        ratio = {k: _num(p) / _num(d) for k, (d, p) in times.items()}
        claims.append(Claim(
            claim=claim,
            rule=f"{words} of every reference step, DSC below PID (pairs are [DSC, PID]; "
                 "ratio PID/DSC)",
            verdict=_verdict(r > 1.0 for r in ratio.values()),
            numbers={f"{measure}_ratio_pid_to_dsc": ratio,
                     "steps": {k: {f"{measure}_s": v} for k, v in times.items()}},
            note=note,
        ))
    return claims


def _overshoot_claims(data: Mapping[str, Any]) -> list[Claim]:
    """DSC has markedly less overshoot."""
    claims: list[Claim] = []
    # 3. Markedly less overshoot.
    os_pairs = {key: [sd.overshoot_pct, sp.overshoot_pct] for key, sd, sp in _step_pairs(data)}
    ratio = ClaimsStudy.MARKED_RATIO
    marked = all(_num(d) <= _num(p) / ratio for d, p in os_pairs.values())
    tight = min(_num(p) / ratio - _num(d) for d, p in os_pairs.values())
    note = ("The PI is tuned for 60 deg phase margin (MATLAB pidtune's default) and gets the "
            "bare step; its start-up overshoot comes from the proportional kick and the "
            "integrator charging while the speed climbs from rest. DSC in effect ramps the "
            "reference at k1 outside its layer; a PI fed the same ramp, or with setpoint "
            "weighting, would overshoot less (not run here). The closest pair is "
            f"{tight:.2g} percentage points inside the one-third rule.")
    margins = _margins(data)
    small = {} if margins is None else margins.small_step
    if "dsc" in small and "pid" in small:
        d, p = small["dsc"], small["pid"]
        note += (f" The paper's steps are large: DSC leaves its boundary layer and ramps at k1. "
                 f"For a small step that stays inside the layer ({d.step_rad_s:g} rad/s) the "
                 f"order reverses: DSC overshoots {d.overshoot_pct.nonlinear:.3g} %, "
                 f"the PI {p.overshoot_pct.nonlinear:.3g} % for "
                 f"{p.step_rad_s:g} rad/s (section *Linear analysis*, small-signal check), "
                 "so the claim holds for the paper's cases, not for every step.")
    claims.append(Claim(
        note=note,
        claim=OVERSHOOT,
        rule="overshoot of every reference step: DSC at most a third of PID's "
             "(pairs are [DSC, PID], %)",
        verdict="holds" if marked else "depends on tuning",
        numbers={"overshoot_pct": os_pairs},
    ))
    return claims


def _torque_step_claims(data: Mapping[str, Any]) -> list[Claim]:
    """After the torque step: recovery and deviation."""
    claims: list[Claim] = []
    # 4./5. After the torque step.
    ts_pid = _torque_segment(_m(data, "torque-step", "pid"))
    ts_ad = _torque_segment(_m(data, "torque-step", "adaptive-dsc"))
    ts_dsc = _torque_segment(_m(data, "torque-step", "dsc"))
    rec = {"pid": ts_pid.recovery_10pct_s, "adaptive-dsc": ts_ad.recovery_10pct_s,
           "dsc": ts_dsc.recovery_10pct_s}
    limit = ClaimsStudy.RECOVERY_LIMIT_S
    quick = all(v is not None and v <= limit for k, v in rec.items() if k != "dsc")
    claims.append(Claim(
        claim=RECOVERS,
        rule="recovery time (|omega - ref| back within 10 % of its peak deviation for good, "
             f"a band tied to the disturbance) <= {limit:g} s; None: never (an offset remains)",
        verdict="holds" if quick else "does not hold",
        numbers={"recovery_time_s": rec},
        note="Non-adaptive DSC (shown for comparison; the claim is not about it) keeps the "
             "boundary layer's offset phi_1 dT/(J k1) and never recovers by this band.",
    ))
    peak = {"pid": ts_pid.peak_deviation_rad_s, "adaptive-dsc": ts_ad.peak_deviation_rad_s,
            "dsc": ts_dsc.peak_deviation_rad_s}
    claims.append(Claim(
        claim=DEVIATES,
        rule="peak |omega - ref| after the step, PID vs adaptive DSC",
        verdict="holds" if _num(peak["pid"]) > _num(peak["adaptive-dsc"]) else "does not hold",
        numbers={"peak_deviation_rad_s": peak,
                 "ratio_pid_to_adaptive": _num(peak["pid"]) / _num(peak["adaptive-dsc"])},
        note=_bandwidth_note(data) + _pid_form_note(data, "peak"),
    ))
    return claims


def _adaptive_claims(data: Mapping[str, Any]) -> list[Claim]:
    """The adaptive law, gated as run and ungated over gamma."""
    claims: list[Claim] = []
    ts_ad = _torque_segment(_m(data, "torque-step", "adaptive-dsc"))
    ts_dsc = _torque_segment(_m(data, "torque-step", "dsc"))
    # 6. The adaptive law takes the torque change in.
    learning: TorqueLearningStudy = data["torque_learning"]
    adaptive = learning.controllers["adaptive-dsc"]
    sse = {"dsc": ts_dsc.steady_state_error_rad_s,
           "adaptive-dsc": ts_ad.steady_state_error_rad_s}
    learned = adaptive.final_torque_hat_nm
    t5 = adaptive.time_to_5pct_s
    torque, within = ClaimsStudy.LEARNT_TORQUE_NM, ClaimsStudy.LEARNT_WITHIN_NM
    ok = (learned is not None and abs(learned - torque) <= within and t5 is not None
          and abs(_num(sse["adaptive-dsc"])) < 0.1 * abs(_num(sse["dsc"])))
    paper_law = next((r for r in data.get("adaptation", AdaptationStudy()).rows
                      if not r.noisy and r.variant.startswith("paper law")), None)
    claims.append(Claim(
        claim=LEARNS,
        note="This is the law as run here: eq (40) adapting only while |x1| < 1 rad/s "
             "(gated), gamma = 0.3. Inside the layer the estimate is an integrator on x1, so "
             "it also absorbs what is not torque (model error, the start-up transient): it "
             "removes the steady error whatever causes it. The paper's law as written is "
             "the next row.",
        rule=f"estimate within {100 * within / abs(torque):.2g} % of {torque:g} N m at the "
             f"end, within {100 * SETTLE_BAND:g} % for good after the "
             "step, and the steady speed error at most a tenth of non-adaptive DSC's",
        verdict="holds" if ok else "does not hold",
        numbers={"final_torque_hat_nm": learned, "time_to_5pct_s": t5,
                 "steady_state_error_rad_s": sse},
    ))

    gamma_sweep: GammaSweepStudy = data.get("gamma_sweep", GammaSweepStudy())
    sweep = gamma_sweep.rows
    if sweep:
        lim = gamma_sweep.overshoot_limit_pct
        passes = {f"{r.gamma:g}": (_num(r.final_error_pct) < TRACK_PCT
                                      and _num(r.startup_overshoot_pct) < lim) for r in sweep}
        verdict = _verdict(passes.values())
        claims.append(Claim(
            claim=PAPER_LAW,
            rule=f"the same case, {GammaSweepStudy.CASE.duration_s:g} s, over gamma: final error < {TRACK_PCT} % and start-up "
                 f"overshoot < {lim:g} %, at every gamma (holds), at some (depends on tuning) "
                 "or at none",
            verdict=verdict,
            numbers={"by_gamma": {f"{r.gamma:g}": {k: getattr(r, k) for k in (
                "startup_overshoot_pct", "final_error_pct", "torque_hat_min_nm",
                "torque_hat_at_step_nm", "time_to_5pct_s", "learning_time_constant_s")}
                for r in sweep}, "passes": passes},
            note=_gamma_note(sweep, passes, lim),
        ))
    elif paper_law is not None:
        lim = GammaSweepStudy.OVERSHOOT_LIMIT_PCT
        ok = (_num(paper_law.final_error_pct) < TRACK_PCT
              and _num(paper_law.startup_overshoot_pct) < lim)
        claims.append(Claim(
            claim=PAPER_LAW,
            rule=f"the same case, {GammaSweepStudy.CASE.duration_s:g} s: final error < {TRACK_PCT} % and start-up overshoot "
                 f"< {lim:g} %",
            verdict="holds" if ok else "does not hold",
            numbers={"paper_law": {k: getattr(paper_law, k) for k in (
                "startup_overshoot_pct", "torque_hat_min_nm", "final_error_pct",
                "peak_deviation_rad_s")}},
        ))
    return claims


def _sign_claims(data: Mapping[str, Any]) -> list[Claim]:
    """The paper's sign()-DSC."""
    claims: list[Claim] = []
    # The paper's own switching law, sign() (every other DSC row is about sat()).
    chattering: ChatteringStudy = data.get("chattering", ChatteringStudy())
    sign = next((r for r in chattering.rows
                 if r.switching == "sign" and r.scenario == "constant"), None)
    if sign is not None:
        reference = SCENARIOS["constant"].reference_steps[-1][1]
        rms_pct = 100.0 * _num(sign.omega_rms_error_steady_rad_s) / reference
        window = chattering.steady_window_s
        claims.append(Claim(
            claim=SIGN,
            rule=f"RMS speed error over the steady window {window[0]:g}-{window[1]:g} s "
                 f"< {TRACK_PCT} % of the reference (its last sample is a point on a "
                 "chattering trace)",
            verdict="holds" if rms_pct < TRACK_PCT else "does not hold",
            numbers={"rms_error_pct": rms_pct, **{k: getattr(sign, k) for k in (
                "omega_rms_error_steady_rad_s", "omega_ripple_pp_rad_s", "u_total_variation_v",
                "saturated_fraction", "final_error_pct")}},
            note=(f"It tracks on average only: u chatters between the limits (TV(u) "
                  f"{_num(sign.u_total_variation_v):.3g} V over the run against tens of "
                  f"volts with sat(), {100 * _num(sign.saturated_fraction):.3g} % of the "
                  f"samples saturated) and the speed ripples by "
                  f"{_num(sign.omega_ripple_pp_rad_s):.2g} rad/s peak to peak; its final "
                  f"error is {_num(sign.final_error_pct):.2g} %. A valve would not "
                  "survive it; every other DSC row is the boundary-layer version "
                  "(section *Chattering*)."),
        ))
    return claims


def _lyapunov_claims(data: Mapping[str, Any]) -> list[Claim]:
    """dV/dt <= 0, the adaptive function and stability, apart."""
    claims: list[Claim] = []
    # Lyapunov: dV/dt <= 0 everywhere (eq 36), the adaptive function, and stability: apart.
    lyapunov: LyapunovStudy = data["lyapunov"]
    rows = [r for r in lyapunov.rows if r.controller in PAPER_DSC]
    fr = {f"{r.scenario}/{r.controller}": r.dv_dt_positive_fraction for r in rows}
    scaled = [100 * _num(r.dv_dt_positive_fraction_scaled) for r in rows]
    claims.append(Claim(
        claim=V_DECREASES,
        rule="fraction of samples where the sampled V = (x1^2 + x2^2 + x3^2)/2 grows; "
             "the claim needs 0",
        verdict="holds" if all(_num(v) == 0.0 for v in fr.values()) else "does not hold",
        numbers={"dv_dt_positive_fraction": fr},
        note="The filter errors alpha_i - alpha_id and the cross terms the derivation drops "
             "make V grow right after each change. In SI units x2 (Pa) carries all of V; "
             f"with each error in units of its boundary layer V still grows in "
             f"{min(scaled):.2g} to {max(scaled):.2g} % of the samples, so the verdict "
             "does not rest on the units.",
    ))
    ad_rows = [r for r in lyapunov.rows if r.dva_dt_positive_fraction is not None]
    if ad_rows:
        fa = {f"{r.scenario}/{r.controller}": r.dva_dt_positive_fraction for r in ad_rows}
        f1 = {f"{r.scenario}/{r.controller}": r.dv1a_dt_positive_fraction for r in ad_rows}
        claims.append(Claim(
            claim=VA_DECREASES,
            rule="fraction of samples where it grows along the adaptive-DSC runs; the "
                 "claim needs 0",
            verdict="holds" if all(_num(v) == 0.0 for v in fa.values()) else "does not hold",
            numbers={"dva_dt_positive_fraction": fa, "dv1a_dt_positive_fraction": f1},
            note=("In SI units x2 (Pa) dominates V and the torque term is small beside it, so "
                  "the whole function grows where V does. "
                  "Its speed part x1^2/2 + (That_L - T_L)^2/(2 gamma), where the law's cross "
                  f"term is meant to cancel, grows in {100 * min(f1.values()):.2g} to "
                  f"{100 * max(f1.values()):.2g} % of the samples: the gate (no adaptation "
                  "while |x1| >= 1 rad/s) and the torque steps themselves break the "
                  "cancellation, and the rest of V grows as in the row above."),
        ))
    conv = {f"{c}/{ctrl}": _num(_m(data, c, ctrl).final_error_pct)
            for c in CASES for ctrl in DSC_FAMILY if f"{c}/{ctrl}.mcap" in data["metrics"].runs}
    status = {k: _m(data, *k.split("/")).status for k in conv}
    claims.append(Claim(
        claim=STABLE,
        rule=f"every DSC-family paper run stays finite and ends within {TRACK_PCT} % of "
             "the reference (the claim needs all)",
        verdict="holds" if all(status[k] == "ok" and v < TRACK_PCT for k, v in conv.items())
        else "does not hold",
        numbers={"final_error_pct": conv, "worst_run": max(conv, key=conv.get)},
        note="Not refuted by the row above: the runs converge although V grows at times. "
             "The proper result is uniform ultimate boundedness for small filter constants "
             "(Swaroop et al. 2000), not V decreasing everywhere; the linearized loops' "
             "closed-loop poles (section *Linear analysis*) agree.",
    ))
    return claims


def compute(runs: object, done: Mapping[str, Any]) -> ClaimsStudy:
    """Verdicts on the paper's claims from the other studies' products (``done``)."""
    claims: list[Claim] = []
    for part in (_tracking_claims, _speed_claims, _overshoot_claims, _torque_step_claims,
                 _adaptive_claims, _sign_claims, _lyapunov_claims):
        claims += part(done)
    return ClaimsStudy(claims=tuple(claims))


def section(product: ClaimsStudy, page: Page) -> str:
    """The claims table and its notes."""
    rows = [[c.claim, f"**{c.verdict}**", c.rule, NUMBERS[c.claim](c.numbers)]
            for c in product.claims]
    return "\n".join([
        f"## {STUDY.title}",
        "",
        "One row per claim; the verdict follows from the rule and the numbers shown "
        "(all from `reports/data/`). The DSC judged here is the paper's design as this "
        "project runs it: sat() boundary layers instead of sign() (section *Chattering* has "
        "sign()), a floored radicand in eq (29), the valve area reconstructed from the "
        "applied voltage, and the adaptive law gated (the paper's ungated law has its own "
        "row). \"PID\" in the claims is the tuned PI (kd = 0) of section *Linear analysis*; "
        "the notes below the table compare against the tuner's PID form too. The paper "
        "cases are noise-free: the controllers' measurements equal the truth there.",
        "",
        markdown_table(["claim", "verdict", "rule", "numbers"], rows),
        "",
        *[f"- *{c.claim}* {c.note}" for c in product.claims if c.note],
        "",
    ])


STUDY = Study(name="claims", title="The paper's claims", product=ClaimsStudy,
              compute=compute, section=section,
              after=("metrics", "margins", "torque_learning", "adaptation", "gamma_sweep",
                     "chattering", "lyapunov"))
