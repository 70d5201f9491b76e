"""What a set of gains is worth: the four objectives and three constraints of the tuning study.

`evaluate` maps a controller family and its gains (keyed by their ``--set`` names) to
four numbers, each to be minimized:

``iae_rad``
    Tracking: IAE of ref - omega summed over the paper's three cases (nominal plant,
    noise-free, 10 kHz), in rad.
``torque_dip_rad_s``
    Disturbance rejection: the peak |omega - ref| after the unknown torque step of the
    ``torque-step`` case (nominal plant, noise-free), in rad/s.
``tv_u_noise_v``
    Valve effort under realistic measurement noise: total variation of the held u over
    the ``torque-step`` case with white noise of 0.1 rad/s on omega and 50 kPa on p_L
    (the report's realistic level, seed 1), in V.
``worst_iae_rad``
    Robustness: the largest IAE of the ``torque-step`` case over `plant_set`, sixteen
    plants drawn once (scrambled Sobol, seed `PLANT_SET_SEED`) from docs/model.md's plausible
    plant set, each with its own load after the step; the controller keeps the nominal
    model (it was designed on Table 1, not on the plant it meets).

and three constraints, each feasible when <= 0 (`assess` returns them):

``stable``
    The number of runs of the evaluation that left finite values or their plausibility
    bounds, plus 1 if the sampled loop linearized at the operating point (40 rad/s,
    -0.7 N m, `ehvs_analysis.loop_transfer`) has a closed-loop pole on or outside the
    unit circle or no steady state there.
``tracks``
    max over the three paper cases of the final error in % of the reference, minus
    `TRACK_PCT` (the report's tracking rule, 0.5 %).
``saturation``
    max over the paper cases and the noisy case of the fraction of samples with
    |u_cmd| > u_max, minus `SATURATION_LIMIT` (5 %: no sustained saturation).

Unstable or failing gains do not raise and give no NaN: their objectives say so with
`FAILED_VALUE` (1e9, far above any real value: a stalled motor's IAE over the paper's
7 s is about 300 rad, the worst chattering TV(u) about 4e5 V). Every objective takes it
when the linearized loop is unstable (the saturated valve may then keep the runs bounded,
in a limit cycle whose numbers mean nothing); an objective takes it when a run it uses
failed; ``stable`` counts both. NSGA-II compares infeasible points by their constraint
violation alone, so these values never steer the search. Objectives and constraints are rounded to `SIGNIFICANT_DIGITS`, so that
last-bit differences between CPUs never show; the same gains give the same numbers
in any process and on any executor (every run is a deterministic function of its
configuration, the noise seeded).

The runs use the package's default settings (`SimSettings()`), so they change with
them; `run_cases` is the one place that turns configurations into metrics.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..controllers import CONTROLLERS, Controller
from ..errors import ParameterError
from ..model.params import PlantParams
from ..model.scenarios import SCENARIOS
from ..overrides import parse_override
from ..run import RunConfig, SimSettings

__all__ = [
    "CONSTRAINTS",
    "FAILED_VALUE",
    "OBJECTIVES",
    "PLANT_SET_SEED",
    "PLANT_SET_SIZE",
    "Assessment",
    "CaseResult",
    "PlantCase",
    "assess",
    "assess_batch",
    "build_controller",
    "cases_of",
    "disk_margin_check",
    "evaluate",
    "evaluation_configs",
    "evaluation_fingerprint",
    "plant_configs",
    "plant_set",
    "plausible_plants",
    "round_significant",
    "run_cases",
    "run_evaluations",
    "score",
]

OBJECTIVES: dict[str, str] = {
    "iae_rad": "tracking: IAE summed over the paper's three cases, nominal, noise-free (rad)",
    "torque_dip_rad_s": "disturbance rejection: peak |omega - ref| after the torque step (rad/s)",
    "tv_u_noise_v": "valve effort: TV(u) over torque-step with 0.1 rad/s and 50 kPa noise (V)",
    "worst_iae_rad": "robustness: worst torque-step IAE over the fixed 16-plant set (rad)",
}
"""The objectives of `evaluate`, in order, each minimized, with their meaning and unit."""

CONSTRAINTS: dict[str, str] = {
    "stable": "failed runs + 1 if the linearized loop is unstable (feasible: <= 0)",
    "tracks": "worst final error of the paper cases (%) - 0.5 (feasible: <= 0)",
    "saturation": "worst fraction of samples saturated - 0.05 (feasible: <= 0)",
}
"""The constraints of `assess`, each feasible when <= 0."""

FAILED_VALUE = 1e9
"""Value of an objective whose run failed (diverged or left its plausibility bounds)."""
SIGNIFICANT_DIGITS = 6
"""Objectives and constraints are rounded to this many significant digits."""
TRACK_PCT = 0.5
"""Tracking rule of the report: final |error| below this % of the reference."""
SATURATION_LIMIT = 0.05
"""Largest fraction of a run's samples that may be saturated."""
NOISE_OMEGA_RAD_S = 0.1
NOISE_PRESSURE_PA = 5e4
NOISE_SEED = 1
"""Realistic measurement noise (the top level of the report's noise study) and its seed."""
PLANT_SET_SEED = 14
PLANT_SET_SIZE = 16
"""The Monte-Carlo plant set: scrambled Sobol points (scipy.stats.qmc), seed and count."""
OPERATING_POINT = (40.0, -0.7)
"""(rad/s, N m) where the loop is linearized for the stability constraint."""

PAPER_CASES = ("constant", "reference-change", "torque-step")

# docs/model.md, "The plausible plant set": field, low, high, log-uniform.
_PLANT_RANGES = (
    ("bulk_modulus_pa", 0.7, 1.3, False),
    ("valve_gain_m2_v", 0.7, 1.3, False),
    ("inertia_kg_m2", 0.8, 1.2, False),
    ("leakage_m5_n_s", 0.5, 2.0, True),
)
_TAU_SV_S = (0.7e-3, 1.5e-3)
_SUPPLY_PA = (7e6, 14e6)
_LOAD_AFTER_STEP_NM = (-2.0, -0.2)


@dataclass(frozen=True)
class PlantCase:
    """One plant of the Monte-Carlo set: the true plant and the load after the torque step."""

    params: PlantParams
    load_after_step_nm: float


@functools.cache
def plant_set() -> tuple[PlantCase, ...]:
    """The fixed Monte-Carlo plant set, drawn once from docs/model.md's plausible ranges.

    `PLANT_SET_SIZE` scrambled Sobol points (seed `PLANT_SET_SEED`) over seven
    independent dimensions (`plausible_plants`).
    """
    return plausible_plants(PLANT_SET_SIZE, PLANT_SET_SEED)


def plausible_plants(n: int, seed: int) -> tuple[PlantCase, ...]:
    """``n`` plants drawn from docs/model.md's plausible ranges (scrambled Sobol, ``seed``).

    Seven independent dimensions: bulk modulus and valve gain 0.7x to 1.3x, inertia 0.8x
    to 1.2x, leakage 0.5x to 2x (log-uniform), valve time constant 0.7 to 1.5 ms, supply
    pressure 7 to 14 MPa, and the load after the step -2.0 to -0.2 N m. Each value is
    rounded to 4 significant digits, so the set can be written down and rebuilt.
    """
    import warnings

    from scipy.stats import qmc

    with warnings.catch_warnings():  # balance is best at 2^m points; any count is valid
        warnings.filterwarnings("ignore", message="The balance properties of Sobol",
                                category=UserWarning)
        u = qmc.Sobol(d=7, scramble=True, seed=seed).random(n)
    nominal = PlantParams()
    cases = []
    for row in u:
        fields: dict[str, float] = {}
        for j, (name, lo, hi, log) in enumerate(_PLANT_RANGES):
            f = math.exp(math.log(lo) + row[j] * math.log(hi / lo)) if log else lo + row[j] * (hi - lo)
            fields[name] = getattr(nominal, name) * f
        fields["valve_time_constant_s"] = _TAU_SV_S[0] + row[4] * (_TAU_SV_S[1] - _TAU_SV_S[0])
        fields["supply_pressure_pa"] = _SUPPLY_PA[0] + row[5] * (_SUPPLY_PA[1] - _SUPPLY_PA[0])
        load = _LOAD_AFTER_STEP_NM[0] + row[6] * (_LOAD_AFTER_STEP_NM[1] - _LOAD_AFTER_STEP_NM[0])
        params = dataclasses.replace(nominal, **{k: _sig(v, 4) for k, v in fields.items()})
        cases.append(PlantCase(params=params, load_after_step_nm=_sig(load, 4)))
    return tuple(cases)


def evaluation_fingerprint() -> str:
    """SHA-256 (16 hex digits) of everything an evaluation depends on besides the gains and
    the code: the plant set, the settings, the noise and the limits. A checkpoint records
    it, so that one written under another definition is not replayed."""
    import hashlib
    import json

    spec = {
        "plants": [[c.params.to_dict(), c.load_after_step_nm] for c in plant_set()],
        "settings": dataclasses.asdict(SimSettings()),
        "noise": [NOISE_OMEGA_RAD_S, NOISE_PRESSURE_PA, NOISE_SEED],
        "limits": [TRACK_PCT, SATURATION_LIMIT, FAILED_VALUE, SIGNIFICANT_DIGITS],
        "operating_point": list(OPERATING_POINT),
        "cases": [SCENARIOS[c].to_dict() for c in PAPER_CASES],
        "objectives": list(OBJECTIVES), "constraints": list(CONSTRAINTS),
    }
    text = json.dumps(spec, sort_keys=True, allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def build_controller(controller: str, gains: Mapping[str, float]) -> Controller:
    """The controller ``controller`` with its defaults changed by ``gains``.

    Parameters
    ----------
    controller : str
        A name of `CONTROLLERS`.
    gains : mapping of str to float
        Values keyed by their ``--set`` names (``"pid.kp"``, ``"dsc.k1_rad_s2"``,
        ``"adaptive.gamma"``, ``"kalman.torque_walk_std_nm_sqrt_s"``...); a gain not named
        keeps its default.

    Raises
    ------
    ParameterError
        For an unknown controller, a name that is not a gain of this controller, a
        value that is not a number, or one out of the field's range.
    """
    if not isinstance(controller, str) or controller not in CONTROLLERS:
        raise ParameterError(f"unknown controller {controller!r}; allowed: {', '.join(CONTROLLERS)}")
    if not isinstance(gains, Mapping):
        raise ParameterError(
            f"gains is a {type(gains).__name__}; allowed: a dict of --set names to numbers, "
            "e.g. {'pid.kp': 0.2}")
    cls = CONTROLLERS[controller]
    sections = [f.name for f in dataclasses.fields(cls) if f.name != "model"]
    changes: dict[str, dict[str, float]] = {}
    for key, value in gains.items():
        section, name, _ = parse_override(f"{key}=0")
        if section not in sections:
            raise ParameterError(
                f"gain {key!r}: controller {controller!r} has no {section!r} section; allowed "
                f"sections: {', '.join(sections)}")
        if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
            raise ParameterError(f"gain {key!r} = {value!r} is not a number; allowed: a number")
        changes.setdefault(section, {})[name] = float(value)
    ctrl = cls()
    for section, values in changes.items():
        ctrl = dataclasses.replace(ctrl, **{section: dataclasses.replace(getattr(ctrl, section),
                                                                         **values)})
    return ctrl


def evaluation_configs(ctrl: Controller) -> list[RunConfig]:
    """The runs of one evaluation, in order: the three paper cases, the noisy case, the plant set.

    Every run uses the package's default `SimSettings`. The plant-set runs give the
    controller the nominal model explicitly (``model=PlantParams()``), since a model of
    None would mean the true plant.
    """
    settings = SimSettings()
    nominal = PlantParams()
    configs = [RunConfig(scenario=SCENARIOS[c], controller=ctrl, params=nominal,
                         settings=settings) for c in PAPER_CASES]
    step = SCENARIOS["torque-step"]
    noisy = dataclasses.replace(step, name="torque-step-noise", omega_noise_std_rad_s=NOISE_OMEGA_RAD_S,
                                pressure_noise_std_pa=NOISE_PRESSURE_PA, seed=NOISE_SEED)
    configs.append(RunConfig(scenario=noisy, controller=ctrl, params=nominal, settings=settings))
    return configs + plant_configs(ctrl, plant_set())


def plant_configs(ctrl: Controller, plants: Sequence[PlantCase]) -> list[RunConfig]:
    """The ``torque-step`` run of ``ctrl`` on each plant, with its load after the step; the
    controller keeps the nominal model (``model=PlantParams()``: None would mean the true
    plant). Default `SimSettings`."""
    step = SCENARIOS["torque-step"]
    on_model = dataclasses.replace(ctrl, model=PlantParams())
    t_step = step.torque_steps[1][0]
    return [RunConfig(scenario=dataclasses.replace(step, name=f"torque-step-plant{i}", torque_steps=(
                step.torque_steps[0], (t_step, case.load_after_step_nm))),
                      controller=on_model, params=case.params, settings=SimSettings())
            for i, case in enumerate(plants)]


@dataclass(frozen=True)
class CaseResult:
    """The metrics of one run that the objectives need.

    Attributes
    ----------
    ok : bool
        False if the run left finite values or its plausibility bounds.
    iae_rad : float
        IAE of ref - omega over the run (rad).
    torque_dip_rad_s : float
        Peak |omega - ref| after the last torque change (rad/s); NaN without one.
    tv_u_v : float
        Total variation of the held u (V).
    final_error_pct : float
        |ref - omega| at the last sample in % of the reference.
    saturated_fraction : float
        Fraction of samples with |u_cmd| > u_max.
    """

    ok: bool
    iae_rad: float
    torque_dip_rad_s: float
    tv_u_v: float
    final_error_pct: float
    saturated_fraction: float


def run_cases(configs: Sequence[RunConfig]) -> list[CaseResult]:
    """Simulate the configurations and reduce each to a `CaseResult`.

    One compiled call for the whole list (`ehvs_analysis.sweep.engine.run_block`: the
    lockstep engine, its runs in lanes of `_kernels.LANES`, each lane the loop of
    `simulate` and the metrics of `compute_metrics`, the same bits). `run_evaluations`
    runs the same cases for many controllers without a configuration per run.
    """
    from ..sweep.engine import run_block

    return cases_of(run_block(list(configs), _N_SEGMENTS))


_N_SEGMENTS = 3
"""Segments a case has at most (the paper cases)."""


def cases_of(block: Any) -> list[CaseResult]:
    """The `CaseResult` of each run of an engine block (`sweep.engine.BlockResult` with
    `_N_SEGMENTS` segment columns or more), the reduction `run_cases` applies."""
    m, seg = block.metrics, block.segments
    out = []
    for i, status in enumerate(block.status):
        if status != "ok":
            nan = math.nan
            out.append(CaseResult(False, nan, nan, nan, nan, nan))
            continue
        dips = [seg[f"seg{j}.peak_deviation_rad_s"][i] for j in range(_N_SEGMENTS)
                if seg[f"seg{j}.kind"][i] == "torque"]
        out.append(CaseResult(
            ok=True, iae_rad=float(m["iae"][i]),
            torque_dip_rad_s=float(dips[-1]) if dips else math.nan,
            tv_u_v=float(m["u_total_variation_v"][i]),
            final_error_pct=float(m["final_error_pct"][i]),
            saturated_fraction=float(m["saturated_fraction"][i]),
        ))
    return out


@functools.lru_cache(maxsize=8)
def _packed_cases(plants: tuple[PlantCase, ...]) -> tuple[Any, ...]:
    """`pack_runs` of the cases of an evaluation on ``plants`` (the four cases of
    `evaluation_configs`, then `plant_configs`) with the default PID: every array but the
    controller's kind and parameters (and, for a controller with a model of its own, the
    first four cases' model) is the same for every controller."""
    from ..simulation import pack_runs

    ctrl = build_controller("pid", {})
    return pack_runs(evaluation_configs(ctrl)[:4] + plant_configs(ctrl, plants))


def run_evaluations(ctrls: Sequence[Controller], plants: Sequence[PlantCase]
                    ) -> list[list[CaseResult]]:
    """The `CaseResult` of each case of each controller's evaluation on ``plants`` (the runs
    of ``run_cases(evaluation_configs(ctrl)[:4] + plant_configs(ctrl, plants))``, the same
    bits), all controllers' runs in one compiled call (`engine.run_packed`), packed from
    the cases packed once (`_packed_cases`) instead of a configuration per run."""
    from ..model.params import plant_coefficients
    from ..sweep.engine import block_result, run_packed

    runs, prof, segs, noise = _packed_cases(tuple(plants))
    m, e = len(runs.n), len(ctrls)
    rep = np.tile(np.arange(m), e)
    model = runs.model[rep]
    for i, ctrl in enumerate(ctrls):
        if ctrl.model is not None:  # the first four cases' controller has this model
            model[i * m: i * m + 4] = plant_coefficients(ctrl.model)
    batch = runs._replace(kind=np.repeat(np.array([int(c.kind) for c in ctrls], dtype=np.int64), m),
                          param=np.repeat(np.stack([c.pack() for c in ctrls]), m, axis=0),
                          model=model, plant=runs.plant[rep], x0=runs.x0[rep], n=runs.n[rep],
                          substeps=runs.substeps[rep], ts=runs.ts[rep])
    packed = (batch, type(prof)(*(a[rep] for a in prof)), type(segs)(*(a[rep] for a in segs)),
              noise._replace(row=noise.row[rep]))  # the noisy cases share their noise rows
    results = cases_of(block_result(run_packed(*packed), batch.ts, _N_SEGMENTS))
    return [results[i * m:(i + 1) * m] for i in range(e)]


@dataclass(frozen=True)
class Assessment:
    """Objectives and constraints of one set of gains.

    Attributes
    ----------
    controller : str
        The family.
    gains : dict of str to float
        The gains as given (``--set`` names); the others took their defaults.
    objectives : dict of str to float
        `OBJECTIVES`, each minimized, rounded to `SIGNIFICANT_DIGITS`.
    constraints : dict of str to float
        `CONSTRAINTS`, each feasible when <= 0, rounded likewise.
    disk_margin : float
        Balanced disk margin alpha of the linearized loop at the operating point
        (`ehvs_analysis.stability_margins`); 0 if unstable or without a steady state.
    failure : str
        Why runs failed or the linearization did (empty when none did).
    """

    controller: str
    gains: dict[str, float]
    objectives: dict[str, float]
    constraints: dict[str, float]
    disk_margin: float
    failure: str

    @property
    def feasible(self) -> bool:
        """Whether every constraint holds."""
        return all(v <= 0.0 for v in self.constraints.values())

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return dataclasses.asdict(self)


def evaluate(controller: str, gains: dict[str, float]) -> dict[str, float]:
    """The tuning study's objectives of a controller family with the given gains.

    Parameters
    ----------
    controller : str
        ``"pid"``, ``"dsc"``, ``"adaptive-dsc"`` or ``"kf-dsc"``.
    gains : dict of str to float
        Gains keyed by their ``--set`` names (``"pid.kp"``, ``"dsc.phi_1_rad_s"``,
        ``"adaptive.gamma"``...); missing gains take their defaults.

    Returns
    -------
    dict of str to float
        The `OBJECTIVES` (module docstring), each to be minimized; `FAILED_VALUE` where
        a run failed, and in every one if the linearized loop is unstable. Never NaN.

    Raises
    ------
    ParameterError
        For an unknown controller or gain name, or a value out of its field's range.
    """
    return assess(controller, gains).objectives


def assess(controller: str, gains: Mapping[str, float]) -> Assessment:
    """`evaluate`'s objectives with the constraints, the disk margin and any failure."""
    return assess_batch([(controller, gains)])[0]


def assess_batch(items: Sequence[tuple[str, Mapping[str, float]]]) -> list[Assessment]:
    """`assess` of each ``(controller, gains)``, the runs of all of them in one compiled call
    (`run_evaluations`); each result equals `assess` of its item alone."""
    ctrls = [build_controller(controller, gains) for controller, gains in items]
    plants = plant_set()
    names = [c.scenario.name for c in evaluation_configs(build_controller("pid", {}))]
    out = []
    for (controller, gains), ctrl, results in zip(items, ctrls, run_evaluations(ctrls, plants),
                                                  strict=True):
        alpha, linear_note = _linear_check(ctrl)
        objectives, constraints = score(results, alpha)
        failures = [name for name, r in zip(names, results, strict=True) if not r.ok]
        notes = [f"runs failed: {', '.join(failures)}"] if failures else []
        if linear_note:
            notes.append(linear_note)
        out.append(Assessment(controller=controller, gains=dict(gains), objectives=objectives,
                              constraints=constraints, disk_margin=_sig(alpha),
                              failure="; ".join(notes)))
    return out


def score(results: Sequence[CaseResult], disk_margin: float
          ) -> tuple[dict[str, float], dict[str, float]]:
    """(objectives, constraints) from the `CaseResult` of each run of `evaluation_configs`
    (in its order) and the linearized loop's disk margin (0: unstable)."""
    paper, noisy, plants = results[:3], results[3], results[4:]

    def val(r: CaseResult, x: float) -> float:
        return x if r.ok and math.isfinite(x) else FAILED_VALUE

    objectives = {
        "iae_rad": sum(val(r, r.iae_rad) for r in paper),
        "torque_dip_rad_s": val(paper[2], paper[2].torque_dip_rad_s),
        "tv_u_noise_v": val(noisy, noisy.tv_u_v),
        "worst_iae_rad": max(val(r, r.iae_rad) for r in plants),
    }
    if disk_margin <= 0.0:
        objectives = dict.fromkeys(objectives, FAILED_VALUE)
    failed = sum(not r.ok for r in results)
    constraints = {
        "stable": float(failed + (0 if disk_margin > 0.0 else 1)),
        "tracks": max(val(r, r.final_error_pct) for r in paper) - TRACK_PCT,
        "saturation": max(val(r, r.saturated_fraction) for r in [*paper, noisy]) - SATURATION_LIMIT,
    }
    return ({k: min(_sig(v), FAILED_VALUE) for k, v in objectives.items()},
            {k: min(_sig(v), FAILED_VALUE) for k, v in constraints.items()})


def _linear_check(ctrl: Controller) -> tuple[float, str]:
    """(disk margin alpha, note) of the loop linearized at `OPERATING_POINT`; alpha 0 if unstable.

    Stability from the closed-loop eigenvalues (L is strictly proper: A - B C); alpha =
    min over `margins.default_grid` of 2 |1 + L| / |1 - L|, the balanced (skew 0) disk
    margin that `stability_margins` gets from python-control, without its per-point cost.
    """
    from ..analysis.linearization import loop_transfer
    from ..analysis.margins import default_grid, loop_response
    from ..errors import EhvsError

    try:
        loop = loop_transfer(ctrl, *OPERATING_POINT, sample_time_s=SimSettings().sample_time_s)
    except (EhvsError, np.linalg.LinAlgError) as exc:
        return 0.0, f"no linearization at {OPERATING_POINT[0]:g} rad/s: {exc}"
    a, b, c = loop.A, loop.B, loop.C
    poles = np.linalg.eigvals(a - b @ c)
    if not (np.all(np.isfinite(poles)) and np.max(np.abs(poles)) < 1.0):
        return 0.0, "the linearized closed loop is unstable"
    resp = loop_response(loop, default_grid(loop).values())
    alpha = float(np.min(2.0 * np.abs(1.0 + resp) / np.abs(1.0 - resp)))
    return (alpha if math.isfinite(alpha) else 0.0), ""


def _sig(x: float, digits: int = SIGNIFICANT_DIGITS) -> float:
    x = float(x)
    if not math.isfinite(x) or x == 0.0:
        return FAILED_VALUE if not math.isfinite(x) else 0.0
    return float(f"{x:.{digits}g}")


def disk_margin_check(ctrl: Controller) -> tuple[float, str]:
    """(disk margin alpha, note) of ``ctrl``'s loop linearized at `OPERATING_POINT`; alpha 0
    if unstable (the stability constraint's check, for the modules that score otherwise)."""
    return _linear_check(ctrl)


def round_significant(x: float, digits: int = SIGNIFICANT_DIGITS) -> float:
    """``x`` to ``digits`` significant digits, as objectives are (`FAILED_VALUE` if not finite)."""
    return _sig(x, digits)
