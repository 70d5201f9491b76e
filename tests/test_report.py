"""The report pipeline end to end: simulate -> analyze -> write, deterministic, from files."""

import json
import shutil

import pytest

from ehvs_analysis.claims import claims_study
from ehvs_analysis.report import analyze_stage, simulate_stage, write_stage
from ehvs_analysis.studies import rounded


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
def test_pipeline_rebuilds_byte_identical(tmp_path):
    runs, data, out = tmp_path / "runs", tmp_path / "data", tmp_path / "reports"
    simulate_stage(runs)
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
    # removing everything but runs/ gives the same bytes.
    shutil.rmtree(data)
    shutil.rmtree(out)
    analyze_stage(runs, data)
    assert {p.name: p.read_bytes() for p in data.glob("*.json")} == first
    write_stage(runs, data, out)
    assert (out / "README.md").read_text() == text
    assert {p.name: p.read_bytes() for p in (out / "figures").glob("*.png")} == figs
