"""Property-based tests (hypothesis): whatever the input, the package either accepts it
or refuses it with one of its own error types and a one-line message.

Covered: ``--set`` parsing and every validation it reaches (PlantParams, Scenario with
its step profiles, the gains of every controller, SimSettings, RunConfig), metrics on
arbitrary traces, and the run-file and estimates-file readers on mutated and truncated
bytes, and sweep specs. The example counts (``max_examples``) add up to 12,500 generated
cases per suite run; ``--hypothesis-show-statistics`` prints them.

The tests derandomize (a fixed seed per test), so the suite is the same on every run;
``HYPOTHESIS_RANDOM=1`` explores new cases.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ehvs_analysis import (
    SCENARIOS,
    EhvsError,
    PlantParams,
    RunConfig,
    Scenario,
    SimSettings,
    simulate,
)
from ehvs_analysis.analysis.metrics import compute_metrics
from ehvs_analysis.controllers import CONTROLLERS
from ehvs_analysis.errors import RunFileError
from ehvs_analysis.overrides import SECTIONS, apply_overrides, parse_override
from ehvs_analysis.run import Run

FAST = settings(deadline=None, derandomize=not os.environ.get("HYPOTHESIS_RANDOM"),
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture],
                database=None)


def cases(n: int) -> settings:
    """The shared settings with ``n`` generated examples."""
    return settings(FAST, max_examples=n)


def one_line_error(exc: BaseException, cls: type[BaseException] = EhvsError) -> None:
    """The refusal is the package's (a ValueError subclass) and says it in one line."""
    assert isinstance(exc, cls), f"{type(exc).__name__}: {exc}"
    assert isinstance(exc, ValueError)
    text = str(exc)
    assert text.strip() and "\n" not in text and "Traceback" not in text, text


# --- values as a user types them -----------------------------------------------------

numbers_text = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(min_value=-10**30, max_value=10**30).map(str),
    st.sampled_from(["", " ", "nan", "-inf", "1e400", "0x10", "1_000", "True", "none", "7.5",
                     "-0", "1e-400", "3,4", "0:1,1:2", "٣", "1e", ".", "--1"]),
    st.text(max_size=12),
)

FIELDS = [(section, f.name) for section, cls in SECTIONS.items()
          for f in dataclasses.fields(cls)]


def _config(controller: str) -> RunConfig:
    sc = dataclasses.replace(SCENARIOS["torque-step"], duration_s=0.01,
                             reference_steps=((0.0, 40.0),), torque_steps=((0.0, -0.7),))
    return RunConfig(scenario=sc, controller=CONTROLLERS[controller]())


CONFIGS = {name: _config(name) for name in CONTROLLERS}


@cases(2500)
@given(st.text(max_size=40))
def test_parse_override_of_any_text_splits_or_refuses_in_one_line(text):
    try:
        section, name, value = parse_override(text)
    except EhvsError as exc:
        one_line_error(exc)
    else:
        assert section in SECTIONS and name in {f.name for f in dataclasses.fields(SECTIONS[section])}
        assert value == text.partition("=")[2].strip()


@cases(2400)
@given(controller=st.sampled_from(sorted(CONTROLLERS)),
       items=st.lists(st.tuples(st.sampled_from(FIELDS), numbers_text), min_size=1, max_size=3))
def test_any_set_values_give_a_valid_config_or_one_line(controller, items):
    """Every validation --set reaches: plant, model, scenario (steps, noise, seed), sim, gains."""
    texts = [f"{section}.{name}={value}" for (section, name), value in items]
    try:
        cfg = apply_overrides(CONFIGS[controller], texts, skip_missing_sections=True)
    except EhvsError as exc:
        one_line_error(exc)
        return
    # Accepted: it is a configuration that survives its own JSON round trip.
    assert RunConfig.from_dict(cfg.to_dict()) == cfg
    for f in dataclasses.fields(cfg.params):
        v = getattr(cfg.params, f.name)
        if isinstance(v, float):
            assert math.isfinite(v), f.name


finite_or_not = st.one_of(st.floats(), st.integers(-10**6, 10**6), st.booleans(), st.none(),
                          st.text(max_size=5))


@cases(1100)
@given(st.data())
def test_plant_params_any_field_values(data):
    fields = [f.name for f in dataclasses.fields(PlantParams)]
    chosen = data.draw(st.lists(st.sampled_from(fields), min_size=1, max_size=4, unique=True))
    kwargs = {name: data.draw(finite_or_not, label=name) for name in chosen}
    try:
        p = PlantParams(**kwargs)
    except EhvsError as exc:
        one_line_error(exc)
    else:
        assert all(math.isfinite(getattr(p, n)) for n in chosen)


step_lists = st.lists(st.tuples(st.floats(-1.0, 5.0) | st.floats(), st.floats()), max_size=4)


@cases(1100)
@given(duration=st.floats() | st.integers(-5, 10**6),
       ref=step_lists | st.text(max_size=20), torque=step_lists,
       noise=st.floats(), seed=st.floats() | st.integers(-3, 2**70) | st.text(max_size=4),
       init=st.lists(st.floats(), max_size=4) | st.text(max_size=10))
def test_scenario_and_step_profiles_any_values(duration, ref, torque, noise, seed, init):
    try:
        sc = Scenario(name="p", duration_s=duration, reference_steps=ref, torque_steps=torque,
                      omega_noise_std_rad_s=noise, seed=seed, initial_state=init)
    except EhvsError as exc:
        one_line_error(exc)
        return
    assert 0.0 < sc.duration_s and math.isfinite(sc.duration_s)
    times = [t for t, _ in sc.reference_steps]
    assert times[0] == 0.0 and all(a < b for a, b in itertools.pairwise(times))
    assert isinstance(sc.seed, int) and sc.seed >= 0


@cases(1000)
@given(st.data())
def test_gains_and_settings_any_values(data):
    from ehvs_analysis import AdaptationGains, DscGains, KalmanNoise, PidGains

    cls = data.draw(st.sampled_from([DscGains, AdaptationGains, PidGains, KalmanNoise,
                                     SimSettings]))
    fields = [f.name for f in dataclasses.fields(cls)]
    chosen = data.draw(st.lists(st.sampled_from(fields), min_size=1, max_size=3, unique=True))
    kwargs = {n: data.draw(finite_or_not | st.sampled_from(["sat", "tanh", "sign"]), label=n)
              for n in chosen}
    try:
        cls(**kwargs)
    except EhvsError as exc:
        one_line_error(exc)


def test_a_fractional_seed_stays_an_error():
    """--set scenario.seed=7.5 is refused (a lenient int(float(...)) would take it as 7)."""
    for value in ("7.5", "1e0.5", "-1", "true"):
        with pytest.raises(EhvsError, match=r"scenario\.seed"):
            apply_overrides(CONFIGS["pid"], [f"scenario.seed={value}"])
    with pytest.raises(EhvsError, match=r"scenario\.seed"):
        dataclasses.replace(SCENARIOS["constant"], seed=7.5)
    assert apply_overrides(CONFIGS["pid"], ["scenario.seed=7"]).scenario.seed == 7


# --- metrics on arbitrary traces -----------------------------------------------------

@pytest.fixture(scope="module")
def short_run():
    sc = dataclasses.replace(SCENARIOS["torque-step"], duration_s=0.02,
                             torque_steps=((0.0, -0.7), (0.01, -1.4)))
    return simulate(sc, "adaptive-dsc")


trace_values = st.floats(allow_nan=True, allow_infinity=True, width=64)


@cases(700)
@given(data=st.data())
def test_metrics_of_arbitrary_traces_are_numbers_or_nan_never_a_crash(short_run, data):
    n = len(short_run)
    channels = dict(short_run.channels)
    for name in data.draw(st.lists(st.sampled_from(["omega_rad_s", "omega_ref_rad_s", "u_v",
                                                    "u_cmd_v", "torque_nm", "lyapunov_v"]),
                                   min_size=1, max_size=4, unique=True)):
        kind = data.draw(st.sampled_from(["const", "random", "spikes"]), label=name)
        if kind == "const":
            arr = np.full(n, data.draw(trace_values))
        elif kind == "random":  # a short random pattern repeated over the run
            arr = np.resize(np.array(data.draw(st.lists(trace_values, min_size=1, max_size=16))),
                            n)
        else:
            arr = channels[name].copy()
            for i in data.draw(st.lists(st.integers(0, n - 1), max_size=5)):
                arr[i] = data.draw(trace_values)
        channels[name] = arr
    run = Run(channels=channels, config=short_run.config)
    with np.errstate(all="ignore"):
        m = compute_metrics(run)
    d = m.to_dict()
    assert d["samples"] == n
    u = channels["u_v"]
    if np.all(np.isfinite(u)):
        assert m.u_max_abs_v == pytest.approx(float(np.max(np.abs(u))), rel=0, abs=0)
    for seg in m.segments:
        assert seg.start_s <= short_run.config.scenario.duration_s


# --- readers on mutated and truncated bytes ------------------------------------------

@pytest.fixture(scope="module")
def files(tmp_path_factory, short_run):
    from ehvs_analysis import write_run
    from ehvs_analysis.estimation import estimate_torque, estimates_path, write_estimates

    d = tmp_path_factory.mktemp("fuzz")
    run_file = write_run(short_run, d / "torque-step" / "adaptive-dsc.mcap")
    est = {"kf": estimate_torque(short_run, "kf")}
    est_file = write_estimates(est, estimates_path(run_file), source="torque-step/adaptive-dsc.mcap",
                               source_sha256=short_run.data_hash())
    return run_file.read_bytes(), est_file.read_bytes(), d


MUTATIONS = st.lists(
    st.tuples(st.sampled_from(["truncate", "flip", "overwrite", "insert", "delete"]),
              st.floats(0.0, 1.0, exclude_max=True), st.integers(0, 7),
              st.binary(min_size=1, max_size=8), st.integers(1, 64)),
    min_size=1, max_size=4)
"""Edits of a file: (kind, where as a fraction of its length, bit, bytes, length)."""


def mutate(data: bytes, edits) -> bytes:
    buf = bytearray(data)
    for op, where, bit, chunk, length in edits:
        if not buf:
            break
        i = int(where * len(buf))
        if op == "truncate":
            del buf[i:]
        elif op == "flip":
            buf[i] ^= 1 << bit
        elif op == "overwrite":
            buf[i:i + len(chunk)] = chunk
        elif op == "insert":
            buf[i:i] = chunk
        else:
            del buf[i:i + length]
    return bytes(buf)


@cases(1000)
@given(edits=MUTATIONS)
def test_run_file_reader_on_mutated_bytes(files, edits):
    from ehvs_analysis import load_run
    from ehvs_analysis.io.runfile import read_run_info

    good, _, d = files
    bad = mutate(good, edits)
    path = d / "mutated.mcap"
    path.write_bytes(bad)
    for recover in (False, True):
        try:
            run = load_run(path, recover=recover)
        except RunFileError as exc:
            one_line_error(exc, RunFileError)
        else:
            assert len(run) >= 1 and set(run.channels) >= {"t_s", "omega_rad_s"}
    info = read_run_info(path)  # the listing never raises: it reports the file's state
    assert info.status in {"ok", "failed", "truncated", "invalid"}
    assert "\n" not in info.error


@cases(700)
@given(edits=MUTATIONS)
def test_estimates_file_readers_on_mutated_bytes(files, edits):
    from ehvs_analysis.estimation import load_estimates
    from ehvs_analysis.viewer.replay import _read_estimates

    _, good, d = files
    path = d / "mutated.estimates.mcap"
    path.write_bytes(mutate(good, edits))
    for read in (load_estimates, _read_estimates):
        try:
            out = read(path)
        except RunFileError as exc:
            one_line_error(exc, RunFileError)
        else:
            assert isinstance(out, dict)


# --- sweep specs ---------------------------------------------------------------------

_SPEC_KEYS = ("plant.bulk_modulus_pa", "plant.inertia_kg_m2", "scenario.duration_s",
              "pid.kp", "dsc.k1_rad_s2", "adaptive.gamma", "sim.sample_time_s",
              "plant.nonsense", "bogus.key", "scenario.torque_steps", "model.valve_gain_m2_v")
_SPEC_VALUES = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10, 10**7),
                         st.text(max_size=12), st.booleans(), st.lists(st.integers(), max_size=3))
_VARY = st.dictionaries(
    st.sampled_from(("dist", "low", "high", "mean", "std", "median", "sigma", "values",
                     "levels", "format", "extra")),
    st.one_of(st.sampled_from(("uniform", "loguniform", "normal", "lognormal", "choice",
                               "gauss")), _SPEC_VALUES, st.lists(st.floats(0.1, 10.0), max_size=4)),
    max_size=5)


@cases(1500)
@given(st.fixed_dictionaries(
    {},
    optional={
        "scenario": st.one_of(st.sampled_from(("constant", "torque-step", "nope")), _SPEC_VALUES),
        "controllers": st.one_of(st.lists(st.sampled_from(("pid", "dsc", "adaptive-dsc",
                                                           "kf-dsc", "x")), max_size=3),
                                 _SPEC_VALUES),
        "samples": st.one_of(st.integers(-5, 10**9), _SPEC_VALUES),
        "seed": st.one_of(st.integers(-5, 2**70), _SPEC_VALUES),
        "method": st.one_of(st.sampled_from(("random", "sobol", "lhs", "grid", "saltelli", "halton")),
                            _SPEC_VALUES),
        "block_size": st.one_of(st.integers(-2, 10**6), _SPEC_VALUES),
        "set": st.dictionaries(st.sampled_from(_SPEC_KEYS), _SPEC_VALUES, max_size=3),
        "vary": st.dictionaries(st.sampled_from(_SPEC_KEYS), _VARY, max_size=3),
        "unknown": _SPEC_VALUES,
    }))
def test_a_sweep_spec_is_accepted_or_refused_in_one_line(data):
    from ehvs_analysis.sweep.spec import SpecError, parse_spec

    try:
        spec = parse_spec(data)
    except SpecError as exc:
        one_line_error(exc, SpecError)
    else:  # what was accepted is complete and names only known keys
        assert spec.samples > 0 and spec.controllers and spec.method in (
            "random", "sobol", "lhs", "grid", "saltelli")


@cases(500)
@given(st.sampled_from(("plant.bulk_modulus_pa", "plant.inertia_kg_m2", "pid.kp",
                        "adaptive.gamma", "scenario.torque_steps", "sim.sample_time_s")),
       _VARY, st.sampled_from(("random", "sobol", "lhs", "grid", "saltelli")), st.integers(1, 64))
def test_a_sweep_specs_vary_table_is_accepted_or_refused_in_one_line(key, table, method, n):
    from ehvs_analysis.sweep.spec import SpecError, parse_spec

    data = {"scenario": "torque-step", "controllers": ["pid", "adaptive-dsc"], "samples": n,
            "seed": 1, "method": method, "vary": {key: table}}
    try:
        spec = parse_spec(data)
    except SpecError as exc:
        one_line_error(exc, SpecError)
    else:
        assert [v.key for v in spec.vary] == [key]
