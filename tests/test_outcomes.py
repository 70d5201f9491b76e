"""The outcome classifier, the tail-window statistics from a trace, and the stall test."""

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from ehvs_analysis.analysis.authority import plant_arrays, stall_test
from ehvs_analysis.analysis.outcomes import (
    OUTCOMES,
    _clipped_samples,
    amplitude,
    classify,
    classify_columns,
    count_reversals,
    outcome_cause,
    period_s,
    run_outcome,
    tail_samples,
    tail_stats,
    tail_stats_many,
)
from ehvs_analysis.controllers import Dsc, DscGains, Pid, PidGains
from ehvs_analysis.errors import ParameterError
from ehvs_analysis.model.params import PlantParams
from ehvs_analysis.model.scenarios import SCENARIOS
from ehvs_analysis.run import RunConfig
from ehvs_analysis.simulation import simulate

REF = 40.0


def _cls(status="ok", mean=0.0, lo=None, hi=None, ref=REF, rev=0):
    lo = mean if lo is None else lo
    hi = mean if hi is None else hi
    return classify(status, mean, lo, hi, ref, rev)


@pytest.mark.parametrize(("kw", "expected"), [
    ({"mean": 0.0}, "tracks"),
    ({"mean": -0.199}, "tracks"),            # 0.4975 % of 40 rad/s
    ({"mean": -0.201}, "offset"),            # 0.5025 %
    ({"mean": 0.79}, "offset"),              # 1.975 %
    ({"mean": -0.81}, "stall"),              # 2.025 %: outside the settling band
    ({"mean": -41.4}, "stall"),              # reversed (-1.4 rad/s)
    ({"mean": 0.0, "lo": -0.5, "hi": 0.5, "rev": 4}, "limit-cycle"),
    ({"mean": 0.0, "lo": -0.5, "hi": 0.5, "rev": 3}, "tracks"),   # not two full periods
    ({"mean": 0.0, "lo": -0.19, "hi": 0.19, "rev": 40}, "tracks"),  # ripple inside the band
    ({"mean": -5.0, "lo": -6.0, "hi": -4.0, "rev": 8}, "limit-cycle"),
    ({"status": "failed", "mean": 0.0}, "diverged"),
    ({"status": "ok", "mean": math.nan}, "diverged"),
    ({"status": "invalid", "mean": math.nan}, "invalid"),
    ({"mean": 0.004, "ref": 0.0}, "tracks"),   # bands of 1 rad/s at a zero reference
    ({"mean": 0.006, "ref": 0.0}, "offset"),
])
def test_classify_names_each_outcome_at_its_thresholds(kw, expected):
    assert _cls(**kw) == expected
    assert isinstance(_cls(**kw), str)


def test_classify_takes_a_blocks_columns_at_once():
    status = np.array(["ok", "ok", "failed", "invalid", "ok", "ok"], dtype=object)
    mean = np.array([0.0, 0.3, 0.0, np.nan, -20.0, 0.0])
    lo = np.array([0.0, 0.3, 0.0, np.nan, -20.1, -1.0])
    hi = np.array([0.0, 0.3, 0.0, np.nan, -19.9, 1.0])
    rev = np.array([0, 0, 0, 0, 0, 10])
    got = classify(status, mean, lo, hi, np.full(6, REF), rev)
    assert list(got) == ["tracks", "offset", "diverged", "invalid", "stall", "limit-cycle"]
    assert set(got) <= set(OUTCOMES)
    cause = outcome_cause(got, 2000, np.array([0, 1500, 2000, 0, 1000, 0]),
                          np.array([0, 0, 0, 0, 1000, 0]), np.array([2000, 0, 0, 0, 2000, 999]))
    # tracks and diverged get no cause; u-saturated outranks a clipped radicand, which
    # outranks the cap; below half of the window nothing is the cause.
    assert list(cause) == ["", "u-saturated", "", "", "u-saturated", ""]
    assert outcome_cause("stall", 2000, 0, 1000, 2000) == "radicand-clipped"
    assert outcome_cause("offset", 2000, 0, 999, 1000) == "authority-cap"


def test_classify_refuses_an_unknown_status():
    with pytest.raises(ParameterError, match="status 'done'; allowed: ok, failed, invalid"):
        _cls(status="done")


def test_the_window_and_the_derived_sizes():
    assert tail_samples(20001, 1e-4) == 2000
    assert tail_samples(500, 1e-4) == 500
    assert tail_samples(1, 1e-3) == 1
    assert list(tail_samples(np.array([20001, 10]), 1e-4)) == [2000, 10]
    assert amplitude(-0.5, 0.3) == pytest.approx(0.4)
    assert period_s(20) == pytest.approx(0.02)
    assert math.isnan(period_s(1))


def test_reversals_of_a_sine_give_its_period():
    t = np.arange(2000) * 1e-4
    f = 50.0
    e = 0.5 * np.sin(2 * np.pi * f * t)
    # Extrema at 5, 15, ..., 195 ms: the first move sets the direction, each of the 20
    # extrema is then a reversal (the last one is left by more than h before 0.2 s).
    assert count_reversals(e, 0.04) == 20
    assert period_s(20) == pytest.approx(1 / f)
    assert count_reversals(np.linspace(0, 3, 2000), 0.04) == 0          # monotone
    rng = np.random.default_rng(5)
    assert count_reversals(0.01 * rng.standard_normal(2000), 0.04) <= 1  # ripple below h
    square = np.tile(np.r_[np.zeros(50), np.ones(50)], 20)
    assert count_reversals(square, 0.5) == 38  # 39 edges, the first sets the direction
    rows = np.stack([e, np.linspace(0, 3, 2000), square])
    assert list(count_reversals(rows, np.array([0.04, 0.04, 0.5]))) == [20, 0, 38]


def _short(name="constant", duration=0.1, **kw):
    return dataclasses.replace(SCENARIOS[name], duration_s=duration, **kw)


def test_the_radicand_check_repeats_the_loops_rk4_stages():
    # An overrunning load braked on a low supply clips the radicand; integrating again from the
    # logged states finds the stage evaluations the loop counted, over the whole run.
    plant = PlantParams(supply_pressure_pa=1.5e6)
    for substeps_s in (1e-4, 2.5e-5):
        from ehvs_analysis.run import SimSettings

        cfg = RunConfig(scenario=_short(torque_steps=((0.0, 3.0),)), controller=Pid(),
                        params=plant, settings=SimSettings(max_substep_s=substeps_s))
        run = simulate(config=cfg)
        counted = run.counters["plant_radicand_clipped"]
        assert counted > 100
        assert int(np.sum(_clipped_samples(run, 0, counts=True))) == counted


def test_tail_stats_against_the_loops_counters_and_the_gains():
    # A whole-run window (0.1 s < 0.2 s): saturated samples are the loop's counter (no
    # |u_cmd| lands exactly on the limit), and the authority samples are |x2| >= phi_2.
    pid = Pid(pid=PidGains(kp=5.0))
    run = simulate(config=RunConfig(scenario=_short(), controller=pid))
    s = tail_stats(run)
    assert s["tail_saturated_samples"] == run.counters["saturated_samples"] > 0
    assert s["tail_authority_samples"] == 0
    w, r = run["omega_rad_s"], run["omega_ref_rad_s"]
    assert s["tail_mean_error_rad_s"] == pytest.approx(sum(w - r) / len(w), rel=1e-12)
    assert s["tail_reference_rad_s"] == 40.0
    for switching in ("sat", "sign", "tanh"):
        dsc = Dsc(dsc=DscGains(switching=switching))
        run = simulate(config=RunConfig(scenario=_short(duration=0.05), controller=dsc))
        x2, phi = run["x2"], dsc.dsc.phi_2_pa
        expected = {"sat": np.sum(np.abs(x2) >= phi), "sign": np.sum(x2 != 0.0),
                    "tanh": np.sum(np.abs(np.tanh(x2 / phi)) == 1.0)}[switching]
        assert tail_stats(run)["tail_authority_samples"] == expected
    many = tail_stats_many(simulate("torque-step", c) for c in ("pid", "dsc"))
    one = [tail_stats(simulate("torque-step", c)) for c in ("pid", "dsc")]
    for k, v in many.items():
        assert list(v) == [o[k] for o in one]


def _report_plants():
    from ehvs_analysis.sweep.sampling import draw
    from ehvs_analysis.sweep.spec import load_spec

    spec = load_spec(Path(__file__).parents[1] / "reports" / "data" / "robustness-sweep.toml")
    values = draw(spec)
    return spec, values


def _row_config(spec, values, controller, sample, **extra):
    texts = {v.key: v.text(values[v.key][sample]) for v in spec.vary} | extra
    return spec.config(controller, texts)


@pytest.mark.slow(cost_s=4)
def test_the_report_sweeps_named_plants_stall_and_cycle():
    """The plants issue 18 names: DSC stalls at the pressure layer's cap on 843, 627 and
    149 (PID tracks 843), adaptive DSC holds a limit cycle of about 90 Hz on plant 33."""
    spec, values = _report_plants()
    for sample in (843, 627, 149):
        oc, cause, s = run_outcome(simulate(config=_row_config(spec, values, "dsc", sample)))
        assert (oc, cause) == ("stall", "authority-cap")
        assert s["tail_mean_error_rad_s"] < -0.8 * REF
    assert run_outcome(simulate(config=_row_config(spec, values, "pid", 843)))[0] == "tracks"
    oc, cause, s = run_outcome(simulate(config=_row_config(spec, values, "adaptive-dsc", 33)))
    assert oc == "limit-cycle"
    assert 0.008 < period_s(s["tail_reversals"]) < 0.014
    assert amplitude(s["tail_min_error_rad_s"], s["tail_max_error_rad_s"]) > 0.5
    # The controller designed on the plant's own valve time constant has no limit cycle.
    tau = repr(float(values["plant.valve_time_constant_s"][33]))
    cfg = _row_config(spec, values, "adaptive-dsc", 33, **{"model.valve_time_constant_s": tau})
    assert run_outcome(simulate(config=cfg))[0] == "tracks"


def test_classify_columns_matches_the_classification_of_each_run():
    runs = [simulate("torque-step", c) for c in ("pid", "dsc")]
    cols = tail_stats_many(runs)
    cols |= {"status": np.array([r.status for r in runs], dtype=object),
             "samples": np.array([len(r) for r in runs]),
             "duration_s": np.array([(len(r) - 1) * 1e-4 for r in runs])}
    got = classify_columns(cols)
    assert list(got["outcome"]) == [run_outcome(r)[0] for r in runs]
    with pytest.raises(ParameterError, match="columns lack tail_reversals"):
        classify_columns({k: v for k, v in cols.items() if k != "tail_reversals"})


# ---------------------------------------------------------------------------
# The steady-state stall test


def test_stall_test_at_the_nominal_point_is_the_documented_equilibrium():
    # docs/model.md: at 40 rad/s and -0.7 N m, p_L = 0.93340 MPa and u = 1.36873 V.
    t = stall_test(PlantParams(), Dsc(model=PlantParams()), torque_nm=-0.7)
    assert t.pressure_pa == pytest.approx(0.93340e6, rel=1e-5)
    assert t.u_needed_v == pytest.approx(1.36873, rel=1e-5)
    assert t.ratio > 1.0 and not t.stalls
    # With no correction and an exact model, the inverse delivers exactly what is needed.
    t0 = stall_test(PlantParams(), Dsc(model=PlantParams()), torque_nm=-1.4, k2_pa_s=0.0)
    assert t0.ratio == pytest.approx(1.0, abs=1e-12)
    assert t0.u_at_cap_v == pytest.approx(t0.u_needed_v, rel=1e-12)


@pytest.mark.slow(cost_s=4)
def test_stall_test_predicts_the_stall_of_plant_843_and_the_wider_cap_removes_it():
    spec, values = _report_plants()
    cols = {v.key.split(".", 1)[1]: values[v.key][843] for v in spec.vary
            if v.key.startswith("plant.")}
    plant = plant_arrays(**cols)
    torque = float(values["scenario.torque_steps"][843])
    ctl = spec.config("dsc").controller
    t = stall_test(plant, ctl, torque_nm=torque)
    assert t.stalls and 0.75 < t.ratio < 0.82
    assert t.u_at_cap_v < t.u_needed_v < ctl.model.max_voltage_v  # not saturated: capped
    assert not stall_test(plant, ctl, torque_nm=torque, k2_pa_s=2e9).stalls
    cfg = _row_config(spec, values, "adaptive-dsc", 843, **{"dsc.k2_pa_s": "2e9"})
    assert run_outcome(simulate(config=cfg))[0] == "tracks"


def test_stall_test_refuses_pid():
    with pytest.raises(ParameterError, match="no pressure layer; allowed: dsc"):
        stall_test(PlantParams(), Pid())
