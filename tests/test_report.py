"""The report pipeline end to end: simulate -> analyze -> write, deterministic, from files."""

import json
import shutil
from pathlib import Path

import pytest

from ehvs_analysis.report.claims import claims_study
from ehvs_analysis.report.pipeline import analyze_stage, simulate_stage, write_stage
from ehvs_analysis.report.studies import rounded

TUNING_FILES = [Path(__file__).parents[1] / "reports" / "data" / name
                for name in ("tuning.json", "tuning_assessments.json")]


def test_rounded_is_deterministic_and_json_safe():
    data = {"a": 0.123456789, "b": [float("nan"), float("inf"), 1e-30, -0.0], "c": 3}
    assert rounded(data) == {"a": 0.1235, "b": [None, None, 1e-30, 0.0], "c": 3}
    json.dumps(rounded(data), allow_nan=False)


def test_rounded_writes_round_off_errors_as_zero():
    # Errors below the integrator's resolution are 0 on every machine; other tiny
    # numbers (a Lyapunov share, a Nyquist point) keep their value.
    data = {"steady_state_error_rad_s": -1.42e-13, "final_error_pct": {"dsc": 3e-14, "pid": 0.3},
            "torque_hat_late_drift_nm_s": 5e-17, "v_share_x3": 1.2e-27,
            "metrics": {"omega_rms_error_steady_rad_s": [2e-10, 2e-9]}}
    assert rounded(data) == {"steady_state_error_rad_s": 0.0,
                             "final_error_pct": {"dsc": 0.0, "pid": 0.3},
                             "torque_hat_late_drift_nm_s": 0.0, "v_share_x3": 1.2e-27,
                             "metrics": {"omega_rms_error_steady_rad_s": [0.0, 2e-9]}}


@pytest.mark.slow
def test_pipeline_rebuilds_byte_identical(tmp_path, monkeypatch):
    from ehvs_analysis import simulation

    runs, data, out = tmp_path / "runs", tmp_path / "data", tmp_path / "reports"
    simulate_stage(runs)
    data.mkdir()
    for f in TUNING_FILES:  # inputs (nox -s tune writes them), not products
        shutil.copy(f, data)
    analyze_stage(runs, data)
    first = {p.name: p.read_bytes() for p in data.glob("*.json")}
    readme = write_stage(runs, data, out)
    text = readme.read_text()
    figs = {p.name: p.read_bytes() for p in (out / "figures").glob("*.png")}

    # Every claim has a verdict from the allowed three, and the table is in the report.
    claims = json.loads((data / "claims.json").read_text())["claims"]
    assert len(claims) >= 7
    assert {c["verdict"] for c in claims} <= {"holds", "does not hold", "depends on tuning"}
    assert "## The paper's claims" in text
    for case in ("constant", "reference-change", "torque-step"):
        assert f"figures/case-{case}.png" in text
    assert rounded(claims_study({p[:-5]: json.loads(b) for p, b in first.items()})) \
        == json.loads(first["claims.json"])

    # The report is rebuilt from the files alone: a second analyze and write after
    # removing everything but runs/ gives the same bytes, and neither simulates.
    shutil.rmtree(data)
    shutil.rmtree(out)

    def no_simulation(*args, **kwargs):
        raise AssertionError("the analyze and write stages must read runs/, not simulate")

    monkeypatch.setattr(simulation, "closed_loop", no_simulation)
    data.mkdir()
    for f in TUNING_FILES:
        shutil.copy(f, data)
    analyze_stage(runs, data)
    assert {p.name: p.read_bytes() for p in data.glob("*.json")} == first
    write_stage(runs, data, out)
    assert (out / "README.md").read_text() == text
    assert {p.name: p.read_bytes() for p in (out / "figures").glob("*.png")} == figs


def _committed_data() -> dict:
    from pathlib import Path

    d = Path(__file__).parents[1] / "reports" / "data"
    return {name: json.loads((d / f"{name}.json").read_text())
            for name in ("metrics", "torque_learning", "lyapunov", "adaptation", "margins",
                         "gamma_sweep", "chattering")}


def _verdicts(data: dict) -> list[str]:
    return [c["verdict"] for c in claims_study(data)["claims"]]


def test_each_claim_rule_flips_at_its_threshold():
    """Fast, no simulation: the committed data with one number moved across a rule's
    threshold changes that claim's verdict, and only that one."""
    import copy

    base = _committed_data()
    v0 = _verdicts(base)
    assert v0 == ["holds", "holds", "does not hold", "holds", "holds", "holds", "holds",
                  "depends on tuning", "holds", "does not hold", "does not hold", "holds"]

    def verdict(edit, i: int) -> str:
        """Claim i's verdict after ``edit``; every other claim's must be unchanged."""
        data = copy.deepcopy(base)
        edit(data)
        v = _verdicts(data)
        assert v[:i] + v[i + 1:] == v0[:i] + v0[i + 1:]
        return v[i]

    m = "metrics"

    def seg(data, run, kind, i=0):
        return [s for s in data[m][run]["segments"] if s["kind"] == kind][i]

    def track(pct):
        return lambda d: d[m]["constant/pid.mcap"].update(final_error_pct=pct)

    assert verdict(track(0.49), 0) == "holds"
    assert verdict(track(0.51), 0) == "does not hold"

    def slower_pid_rise(d):  # PI rising slower than DSC everywhere: DSC faster holds
        for case in ("constant", "reference-change"):
            for s in d[m][f"{case}/pid.mcap"]["segments"]:
                if s["kind"] == "reference":
                    s["rise_time_s"] = 1.0
    assert verdict(slower_pid_rise, 2) == "holds"

    def slower_dsc_settling(d):  # one DSC step settling after the PI's: depends on tuning
        seg(d, "constant/dsc.mcap", "reference").update(settling_time_s=1.0)
    assert verdict(slower_dsc_settling, 1) == "depends on tuning"

    def os_third(factor):
        return lambda d: seg(d, "constant/dsc.mcap", "reference").update(
            overshoot_pct=factor * seg(d, "constant/pid.mcap", "reference")["overshoot_pct"])
    assert verdict(os_third(0.33), 3) == "holds"
    assert verdict(os_third(0.34), 3) == "depends on tuning"

    def recovery(t):
        return lambda d: seg(d, "torque-step/pid.mcap", "torque").update(recovery_10pct_s=t)
    assert verdict(recovery(0.5), 4) == "holds"
    assert verdict(recovery(0.51), 4) == "does not hold"

    def peak(x):
        return lambda d: seg(d, "torque-step/pid.mcap", "torque").update(peak_deviation_rad_s=x)
    adaptive_peak = seg(base, "torque-step/adaptive-dsc.mcap", "torque")["peak_deviation_rad_s"]
    assert verdict(peak(adaptive_peak * 0.99), 5) == "does not hold"

    def learned(x):
        return lambda d: d["torque_learning"]["adaptive-dsc"].update(final_torque_hat_nm=x)
    assert verdict(learned(-1.387), 6) == "holds"
    assert verdict(learned(-1.385), 6) == "does not hold"

    def ungated(pct):  # the paper's law at every gamma of the sweep
        def edit(d):
            for r in d["gamma_sweep"]["rows"]:
                r.update(final_error_pct=pct, startup_overshoot_pct=5.0)
        return edit
    assert verdict(ungated(0.49), 7) == "holds"
    assert verdict(ungated(0.51), 7) == "does not hold"

    def sign_rms(x):
        def edit(d):
            row = next(r for r in d["chattering"]["rows"]
                       if r["switching"] == "sign" and r["scenario"] == "constant")
            row["omega_rms_error_steady_rad_s"] = x
        return edit
    assert verdict(sign_rms(0.19), 8) == "holds"  # 0.475 % of 40 rad/s
    assert verdict(sign_rms(0.21), 8) == "does not hold"

    def no_growth(key):
        def edit(d):
            for r in d["lyapunov"]["rows"]:
                if key in r:
                    r[key] = 0.0
        return edit
    assert verdict(no_growth("dv_dt_positive_fraction"), 9) == "holds"
    assert verdict(no_growth("dva_dt_positive_fraction"), 10) == "holds"

    def kf_final(pct):
        return lambda d: d[m]["torque-step/kf-dsc.mcap"].update(final_error_pct=pct)
    assert verdict(kf_final(0.49), 11) == "holds"
    assert verdict(kf_final(0.51), 11) == "does not hold"
