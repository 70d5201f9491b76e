"""A sweep block packed as arrays equals `pack_runs` of its rows' configurations, element for
element, and refuses the same rows with the same one-line reasons."""

import numpy as np
import pytest

from ehvs_analysis.errors import EhvsError
from ehvs_analysis.simulation import pack_runs
from ehvs_analysis.sweep.packing import array_key, pack_block
from ehvs_analysis.sweep.sampling import draw
from ehvs_analysis.sweep.spec import parse_spec

# Plant, model (one key fixed: the model still starts from each row's plant), controller gains (DSC, adaptive, PID, Kalman), scenario (a torque step's
# value, noise level and seed, the duration) and sim fields, a choice of texts (the
# switching: one group per text). Each range passes the spec's check at its ends, but
# some rows are refused: a negative inertia and a torque beyond 1e4 N m (untruncated
# normals), and combinations: PID gains all 0, a duration off the sample grid, a substep
# longer than the sample.
SPEC = {
    "scenario": "torque-step", "controllers": ["pid", "adaptive-dsc", "kf-dsc", "dsc"],
    "samples": 96, "seed": 20261218, "method": "random", "block_size": 96,
    "set": {"scenario.omega_noise_std_rad_s": 0.05, "model.discharge_coefficient": 0.6},
    "vary": {
        "plant.inertia_kg_m2": {"dist": "normal", "mean": 3.4e-3, "std": 2.5e-3},
        "plant.bulk_modulus_pa": {"dist": "uniform", "low": 2.45e8, "high": 4.55e8},
        "model.valve_gain_m2_v": {"dist": "uniform", "low": 3e-7, "high": 5e-7},
        "dsc.k1_rad_s2": {"dist": "loguniform", "low": 200.0, "high": 3000.0},
        "dsc.switching": {"dist": "choice", "values": ["sat", "tanh"]},
        "adaptive.gamma": {"dist": "uniform", "low": 0.0, "high": 1.0},
        "adaptive.initial_torque_nm": {"dist": "uniform", "low": -1.0, "high": 0.0},
        "kalman.omega_meas_std_rad_s": {"dist": "uniform", "low": 0.01, "high": 0.1},
        "pid.kp": {"dist": "choice", "values": [0.0, 0.1725, 0.3]},
        "pid.ki": {"dist": "choice", "values": [0.0, 4.31]},
        "pid.tracking_time_s": {"dist": "uniform", "low": 0.01, "high": 0.1},
        "scenario.torque_steps": {"dist": "normal", "mean": -0.7, "std": 5e3,
                                  "format": "0:-0.7,0.5:{}"},
        "scenario.pressure_noise_std_pa": {"dist": "choice", "values": [0.0, 2e4]},
        "scenario.seed": {"dist": "uniform", "low": 0, "high": 1000},
        "scenario.duration_s": {"dist": "choice", "values": [1.2, 1.4001]},
        "sim.sample_time_s": {"dist": "choice", "values": [5e-5, 1e-4, 2e-4]},
        "sim.max_substep_s": {"dist": "choice", "values": [5e-5, 1e-4]},
    },
}


def _equal(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    if a.dtype.kind == "f":
        return bool(np.array_equal(a.view(np.int64), b.view(np.int64)))
    return bool(np.array_equal(a, b))


def _scalar(spec, values, n):
    """Rows the old way: a configuration per row (`SweepSpec.config`), its error if refused."""
    configs, slots, invalid = [], [], {}
    for i in range(n):
        texts = {v.key: v.text(values[v.key][i]) for v in spec.vary}
        for ci, c in enumerate(spec.controllers):
            row = i * len(spec.controllers) + ci
            try:
                configs.append(spec.config(c, texts))
                slots.append(row)
            except EhvsError as exc:
                invalid[row] = str(exc)
    return configs, slots, invalid


@pytest.mark.parametrize("start", [0, 40])
def test_block_packed_as_arrays_equals_pack_runs_of_its_configurations(start):
    spec = parse_spec(SPEC)
    values = {k: v[start:start + 48] for k, v in draw(spec).items()}
    assert sum(array_key(v, values[v.key]) for v in spec.vary) == len(spec.vary) - 1
    configs, slots, invalid = _scalar(spec, values, 48)
    got = pack_block(spec, values, 48)
    assert got.slots.tolist() == slots
    assert got.invalid == invalid
    # Every kind of refusal the columns check is among the first block's rows.
    reasons = " ".join(invalid.values())
    for what in ("plant.inertia_kg_m2", "pid gains are all zero", "not a whole number",
                 "scenario.torque_steps", "sim.max_substep_s"):
        assert what in reasons or start != 0, what
    assert 0.3 < len(slots) / (48 * 4) < 0.9
    want = pack_runs(configs)
    for w, g in zip(want, got.inputs, strict=True):
        for name, x, y in zip(w._fields, w, g, strict=True):
            assert _equal(x, y), name


def test_a_block_of_no_valid_row_packs_no_run():
    spec = parse_spec({**SPEC, "vary": {"plant.inertia_kg_m2": SPEC["vary"]["plant.inertia_kg_m2"]}})
    values = {"plant.inertia_kg_m2": np.array([-1e-3, -2e-3])}
    got = pack_block(spec, values, 2)
    assert len(got.slots) == 0 and len(got.inputs[0].n) == 0
    texts = ["-0.001"] * 4 + ["-0.002"] * 4
    assert got.invalid == {r: f"plant.inertia_kg_m2 = {t} is out of range; allowed: (0, 1000]"
                           for r, t in enumerate(texts)}
