"""The plant against docs/model.md's reference point and against independent computations."""

import dataclasses
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from reference_loop import plant_f

from ehvs_analysis import ParameterError, PlantParams
from ehvs_analysis.model.plant import equilibrium, plant_jacobian, plant_rhs

P = PlantParams()


def test_table1_defaults_and_assumed_values():
    assert P.inertia_kg_m2 == pytest.approx(3.4e-3)
    assert P.supply_pressure_pa == pytest.approx(10e6)
    assert P.oil_density_kg_m3 == pytest.approx(850.0)
    assert P.max_voltage_v == pytest.approx(10.0)


def test_equilibrium_matches_model_md_reference_point():
    # docs/model.md: p_L = 0.93340 MPa, A_sv = 5.7897e-7 m^2, u = 1.36873 V (5 significant digits).
    eq = equilibrium(40.0, -0.7, P)
    assert_allclose(eq.p_load_pa, 0.93340e6, rtol=1e-5)
    assert_allclose(eq.valve_area_m2, 5.7897e-7, rtol=1e-4)
    assert_allclose(eq.u_v, 1.36873, rtol=1e-5)
    # Invariant: the equilibrium is a fixed point of the right-hand side.
    f = plant_rhs(eq.state, eq.u_v, -0.7, P)
    scale = np.array([40.0, 1e6, 1e-7]) * np.array([P.a["a1"] + P.a["a2"] * 1e6 / 40, 1000.0, 1000.0])
    assert np.all(np.abs(f) <= 1e-12 * scale)


def test_linearized_poles_dc_gain_and_hydraulic_frequency():
    eq = equilibrium(40.0, -0.7, P)
    a, b = plant_jacobian(eq.state, eq.u_v, -0.7, P)
    poles = np.sort(np.linalg.eigvals(a).real)
    assert_allclose(poles, [-1000.0, -281.41, -14.965], rtol=1e-4)
    dc = -(np.array([1.0, 0.0, 0.0]) @ np.linalg.solve(a, b))
    assert_allclose(dc, 37.86, rtol=1e-4)
    assert_allclose(math.sqrt(P.a["a2"] * P.a["a4"]), 64.9, rtol=1e-3)


def test_rhs_matches_independent_formula():
    f_ref = plant_f(P)
    rng = np.random.default_rng(1)
    for _ in range(50):
        x = np.array([rng.uniform(-80, 80), rng.uniform(-9e6, 9e6), rng.uniform(-4e-6, 4e-6)])
        u, tl = rng.uniform(-10, 10), rng.uniform(-2, 2)
        assert_allclose(plant_rhs(x, u, tl, P), f_ref(0.0, x, u, tl), rtol=1e-12, atol=1e-9)


def test_orifice_keeps_sign_of_valve_area():
    # A closing valve (A_sv < 0) with p_L > 0 sees the drop P_s + p_L, not P_s - p_L.
    x = np.array([10.0, 5e6, -1e-7])
    c = P.a
    expected = -c["a4"] * 10.0 - c["a5"] * 5e6 + c["a6"] * math.sqrt(10e6 + 5e6) * -1e-7
    assert_allclose(plant_rhs(x, 0.0, 0.0, P)[1], expected, rtol=1e-12)


def test_negative_radicand_is_clipped_not_nan():
    x = np.array([0.0, 12e6, 1e-7])  # p_L above supply in the flow direction
    f = plant_rhs(x, 0.0, 0.0, P)
    assert np.all(np.isfinite(f))
    assert_allclose(f[1], -P.a["a5"] * 12e6, rtol=1e-12)


def test_jacobian_matches_scaled_finite_difference():
    eq = equilibrium(40.0, -0.7, P)
    a, b = plant_jacobian(eq.state, eq.u_v, -0.7, P)
    scale = np.array([1.0, 1e6, 1e-6])  # rad/s, MPa, mm^2: steps relative to each state's scale
    fd = np.empty((3, 3))
    for i in range(3):
        h = 1e-3 * scale[i]  # central difference: O(h^2) truncation, round-off ~1e-13/h
        dx = np.zeros(3)
        dx[i] = h
        fd[:, i] = (plant_rhs(eq.state + dx, eq.u_v, -0.7) - plant_rhs(eq.state - dx, eq.u_v, -0.7)) / (2 * h)
    assert_allclose(a, fd, rtol=1e-6, atol=1e-9)
    fdb = (plant_rhs(eq.state, eq.u_v + 1e-6, -0.7) - plant_rhs(eq.state, eq.u_v - 1e-6, -0.7)) / 2e-6
    assert_allclose(b, fdb, rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize(
    ("field", "value"),
    [("inertia_kg_m2", 0.0), ("supply_pressure_pa", -1.0), ("discharge_coefficient", 1.5),
     ("bulk_modulus_pa", float("nan")), ("oil_density_kg_m3", "oil")],
)
def test_params_validation_names_field_value_and_range(field, value):
    with pytest.raises(ParameterError, match=rf"plant\.{field} = .*allowed"):
        PlantParams(**{field: value})


def test_params_are_frozen_and_keyword_only():
    with pytest.raises(dataclasses.FrozenInstanceError):
        P.inertia_kg_m2 = 1.0  # type: ignore[misc]
    with pytest.raises(TypeError):
        PlantParams(3.4e-3)  # type: ignore[misc]


def test_unreachable_operating_points_raise():
    with pytest.raises(ParameterError, match="supply pressure"):
        equilibrium(40.0, -30.0, P)  # needs p_L ~ 40 MPa > 10 MPa
    with pytest.raises(ParameterError, match="u_max"):
        equilibrium(400.0, -0.7, P)
