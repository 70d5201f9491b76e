"""The margins product's numbers: the plant at the nominal point, every loop's margins at
every break point, the margins over the operating points, the PID tuning, the small-signal
check and the frequency responses (`margins.compute` puts them together)."""

from __future__ import annotations

import math
from collections.abc import Mapping

import control as ct
import numpy as np

from ...analysis.break_points import (
    break_point_loop,
    break_point_margins,
)
from ...analysis.linearization import (
    closed_loop_reference,
    linearize,
    linearize_controller,
    loop_transfer,
)
from ...analysis.margins import FrequencyGrid, loop_response, stability_margins
from ...analysis.pidtune import (
    pid_loop,
)
from ...controllers import ALL_CONTROLLERS, PidGains, resolve_controller
from ...model.params import PlantParams
from ...model.plant import equilibrium
from ...model.scenarios import SCENARIOS
from ...run import Run
from ...segments import settle_time
from .margins_product import (
    BODE_MIN_RAD_S,
    BODE_POINTS,
    NOMINAL_SPEED_RAD_S,
    NOMINAL_TORQUE_NM,
    PID_PHASE_MARGIN_DEG,
    PID_RULE,
    SAMPLE_TIME_S,
    SETTLING_BAND,
    SMALL_STEP_AT_S,
    SMALL_STEP_RAD_S,
    SPEEDS_RAD_S,
    TORQUES_NM,
    BreakPointMargin,
    Equilibrium,
    FrequencyResponse,
    LinearAndNonlinear,
    LoopResponse,
    MarginRow,
    MarginTable,
    NominalLoop,
    PidCase,
    PidDefaultGains,
    PidDesign,
    PidDesignGains,
    PidTuning,
    PlantSummary,
    SmallStep,
    pid_designs,
    pid_run_path,
    small_step_paths,
)

__all__ = ["frequency_response_data", "margin_table", "nominal_loops", "pid_tuning_study",
           "plant_summary", "small_step_check"]


def plant_summary(params: PlantParams | None = None) -> PlantSummary:
    """Equilibrium, poles, DC gain and hydraulic natural frequency at the nominal point."""
    params = params if params is not None else PlantParams()
    eq = equilibrium(NOMINAL_SPEED_RAD_S, NOMINAL_TORQUE_NM, params)
    g = linearize(NOMINAL_SPEED_RAD_S, NOMINAL_TORQUE_NM, params)
    a = params.a
    return PlantSummary(
        equilibrium=Equilibrium(p_load_mpa=eq.p_load_pa / 1e6,
                                valve_area_mm2=eq.valve_area_m2 / 1e-6, u_v=eq.u_v),
        poles_rad_s=tuple(sorted((float(p.real) for p in g.poles()), reverse=True)),
        dc_gain_rad_s_per_v=float(np.real(g.dcgain())),
        hydraulic_natural_frequency_rad_s=math.sqrt(a["a2"] * a["a4"]),
    )


def nominal_loops(params: PlantParams | None = None) -> dict[str, NominalLoop]:
    """Margins and closed-loop poles of every controller's loop at the nominal point.

    Per loop: ``margins`` at its worst break point (smallest disk margin alpha, named
    in ``break_point``), ``break_points`` (the margins at each: plant input and every
    sensor the controller reads, one loop cut at a time), ``multiloop_disk_margin``
    (both sensors perturbed at once; None with one sensor), the delay margin in samples,
    the closed-loop poles.
    """
    params = params if params is not None else PlantParams()
    out = {}
    for name in ALL_CONTROLLERS:
        bp = break_point_margins(name, NOMINAL_SPEED_RAD_S, NOMINAL_TORQUE_NM, params,
                                 SAMPLE_TIME_S)
        m = bp.margins[bp.worst]
        loop = loop_transfer(name, NOMINAL_SPEED_RAD_S, NOMINAL_TORQUE_NM, params, SAMPLE_TIME_S)
        cl = closed_loop_reference(name, NOMINAL_SPEED_RAD_S, NOMINAL_TORQUE_NM, params,
                                   SAMPLE_TIME_S)
        s = np.log(cl.poles().astype(complex)) / SAMPLE_TIME_S
        s = s[np.lexsort((s.imag, np.abs(s)))]
        out[name] = NominalLoop(
            margins=m,
            break_point=bp.worst,
            break_points={k: BreakPointMargin.of(mk, bp.open_loop_unstable_poles[k])
                          for k, mk in bp.margins.items()},
            multiloop_disk_margin=bp.multiloop,
            delay_margin_samples=m.delay_margin_s / SAMPLE_TIME_S,
            closed_loop_poles_rad_s=tuple((float(p.real), float(p.imag)) for p in s),
            states=tuple(loop.state_labels),
        )
    return out


def margin_table(params: PlantParams | None = None) -> MarginTable:
    """Margins of every loop over speeds x torques, each controller's gains fixed.

    Returns
    -------
    MarginTable
        ``speeds_rad_s``, ``torques_nm`` and ``rows``: one row per (controller, speed,
        torque) with the margins at the loop's worst break point there (named in
        ``break_point``), the plant-input phase margin beside them, the multi-loop disk
        margin at both sensors (None for the PID), the reference that holds the point
        (the non-adaptive DSC keeps a boundary-layer error where the torque is not its
        nominal one) and whether the closed loop is stable.
    """
    params = params if params is not None else PlantParams()
    rows = []
    for name in ALL_CONTROLLERS:
        for w in SPEEDS_RAD_S:
            for tq in TORQUES_NM:
                lin = linearize_controller(name, w, tq, params, SAMPLE_TIME_S)
                bp = break_point_margins(name, w, tq, params, SAMPLE_TIME_S)
                m = bp.margins[bp.worst]
                rows.append(MarginRow(
                    controller=name, omega_rad_s=w, torque_nm=tq,
                    reference_rad_s=lin.reference_rad_s,
                    break_point=bp.worst,
                    gain_margin_db=m.gain_margin_db,
                    phase_crossover_rad_s=m.phase_crossover_rad_s,
                    phase_margin_deg=m.phase_margin_deg,
                    crossover_rad_s=m.crossover_rad_s,
                    delay_margin_s=m.delay_margin_s,
                    disk_margin_alpha=m.disk_margin.alpha,
                    plant_input_phase_margin_deg=bp.margins["plant-input"].phase_margin_deg,
                    multiloop_disk_margin_alpha=(None if bp.multiloop is None
                                                 else bp.multiloop.alpha),
                    closed_loop_stable=m.closed_loop_stable,
                ))
    return MarginTable(speeds_rad_s=SPEEDS_RAD_S, torques_nm=TORQUES_NM, rows=tuple(rows))


def pid_tuning_study(runs: Mapping[str, Run], params: PlantParams | None = None) -> PidTuning:
    """The PID tuning at the nominal point: PI and PID designs, margins, paper cases.

    The PI design is the ``pid`` controller's default (`PidGains`); the PID design is
    shown beside it. Each design is rerun on the nonlinear plant in the three paper
    cases (`compute_metrics`): per case the final error (% of the reference), the
    largest overshoot (%) and settling time (s) over its reference segments, and the
    peak deviation after the torque step (rad/s).
    """
    from ...analysis.metrics import compute_metrics

    params = params if params is not None else PlantParams()
    plant = linearize(NOMINAL_SPEED_RAD_S, NOMINAL_TORQUE_NM, params, sample_time_s=SAMPLE_TIME_S)
    designs = {}
    for form, gains in pid_designs(params).items():
        m = stability_margins(pid_loop(plant, gains))
        cases = {}
        for case in SCENARIOS:
            run = runs[pid_run_path(form, case)]
            mt = compute_metrics(run)
            refs = [s for s in mt.segments if s.kind == "reference"]
            cases[case] = PidCase(
                status=run.status,
                final_error_pct=mt.final_error_pct,
                overshoot_pct=max(s.overshoot_pct for s in refs),
                settling_time_s=max(s.settling_time_s for s in refs),
                peak_deviation_rad_s=max((s.peak_deviation_rad_s for s in mt.segments
                                          if s.kind == "torque"), default=math.nan),
                saturated_fraction=mt.saturated_fraction,
            )
        designs[form] = PidDesign(
            gains=PidDesignGains(kp=gains.kp, ki=gains.ki, kd=gains.kd,
                                 tf_s=gains.tf_s if gains.kd > 0 else None),
            integral_time_s=gains.kp / gains.ki,
            margins=m,
            noise_gain_v_per_rad_s=gains.kp + (gains.kd / gains.tf_s if gains.kd else 0.0),
            paper_cases=cases,
        )
    d = PidGains()
    return PidTuning(
        rule=PID_RULE,
        phase_margin_target_deg=PID_PHASE_MARGIN_DEG,
        designs=designs,
        default_form="PI",
        default_gains=PidDefaultGains(kp=d.kp, ki=d.ki, kd=d.kd),
    )


def small_step_check(runs: Mapping[str, Run], params: PlantParams | None = None,
                     ) -> dict[str, SmallStep]:
    """Nonlinear loop against its linear prediction for a small reference step at 40 rad/s.

    Each controller runs ``constant`` (from rest) with the reference raised by a small
    step at 1.0 s, and once without the step; their difference (which removes what is
    left of the start-up) is compared with the step response of
    `linearization.closed_loop_reference` over the 0.5 s after the step.

    Returns
    -------
    dict of str to SmallStep
        Per controller: the step (rad/s), the largest difference between the two
        responses in % of the step, overshoot (%) and 2 % settling time (s) of each,
        and the peak |x2|/phi_2 of the DSC family (< 1: inside the boundary layer).
    """
    params = params if params is not None else PlantParams()
    k0 = round(SMALL_STEP_AT_S / SAMPLE_TIME_S)
    out = {}
    for name in ALL_CONTROLLERS:
        step = SMALL_STEP_RAD_S[name]
        ctrl = resolve_controller(name)
        base, run = (runs[rel] for rel in small_step_paths(name))
        nl = (run["omega_rad_s"] - base["omega_rad_s"])[k0:] / step
        cl = closed_loop_reference(ctrl, NOMINAL_SPEED_RAD_S, NOMINAL_TORQUE_NM, params,
                                   SAMPLE_TIME_S)
        lin = _discrete_step(cl, nl.size)
        t = np.arange(nl.size) * SAMPLE_TIME_S
        dsc = getattr(ctrl, "dsc", None)
        out[name] = SmallStep(
            step_rad_s=step,
            max_difference_pct_of_step=float(np.max(np.abs(nl - lin)) * 100.0),
            overshoot_pct=LinearAndNonlinear(nonlinear=_overshoot(nl), linear=_overshoot(lin)),
            settling_time_s=LinearAndNonlinear(nonlinear=_settling(t, nl),
                                               linear=_settling(t, lin)),
            peak_x2_over_phi2=(None if dsc is None
                               else float(np.max(np.abs(run["x2"][k0:])) / dsc.phi_2_pa)),
        )
    return out


def frequency_response_data(params: PlantParams | None = None) -> FrequencyResponse:
    """Bode and Nyquist data of every nominal loop, at its worst break point, on a common grid.

    Returns
    -------
    FrequencyResponse
        ``grid`` (min, max, points: logarithmic from 0.1 rad/s to the Nyquist frequency
        pi/Ts), ``omega_rad_s`` and, per loop, ``break_point`` (the worst one, where the
        loop is cut), ``magnitude_db``, ``phase_deg`` (unwrapped,
        starting in (-360, 0]), ``real``, ``imag``, and the crossings to mark.
    """
    params = params if params is not None else PlantParams()
    w_max = math.pi / SAMPLE_TIME_S
    grid = FrequencyGrid(BODE_MIN_RAD_S, w_max, BODE_POINTS)
    w = np.minimum(grid.values(), np.nextafter(w_max, 0.0))
    loops = {}
    for name in ALL_CONTROLLERS:
        worst = break_point_margins(name, NOMINAL_SPEED_RAD_S, NOMINAL_TORQUE_NM, params,
                                    SAMPLE_TIME_S).worst
        loop = break_point_loop(name, worst, NOMINAL_SPEED_RAD_S, NOMINAL_TORQUE_NM, params,
                                SAMPLE_TIME_S)
        resp = loop_response(loop, w)
        phase = np.unwrap(np.angle(resp))
        phase -= 2 * math.pi * math.ceil(phase[0] / (2 * math.pi))
        m = stability_margins(loop)
        loops[name] = LoopResponse(
            break_point=worst,
            magnitude_db=_floats(20 * np.log10(np.abs(resp))),
            phase_deg=_floats(np.degrees(phase)),
            real=_floats(resp.real),
            imag=_floats(resp.imag),
            crossover_rad_s=m.crossover_rad_s,
            phase_margin_deg=m.phase_margin_deg,
            phase_crossover_rad_s=m.phase_crossover_rad_s,
            gain_margin_db=m.gain_margin_db,
        )
    return FrequencyResponse(grid=grid, omega_rad_s=_floats(w), loops=loops)


def _discrete_step(sys, n: int) -> np.ndarray:
    """Unit-step response of a discrete SISO state space, n samples, y[0] at the step
    (python-control's `step_response` from rest)."""
    return np.asarray(ct.step_response(sys, T=np.arange(n) * sys.dt).outputs, dtype=float).reshape(n)


def _overshoot(y: np.ndarray) -> float:
    return float(max(0.0, np.max(y) - 1.0) * 100.0)


def _settling(t: np.ndarray, y: np.ndarray) -> float:
    return settle_time(t, ~(np.abs(y - 1.0) > SETTLING_BAND), 0.0)


def _floats(a: np.ndarray) -> tuple[float, ...]:
    return tuple(float(v) for v in np.asarray(a, dtype=float))
