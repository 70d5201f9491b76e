"""The paper's claims in words, and how each claim's numbers read in the claims table.

Each claim's words are the key of its row; `NUMBERS` holds, by those words, how the figures
its rule read (``Claim.numbers``, as ``claims.json`` holds them) are written in the table's
numbers column: each claim formats its own numbers.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from ...estimation.noise import SETTLE_BAND
from ...tables import format_number

__all__ = ["DEVIATES", "LEARNS", "NUMBERS", "OVERSHOOT", "PAPER_LAW", "RECOVERS", "RISES", "SETTLES",
           "SIGN", "STABLE", "TRACKS", "VA_DECREASES", "V_DECREASES"]


TRACKS = "Every controller tracks the reference in all three cases."
SETTLES = "DSC settles faster than PID (the paper's wording: a shorter settling time)."
RISES = ("DSC rises faster than PID (10-90 % rise time; not the paper's measure, checked "
         "because \"faster\" could mean it).")
OVERSHOOT = "DSC has markedly less overshoot than PID."
RECOVERS = "After the unknown torque step, both adaptive DSC and PID recover quickly."
DEVIATES = "After the torque step PID deviates more than (adaptive) DSC."
LEARNS = "The adaptive law takes the torque change in."
PAPER_LAW = ("The adaptive law (40) as the paper writes it (adapting on every error) takes the "
             "torque change in.")
SIGN = ("The paper's DSC as written, with sign() switching, tracks the reference "
        "(case constant).")
V_DECREASES = ("dV/dt = -k1 x1 s(x1) - k2 x2 s(x2) - k3 x3 s(x3) <= 0 along the closed loop "
               "(eqs 35-36).")
VA_DECREASES = ("With the adaptive law, V + (That_L - T_L)^2/(2 gamma) does not grow (the adaptive "
                "case's Lyapunov function, eq 38 with the square docs/model.md restores).")
STABLE = "... so the closed loop is stable (the conclusion the paper draws from eq 36)."
"""The claims' words, each the key of its row (`NUMBERS`)."""


def _worst(n: dict[str, Any]) -> str:
    return f"worst: {n['worst_run']} at {format_number(n['worst_final_error_pct'], '.3g')} %"


def _ratios(key: str, what: str) -> Callable[[dict[str, Any]], str]:
    def shown(n: dict[str, Any]) -> str:
        ratios = n[key].values()
        pairs = "; ".join(f"{k}: {format_number(v[what][0], '.3g')} vs {format_number(v[what][1], '.3g')} s"
                          for k, v in n["steps"].items() if k.endswith("/dsc"))
        return (f"PID/DSC {format_number(min(ratios), '.3g')} to {format_number(max(ratios), '.3g')} over "
                f"{len(n[key])} pairs; " + pairs)
    return shown


def _overshoots(n: dict[str, Any]) -> str:
    return "; ".join(f"{k}: {format_number(v[0], '.3g')} vs {format_number(v[1], '.3g')} %"
                     for k, v in n["overshoot_pct"].items() if k.endswith("/dsc"))


def _recoveries(n: dict[str, Any]) -> str:
    return ", ".join(f"{k} {'never' if v is None else format_number(v, '.3g') + ' s'}"
                     for k, v in n["recovery_time_s"].items())


def _peaks(n: dict[str, Any]) -> str:
    return (", ".join(f"{k} {format_number(v, '.3g')} rad/s" for k, v in n["peak_deviation_rad_s"].items())
            + f" (PID/adaptive = {format_number(n['ratio_pid_to_adaptive'], '.3g')})")


def _learned(n: dict[str, Any]) -> str:
    s = n["steady_state_error_rad_s"]
    return (f"That_L = {format_number(n['final_torque_hat_nm'], '.4g')} N m, within "
            f"{100 * SETTLE_BAND:g} % after "
            f"{format_number(n['time_to_5pct_s'], '.3g')} s; steady error {format_number(s['adaptive-dsc'], '.3g')} rad/s "
            f"vs DSC {format_number(s['dsc'], '.3g')} rad/s")


def _paper_law(n: dict[str, Any]) -> str:
    if "by_gamma" in n:
        return "; ".join(f"gamma {g}: overshoot {format_number(r['startup_overshoot_pct'], '.3g')} %, final "
                         f"{format_number(r['final_error_pct'], '.3g')} %, tau {format_number(r['learning_time_constant_s'], '.3g')} s"
                         f" ({'passes' if n['passes'][g] else 'fails'})"
                         for g, r in n["by_gamma"].items())
    p = n["paper_law"]
    return (f"start-up overshoot {format_number(p['startup_overshoot_pct'], '.3g')} %, estimate down to "
            f"{format_number(p['torque_hat_min_nm'], '.3g')} N m, final error {format_number(p['final_error_pct'], '.3g')} %, "
            f"peak deviation {format_number(p['peak_deviation_rad_s'], '.3g')} rad/s")


def _sign(n: dict[str, Any]) -> str:
    return (f"RMS error {format_number(n['rms_error_pct'], '.3g')} % ({format_number(n['omega_rms_error_steady_rad_s'], '.3g')} "
            f"rad/s), ripple {format_number(n['omega_ripple_pp_rad_s'], '.3g')} rad/s p-p, TV(u) "
            f"{format_number(n['u_total_variation_v'], '.3g')} V, {format_number(100 * n['saturated_fraction'], '.3g')} % "
            f"saturated, final error {format_number(n['final_error_pct'], '.3g')} %")


def _fractions(key: str) -> Callable[[dict[str, Any]], str]:
    def shown(n: dict[str, Any]) -> str:
        return ", ".join(f"{k}: {format_number(100 * v, '.3g')} %" for k, v in n[key].items())
    return shown


def _stable(n: dict[str, Any]) -> str:
    return (f"worst: {n['worst_run']} at {format_number(n['final_error_pct'][n['worst_run']], '.3g')} %, "
            f"all {len(n['final_error_pct'])} runs finite")


NUMBERS: dict[str, Callable[[dict[str, Any]], str]] = {
    TRACKS: _worst,
    SETTLES: _ratios("settling_ratio_pid_to_dsc", "settling_s"),
    RISES: _ratios("rise_ratio_pid_to_dsc", "rise_s"),
    OVERSHOOT: _overshoots,
    RECOVERS: _recoveries,
    DEVIATES: _peaks,
    LEARNS: _learned,
    PAPER_LAW: _paper_law,
    SIGN: _sign,
    V_DECREASES: _fractions("dv_dt_positive_fraction"),
    VA_DECREASES: _fractions("dva_dt_positive_fraction"),
    STABLE: _stable,
}
"""Each claim's numbers column, by the claim's words: the figures its rule read."""
