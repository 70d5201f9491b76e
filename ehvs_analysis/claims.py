"""The paper's claims, checked case by case with numbers from ``reports/data``.

Each claim gets a verdict, ``holds``, ``does not hold`` or ``depends on tuning``,
and the numbers that decide it. The rules are stated next to each claim so the
verdict can be recomputed by hand from the tables of the report.
"""

from __future__ import annotations

from typing import Any

__all__ = ["CASES", "claims_study"]

CASES = ("constant", "reference-change", "torque-step")
TRACK_PCT = 0.5


def _m(data: dict[str, Any], case: str, ctrl: str) -> dict[str, Any]:
    return data["metrics"][f"{case}/{ctrl}.mcap"]


def _ref_segments(m: dict[str, Any]) -> list[dict[str, Any]]:
    return [s for s in m["segments"] if s["kind"] == "reference"]


def _torque_segment(m: dict[str, Any]) -> dict[str, Any]:
    return next(s for s in m["segments"] if s["kind"] == "torque")


def _num(x: float | None) -> float:
    return float("nan") if x is None else float(x)


def claims_study(data: dict[str, Any]) -> dict[str, Any]:
    """Verdicts on the paper's claims from the analyze stage's data files."""
    claims = []
    paper = ("pid", "dsc", "adaptive-dsc")

    # 1. Every controller tracks.
    finals = {f"{c}/{ctrl}": _num(_m(data, c, ctrl)["final_error_pct"])
              for c in CASES for ctrl in paper}
    worst = max(finals, key=finals.get)
    claims.append({
        "claim": "Every controller tracks the reference in all three cases.",
        "rule": f"final |error| < {TRACK_PCT} % of the reference in each of the 9 runs",
        "verdict": "holds" if all(v < TRACK_PCT for v in finals.values()) else "does not hold",
        "numbers": {"worst_run": worst, "worst_final_error_pct": finals[worst],
                    "final_error_pct": finals},
    })

    # 2. DSC is faster than PID.
    faster = {}
    for ctrl in ("dsc", "adaptive-dsc"):
        for case in ("constant", "reference-change"):
            for sd, sp in zip(_ref_segments(_m(data, case, ctrl)),
                              _ref_segments(_m(data, case, "pid")), strict=True):
                key = f"{case}@{sd['start_s']:g}s/{ctrl}"
                faster[key] = {
                    "settling_s": [sd["settling_time_s"], sp["settling_time_s"]],
                    "rise_s": [sd["rise_time_s"], sp["rise_time_s"]],
                }
    settle_ok = all(_num(v["settling_s"][0]) < _num(v["settling_s"][1]) for v in faster.values())
    rise_ok = all(_num(v["rise_s"][0]) < _num(v["rise_s"][1]) for v in faster.values())
    claims.append({
        "claim": "DSC responds faster than PID.",
        "rule": "2 % settling time and 10-90 % rise time of every reference step, DSC vs PID "
                "(pairs are [DSC, PID])",
        "verdict": "holds" if settle_ok and rise_ok else (
            "depends on tuning" if settle_ok or rise_ok else "does not hold"),
        "numbers": {"settling_faster_everywhere": settle_ok, "rise_faster_everywhere": rise_ok,
                    "steps": faster},
        "note": "Outside its boundary layer DSC accelerates at k1 (rad/s^2), so its rise time "
                "is set by k1 and by the pressure the supply can give; the PI rises faster "
                "on a larger first voltage and pays for it in overshoot and settling. Which "
                "one is 'faster' depends on the measure and on both tunings.",
    })

    # 3. Markedly less overshoot.
    os_pairs = {}
    for case in ("constant", "reference-change"):
        for ctrl in ("dsc", "adaptive-dsc"):
            for sd, sp in zip(_ref_segments(_m(data, case, ctrl)),
                              _ref_segments(_m(data, case, "pid")), strict=True):
                os_pairs[f"{case}@{sd['start_s']:g}s/{ctrl}"] = [sd["overshoot_pct"],
                                                                 sp["overshoot_pct"]]
    marked = all(_num(d) <= _num(p) / 3.0 for d, p in os_pairs.values())
    note = ("The PI is tuned for 60 deg phase margin (MATLAB pidtune's default); its "
            "start-up overshoot comes from the integrator charging while the speed "
            "climbs from rest. A PI tuned for less overshoot would be slower.")
    small = data.get("margins", {}).get("small_step", {})
    if "dsc" in small and "pid" in small:
        d, p = small["dsc"], small["pid"]
        note += (f" The paper's steps are large: DSC leaves its boundary layer and ramps at k1. "
                 f"For a small step that stays inside the layer ({d['step_rad_s']:g} rad/s) the "
                 f"order reverses: DSC overshoots {_num(d['overshoot_pct']['nonlinear']):.3g} %, "
                 f"the PI {_num(p['overshoot_pct']['nonlinear']):.3g} % for "
                 f"{p['step_rad_s']:g} rad/s (section *Linear analysis*, small-signal check), "
                 "so the claim holds for the paper's cases, not for every step.")
    claims.append({
        "note": note,
        "claim": "DSC has markedly less overshoot than PID.",
        "rule": "overshoot of every reference step: DSC at most a third of PID's "
                "(pairs are [DSC, PID], %)",
        "verdict": "holds" if marked else "depends on tuning",
        "numbers": {"overshoot_pct": os_pairs},
    })

    # 4./5. After the torque step.
    ts_pid = _torque_segment(_m(data, "torque-step", "pid"))
    ts_ad = _torque_segment(_m(data, "torque-step", "adaptive-dsc"))
    ts_dsc = _torque_segment(_m(data, "torque-step", "dsc"))
    rec = {"pid": ts_pid["recovery_time_s"], "adaptive-dsc": ts_ad["recovery_time_s"],
           "dsc": ts_dsc["recovery_time_s"]}
    quick = all(v is not None and v <= 0.5 for k, v in rec.items() if k != "dsc")
    claims.append({
        "claim": "After the unknown torque step, both adaptive DSC and PID recover quickly.",
        "rule": "recovery time (|omega - ref| back within 2 % of the reference for good) "
                "<= 0.5 s; 0 means the error never left the band",
        "verdict": "holds" if quick else "does not hold",
        "numbers": {"recovery_time_s": rec},
    })
    peak = {"pid": ts_pid["peak_deviation_rad_s"], "adaptive-dsc": ts_ad["peak_deviation_rad_s"],
            "dsc": ts_dsc["peak_deviation_rad_s"]}
    claims.append({
        "claim": "After the torque step PID deviates more than (adaptive) DSC.",
        "rule": "peak |omega - ref| after the step, PID vs adaptive DSC",
        "verdict": "holds" if _num(peak["pid"]) > _num(peak["adaptive-dsc"]) else "does not hold",
        "numbers": {"peak_deviation_rad_s": peak,
                    "ratio_pid_to_adaptive": _num(peak["pid"]) / _num(peak["adaptive-dsc"])},
    })

    # 6. The adaptive law takes the torque change in.
    adaptive = data["torque_learning"]["adaptive-dsc"]
    sse = {"dsc": ts_dsc["steady_state_error_rad_s"],
           "adaptive-dsc": ts_ad["steady_state_error_rad_s"]}
    learned = adaptive.get("final_torque_hat_nm")
    t5 = adaptive.get("time_to_5pct_s")
    ok = (learned is not None and abs(learned - (-1.4)) <= 0.014 and t5 is not None
          and abs(_num(sse["adaptive-dsc"])) < 0.1 * abs(_num(sse["dsc"])))
    claims.append({
        "claim": "The adaptive law takes the torque change in.",
        "rule": "estimate within 1 % of -1.4 N m at the end, within 5 % for good after the "
                "step, and the steady speed error at most a tenth of non-adaptive DSC's",
        "verdict": "holds" if ok else "does not hold",
        "numbers": {"final_torque_hat_nm": learned, "time_to_5pct_s": t5,
                    "steady_state_error_rad_s": sse},
    })

    # 7. Lyapunov: dV/dt <= 0 everywhere (eq 36).
    rows = [r for r in data["lyapunov"]["rows"] if r["controller"] in ("dsc", "adaptive-dsc")]
    fr = {f"{r['scenario']}/{r['controller']}": r["dv_dt_positive_fraction"] for r in rows}
    scaled = [100 * _num(r.get("dv_dt_positive_fraction_scaled")) for r in rows]
    claims.append({
        "claim": "dV/dt = -k1 x1 s(x1) - k2 x2 s(x2) - k3 x3 s(x3) <= 0 along the closed loop "
                 "(eqs 35-36), so the system is stable.",
        "rule": "fraction of samples where the sampled V = (x1^2 + x2^2 + x3^2)/2 grows; "
                "the claim needs 0",
        "verdict": "holds" if all(_num(v) == 0.0 for v in fr.values()) else "does not hold",
        "numbers": {"dv_dt_positive_fraction": fr},
        "note": "The runs still converge: the proper result is uniform ultimate boundedness "
                "for small filter constants (Swaroop et al. 2000), not V decreasing everywhere. "
                "In SI units x2 (Pa) carries all of V; with each error in units of its "
                f"boundary layer V still grows in {min(scaled):.2g} to {max(scaled):.2g} % of "
                "the samples, so the verdict does not rest on the units.",
    })
    return {"claims": claims}
