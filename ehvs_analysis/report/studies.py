"""The report's run sets (which configurations to simulate) and their analyses.

Each study is a list of `StudyRun`: a relative path under ``runs/`` and the complete
`RunConfig`. The simulate stage writes them; the analyze stage reads them back from
the files (never from memory) and reduces them to JSON-ready dicts.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..analysis.metrics import compute_metrics, growth_samples
from ..controllers import (
    CONTROLLERS,
    AdaptationGains,
    AdaptiveDsc,
    Dsc,
    DscGains,
)
from ..io.json_safe import from_json
from ..model.params import PlantParams
from ..model.scenarios import SCENARIOS, Scenario
from ..run import Run, RunConfig, SimSettings
from ..segments import segment_starts, settle_time

__all__ = [
    "ALL_CONTROLLERS",
    "AdaptationRow",
    "AdaptationStudy",
    "ChatteringRow",
    "ChatteringStudy",
    "GammaSweepRow",
    "GammaSweepStudy",
    "LyapunovEpisode",
    "LyapunovRow",
    "LyapunovStudy",
    "Provenance",
    "RateLimitLayer",
    "RateLimits",
    "RobustnessRow",
    "RobustnessStudy",
    "RunProvenance",
    "SampleRateRow",
    "SampleRateStudy",
    "StudyRun",
    "TorqueLearning",
    "adaptation_runs",
    "adaptation_study",
    "chattering_runs",
    "chattering_study",
    "gamma_sweep_runs",
    "gamma_sweep_study",
    "lyapunov_study",
    "paper_runs",
    "robustness_runs",
    "robustness_study",
    "rounded",
    "sample_rate_runs",
    "sample_rate_study",
    "torque_learning_study",
]

ALL_CONTROLLERS = ("pid", "dsc", "adaptive-dsc", "kf-dsc")
REALISTIC_NOISE = {"omega_noise_std_rad_s": 0.1, "pressure_noise_std_pa": 5e4}


@dataclass(frozen=True)
class StudyRun:
    """One run of a study: where it is written under runs/, and what it is."""

    relpath: str
    config: RunConfig

    def path(self, runs_dir: Path) -> Path:
        """Absolute path of the run file."""
        return Path(runs_dir) / self.relpath


@dataclass(frozen=True)
class ChatteringRow:
    """One switching function's run in the chattering study (SI units, % where named)."""

    run: str
    scenario: str
    switching: str
    phi_1_rad_s: float
    u_total_variation_v: float
    u_tv_steady_v_per_s: float
    omega_ripple_pp_rad_s: float
    omega_rms_error_steady_rad_s: float
    overshoot_pct: float
    final_error_pct: float
    saturated_fraction: float


@dataclass(frozen=True)
class AdaptationRow:
    """One variant of the adaptive law in the adaptation study."""

    run: str
    variant: str
    noisy: bool
    startup_overshoot_pct: float
    torque_hat_min_nm: float
    torque_hat_late_mean_nm: float
    torque_hat_late_std_nm: float
    torque_hat_late_drift_nm_s: float
    time_to_5pct_s: float | None
    final_error_pct: float
    peak_deviation_rad_s: float


@dataclass(frozen=True)
class TorqueLearning:
    """How an in-loop torque estimate learned the torque-step case's step (N m, s; None:
    never within the band)."""

    final_torque_hat_nm: float
    time_to_5pct_s: float | None
    time_to_1pct_s: float | None
    torque_hat_before_step_nm: float


@dataclass(frozen=True)
class GammaSweepRow:
    """The paper's ungated law at one adaptation gain."""

    run: str
    gamma: float
    startup_overshoot_pct: float
    final_error_pct: float
    torque_hat_min_nm: float
    torque_hat_at_step_nm: float
    time_to_5pct_s: float | None
    learning_time_constant_s: float
    peak_deviation_rad_s: float


def _json_form(obj: Any) -> dict[str, Any]:
    """A product's JSON-ready form (before `rounded`): its ``asdict``, tuples as lists."""
    def lists(x: Any) -> Any:
        if isinstance(x, dict):
            return {k: lists(v) for k, v in x.items()}
        if isinstance(x, list | tuple):
            return [lists(v) for v in x]
        return x

    return lists(dataclasses.asdict(obj))


@dataclass(frozen=True, kw_only=True)
class ChatteringStudy:
    """The chattering product (``reports/data/chattering.json``): its rows and the steady
    window (s) of the ripple and RMS figures."""

    rows: tuple[ChatteringRow, ...] = ()
    steady_window_s: tuple[float, float] = (0.5, 1.0)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (before `rounded`), as the analyze stage writes it."""
        return _json_form(self)


@dataclass(frozen=True, kw_only=True)
class AdaptationStudy:
    """The adaptation product (``reports/data/adaptation.json``): its rows and the late
    window (s) of the estimate's mean, spread and drift."""

    rows: tuple[AdaptationRow, ...] = ()
    late_window_s: tuple[float, float] = (3.0, 4.0)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (before `rounded`), as the analyze stage writes it."""
        return _json_form(self)


@dataclass(frozen=True, kw_only=True)
class GammaSweepStudy:
    """The gamma-sweep product (``reports/data/gamma_sweep.json``): its rows, by falling
    gamma, and the start-up overshoot (%) a gamma must stay below to pass."""

    rows: tuple[GammaSweepRow, ...] = ()
    overshoot_limit_pct: float = 10.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (before `rounded`), as the analyze stage writes it."""
        return _json_form(self)


@dataclass(frozen=True, kw_only=True)
class LyapunovEpisode:
    """A run of consecutive samples where V grows: its start and length (s), the growth
    of V (V's SI units) and that growth as a fraction of V's peak."""

    start_s: float
    duration_s: float
    growth: float
    growth_of_peak: float


@dataclass(frozen=True, kw_only=True)
class LyapunovRow:
    """Where and how often V grows along one DSC-family run (fractions of the samples; None:
    no sample in that window). The two ``dv*a`` fractions only for an adaptive law with
    gamma > 0 (None otherwise, and then absent from the JSON)."""

    run: str
    controller: str
    scenario: str
    dv_dt_positive_fraction: float
    dv_dt_positive_fraction_scaled: float
    dv_dt_positive_fraction_transients: float | None
    dv_dt_positive_fraction_steady: float | None
    v_share_x1: float
    v_share_x2: float
    v_share_x3: float
    episodes: tuple[LyapunovEpisode, ...]
    dva_dt_positive_fraction: float | None = None
    dv1a_dt_positive_fraction: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """The row as the lyapunov study writes it: the adaptive fractions left out when None."""
        d = _json_form(self)
        for k in ("dva_dt_positive_fraction", "dv1a_dt_positive_fraction"):
            if d[k] is None:
                del d[k]
        return d


@dataclass(frozen=True, kw_only=True)
class LyapunovStudy:
    """The lyapunov product (``reports/data/lyapunov.json``): one row per DSC-family paper
    run and the window after each change that counts as transient (s)."""

    rows: tuple[LyapunovRow, ...]
    transient_window_s: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (before `rounded`), as the analyze stage writes it."""
        return {"rows": [r.to_dict() for r in self.rows],
                "transient_window_s": self.transient_window_s}


@dataclass(frozen=True, kw_only=True)
class RobustnessRow:
    """One paper controller on ``torque-step`` with one parameter of the true plant off
    its nominal value (SI units; NaN where a run that did not stay finite has no figure)."""

    run: str
    parameter: str
    value: float
    controller: str
    status: str
    startup_overshoot_pct: float
    startup_settling_s: float
    torque_peak_deviation_rad_s: float
    final_error_pct: float
    saturated_fraction: float
    plant_radicand_clipped: int


@dataclass(frozen=True, kw_only=True)
class RobustnessStudy:
    """The robustness product (``reports/data/robustness.json``): its rows and the nominal
    value of each swept parameter (SI units, by `PlantParams` field)."""

    rows: tuple[RobustnessRow, ...]
    nominal: dict[str, float]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (before `rounded`), as the analyze stage writes it."""
        return _json_form(self)


@dataclass(frozen=True, kw_only=True)
class SampleRateRow:
    """One paper controller at one controller rate (Hz; phi_3 None for the PID). The
    tracking figures are None for a run that did not stay finite; the window errors are
    over the run's last `WINDOW_S`, in % of the reference."""

    run: str
    rate_hz: int
    controller: str
    phi_3_m2: float | None
    status: str
    startup_overshoot_pct: float | None
    startup_settling_s: float | None
    torque_peak_deviation_rad_s: float | None
    u_total_variation_v: float
    u_change_per_sample_v: float
    saturated_fraction: float
    final_error_pct: float | None
    window_mean_error_pct: float | None
    window_max_error_pct: float | None


@dataclass(frozen=True, kw_only=True)
class RateLimitLayer:
    """The linearized rate limit of the DSC with one valve-area layer
    (`rate_limit.rate_limit_study`): the observer factor q per rate, keyed by the rate (Hz)
    as text."""

    phi_3_m2: float
    k3_m2_s: float
    observer_limit_hz: float
    linear_limit_hz: float
    observer_factor: dict[str, float]


@dataclass(frozen=True, kw_only=True)
class RateLimits:
    """The DSC's rate limit with its default and with the retuned valve-area layer."""

    default: RateLimitLayer
    retuned: RateLimitLayer


@dataclass(frozen=True, kw_only=True)
class SampleRateStudy:
    """The sample-rate product (``reports/data/sample_rate.json``): the rows, the window
    (s) the tracking verdict rests on, the linearized limit."""

    rows: tuple[SampleRateRow, ...]
    window_s: float = 0.2
    linear: RateLimits | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (before `rounded`), as the analyze stage writes it."""
        return _json_form(self)


@dataclass(frozen=True, kw_only=True)
class RunProvenance:
    """Where one run of the report came from: its case, controller, noise seed, length
    (samples), status, the hash of its data (first 16 hex digits) and its model counters."""

    scenario: str
    controller: str
    seed: int
    samples: int
    status: str
    data_sha256: str
    counters: dict[str, int] = dataclasses.field(default_factory=dict)


@dataclass(frozen=True, kw_only=True)
class Provenance:
    """The provenance product (``reports/data/provenance.json``): every run by its path
    under runs/, the libraries' versions, and what the hash is."""

    runs: dict[str, RunProvenance]
    libraries: dict[str, str]
    hash: str

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (before `rounded`), as the analyze stage writes it."""
        return _json_form(self)


ERROR_RESOLUTION = 1e-9
"""Smallest error written to the report's data: speed errors (rad/s, %), torque drifts and
spreads below it are round-off, below what the integration resolves (RK4 and Radau agree
to 4e-11 to 2e-7 rad/s; float64 at 40 rad/s resolves 7e-15 rad/s), and are written as 0,
identically on every machine."""

_ERROR_KEY = re.compile(r"error|drift|late_std|tv_steady")


def rounded(obj: Any, sig: int = 4, *, floor: float = 0.0) -> Any:
    """Round every float in a JSON-ready structure to ``sig`` significant digits.

    So that another machine's last-bit differences do not change the report's text.
    NaN and inf become None. Under a key naming an error (``*error*``, ``*drift*``,
    ``*late_std*``, ``*tv_steady*``), values below `ERROR_RESOLUTION` in magnitude
    become 0.0 (``floor`` carries that down the tree).
    """
    if isinstance(obj, dict):
        return {str(k): rounded(v, sig, floor=ERROR_RESOLUTION
                                if _ERROR_KEY.search(str(k)) else floor)
                for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [rounded(v, sig, floor=floor) for v in obj]
    if isinstance(obj, bool | int | str) or obj is None:
        return obj
    if isinstance(obj, float | np.floating):
        x = float(obj)
        if not math.isfinite(x):
            return None
        if abs(x) < floor or x == 0.0:
            return 0.0
        return float(f"{x:.{sig}g}")
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.ndarray):
        return rounded(obj.tolist(), sig, floor=floor)
    raise TypeError(f"cannot round {type(obj).__name__}")


def _cfg(scenario: Scenario, controller, params: PlantParams | None = None,
         settings: SimSettings | None = None) -> RunConfig:
    return RunConfig(scenario=scenario, controller=controller,
                     params=params or PlantParams(), settings=settings or SimSettings())


def paper_runs() -> list[StudyRun]:
    """The paper's three cases with every controller: ``CASE/CONTROLLER.mcap``."""
    return [
        StudyRun(f"{name}/{c}.mcap", _cfg(sc, CONTROLLERS[c]()))
        for name, sc in SCENARIOS.items()
        for c in ALL_CONTROLLERS
    ]


SWITCHINGS = ("sign", "sat", "tanh")


def chattering_runs() -> list[StudyRun]:
    """DSC with sign(), sat() and tanh() on ``constant`` and on noisy ``torque-step``.

    Also the prototype's wide layer (phi_1 = 2 rad/s) under noise, since the
    default narrow layer trades noise sensitivity for the torque-step error.
    """
    runs = []
    noisy = dataclasses.replace(SCENARIOS["torque-step"], name="torque-step-noisy",
                                omega_noise_std_rad_s=0.05, pressure_noise_std_pa=2e4, seed=1)
    wide = {"k1_rad_s2": 400.0, "phi_1_rad_s": 2.0, "tau_1_s": 2e-3, "tau_2_s": 1e-3, "k2_pa_s": 2e8, "phi_2_pa": 2e5}
    for sc in (SCENARIOS["constant"], noisy):
        for sw in SWITCHINGS:
            runs.append(StudyRun(f"studies/chattering/{sc.name}/dsc-{sw}.mcap",
                                 _cfg(sc, Dsc(dsc=DscGains(switching=sw)))))
        runs.append(StudyRun(f"studies/chattering/{sc.name}/dsc-sat-wide.mcap",
                             _cfg(sc, Dsc(dsc=DscGains(**wide)))))
    return runs


ADAPTATION_VARIANTS: dict[str, AdaptationGains] = {
    "gated (default)": AdaptationGains(),
    "paper law (no gate)": AdaptationGains(gate_rad_s=math.inf),
    "gated + projection [-3, 0] N m": AdaptationGains(torque_min_nm=-3.0, torque_max_nm=0.0),
    "gated + sigma-mod 1/s": AdaptationGains(sigma_1_s=1.0),
    "no gate + projection [-3, 0] N m": AdaptationGains(gate_rad_s=math.inf, torque_min_nm=-3.0,
                                                         torque_max_nm=0.0),
}


def label_slug(text: str) -> str:
    return "".join(ch if ch.isalnum() else "-" for ch in text.lower()).strip("-").replace("--", "-")


def adaptation_runs() -> list[StudyRun]:
    """Adaptive-DSC variants on ``torque-step`` clean and with realistic noise, 4 s."""
    runs = []
    for noise, tag in ((False, "clean"), (True, "noisy")):
        sc = dataclasses.replace(SCENARIOS["torque-step"], name=f"torque-step-4s-{tag}",
                                 duration_s=4.0, seed=2, **(REALISTIC_NOISE if noise else {}))
        for label, gains in ADAPTATION_VARIANTS.items():
            runs.append(StudyRun(f"studies/adaptation/{sc.name}/{label_slug(label)}.mcap",
                                 _cfg(sc, AdaptiveDsc(adaptive=gains))))
    return runs


GAMMA_SWEEP = (0.3, 0.03, 0.01, 0.003)
"""Adaptation gains for the paper's ungated law (40): the default 0.3 and docs/model.md's
prototype 0.03, then slower."""


def gamma_sweep_runs() -> list[StudyRun]:
    """The paper's ungated law (40) on the clean 4 s ``torque-step`` at each `GAMMA_SWEEP`."""
    sc = dataclasses.replace(SCENARIOS["torque-step"], name="torque-step-4s-clean",
                             duration_s=4.0, seed=2)
    return [StudyRun(f"studies/gamma-sweep/gamma={g:g}.mcap",
                     _cfg(sc, AdaptiveDsc(adaptive=AdaptationGains(gamma=g,
                                                                   gate_rad_s=math.inf))))
            for g in GAMMA_SWEEP]


ROBUSTNESS_SWEEP: dict[str, tuple[float, ...]] = {
    "supply_pressure_pa": (5e6, 7e6, 14e6, 21e6),
    "oil_density_kg_m3": (800.0, 900.0),
    "max_voltage_v": (5.0, 3.0),
    # Table 1's values that a real drive knows least well: the effective bulk modulus
    # (entrained air) and the valve gain +-30 %, the load inertia +-20 %.
    "bulk_modulus_pa": (2.45e8, 4.55e8),
    "valve_gain_m2_v": (2.961e-7, 5.499e-7),
    "inertia_kg_m2": (2.72e-3, 4.08e-3),
}
"""The assumed parameters of docs/model.md and uncertain ones of Table 1, and the true-plant
values swept (controllers keep their nominal design model)."""


def robustness_runs() -> list[StudyRun]:
    """The paper controllers on ``torque-step`` with the true plant off the nominal values.

    Every controller keeps the nominal model (Table 1 and P_s = 10 MPa,
    rho = 850 kg/m^3, u_max = 10 V) in its law; only the simulated plant changes.
    """
    runs = []
    nominal = PlantParams()
    for field, values in ROBUSTNESS_SWEEP.items():
        for v in values:
            plant = dataclasses.replace(nominal, **{field: v})
            for c in ("pid", "dsc", "adaptive-dsc"):
                ctrl = CONTROLLERS[c]()
                if c != "pid":
                    ctrl = dataclasses.replace(ctrl, model=nominal)
                runs.append(StudyRun(f"studies/robustness/{field}={v:g}/{c}.mcap",
                                     _cfg(SCENARIOS["torque-step"], ctrl, params=plant)))
    return runs


SAMPLE_RATES_HZ = (10_000, 5_000, 2_000, 1_000)


RETUNED_RATE_HZ = 2_000
"""The rate at which the DSC family is rerun with the wider valve-area layer
(`rate_limit.RETUNED_PHI3_M2`)."""
WINDOW_S = 0.2
"""Tracking at a lower rate is judged on the worst sample of the run's last 0.2 s, not
on its last sample: a limit cycle's last sample is luck."""


def sample_rate_runs() -> list[StudyRun]:
    """The paper controllers on ``torque-step`` at lower controller rates (same gains), and
    the DSC family at `RETUNED_RATE_HZ` with the valve-area layer widened to
    `rate_limit.RETUNED_PHI3_M2` (everything else the same)."""
    from ..analysis.rate_limit import RETUNED_PHI3_M2, with_phi3

    runs = [
        StudyRun(f"studies/sample-rate/{hz}hz/{c}.mcap",
                 _cfg(SCENARIOS["torque-step"], CONTROLLERS[c](),
                      settings=SimSettings(sample_time_s=1.0 / hz)))
        for hz in SAMPLE_RATES_HZ
        for c in ("pid", "dsc", "adaptive-dsc")
    ]
    runs += [StudyRun(f"studies/sample-rate/{RETUNED_RATE_HZ}hz-phi3={RETUNED_PHI3_M2:g}/{c}.mcap",
                      _cfg(SCENARIOS["torque-step"], with_phi3(c, RETUNED_PHI3_M2),
                           settings=SimSettings(sample_time_s=1.0 / RETUNED_RATE_HZ)))
             for c in ("dsc", "adaptive-dsc")]
    return runs


# ---------------------------------------------------------------------------
# Analyses (runs loaded from files in, JSON-ready dicts out)


def _tv_after(run: Run, t0: float) -> float:
    u = run["u_v"][run["t_s"] >= t0]
    return float(np.sum(np.abs(np.diff(u))))


def chattering_study(runs: dict[str, Run]) -> dict[str, Any]:
    """Total variation of u, ripple of omega in steady state, per switching function."""
    rows = []
    for rel, run in sorted(runs.items()):
        m = compute_metrics(run)
        t = run["t_s"]
        steady = (t >= 0.5) & (t < 1.0)
        e = run["omega_rad_s"][steady] - run["omega_ref_rad_s"][steady]
        g = run.controller.dsc
        rows.append(ChatteringRow(
            run=rel,
            scenario=run.scenario.name,
            switching=g.switching,
            phi_1_rad_s=g.phi_1_rad_s,
            u_total_variation_v=m.u_total_variation_v,
            u_tv_steady_v_per_s=_tv_after(run, 0.5) / (t[-1] - 0.5),
            omega_ripple_pp_rad_s=float(np.ptp(e)),
            omega_rms_error_steady_rad_s=float(np.sqrt(np.mean(e * e))),
            overshoot_pct=m.segments[0].overshoot_pct,
            final_error_pct=m.final_error_pct,
            saturated_fraction=m.saturated_fraction,
        ))
    return ChatteringStudy(rows=tuple(rows), steady_window_s=(0.5, 1.0)).to_dict()


def lyapunov_study(runs: dict[str, Run]) -> dict[str, Any]:
    """Where and how often V = (x1^2 + x2^2 + x3^2)/2 grows along the DSC-family runs.

    The paper claims dV/dt = -k1 x1 s(x1) - k2 x2 s(x2) - k3 x3 s(x3) <= 0. The filter
    errors alpha_i - alpha_id and the cross terms it drops make V grow at times; this
    reports the fraction of samples with dV/dt > 0 (round-off excluded), the same for V
    with each error scaled by its boundary-layer width, the share of V carried by each
    term, and the largest growth episodes.
    """
    rows = []
    for rel, run in sorted(runs.items()):
        v = run["lyapunov_v"]
        if np.all(np.isnan(v)):
            continue
        t = run["t_s"]
        pos = growth_samples(v)
        peak = np.nanmax(v)
        ts = run.config.settings.sample_time_s
        # Episodes: runs of consecutive growing samples.
        edges = np.flatnonzero(np.diff(np.concatenate(([0], pos.astype(int), [0]))))
        starts, ends = edges[::2], edges[1::2]
        episodes = sorted(
            (LyapunovEpisode(start_s=float(t[s]), duration_s=float((e - s) * ts),
                             growth=float(v[e] - v[s]),
                             growth_of_peak=float((v[e] - v[s]) / peak))
             for s, e in zip(starts, ends, strict=True)),
            key=lambda ep: -ep.growth,
        )[:3]
        x1, x2, x3 = run["x1"], run["x2"], run["x3"]
        total = np.sum(x1**2) + np.sum(x2**2) + np.sum(x3**2)
        # The same test on V with each error in units of its boundary layer, so that the
        # speed and valve errors count as much as the pressure error (in SI, x2 in Pa
        # carries all of V): the verdict should not rest on the choice of units.
        g = run.controller.dsc
        vs = 0.5 * ((x1 / g.phi_1_rad_s) ** 2 + (x2 / g.phi_2_pa) ** 2 + (x3 / g.phi_3_m2) ** 2)
        pos_scaled = growth_samples(vs)
        # Where: growth during the first 0.2 s after a change vs the rest.
        near = np.zeros_like(pos)
        for tc, _ in segment_starts(run.scenario):
            near |= (t[:-1] >= tc) & (t[:-1] < tc + 0.2)
        dva = dv1a = None
        ad = getattr(run.controller, "adaptive", None)
        if ad is not None and ad.gamma > 0:
            # The adaptive case's own function (docs/model.md): V + (That - T_L)^2/(2 gamma), and
            # its speed part x1^2/2 + (That - T_L)^2/(2 gamma), where the adaptive law's
            # cross term is meant to cancel.
            dt2 = (run["torque_hat_nm"] - run["torque_nm"]) ** 2 / (2.0 * ad.gamma)
            dva = float(np.mean(growth_samples(v + dt2)))
            dv1a = float(np.mean(growth_samples(0.5 * x1**2 + dt2)))
        rows.append(LyapunovRow(
            run=rel,
            controller=run.controller.name,
            scenario=run.scenario.name,
            dv_dt_positive_fraction=float(np.mean(pos)),
            dv_dt_positive_fraction_scaled=float(np.mean(pos_scaled)),
            dv_dt_positive_fraction_transients=float(np.mean(pos[near])) if near.any() else None,
            dv_dt_positive_fraction_steady=float(np.mean(pos[~near])) if (~near).any() else None,
            v_share_x1=float(np.sum(x1**2) / total),
            v_share_x2=float(np.sum(x2**2) / total),
            v_share_x3=float(np.sum(x3**2) / total),
            episodes=tuple(episodes),
            dva_dt_positive_fraction=dva,
            dv1a_dt_positive_fraction=dv1a,
        ))
    return LyapunovStudy(rows=tuple(rows), transient_window_s=0.2).to_dict()


def adaptation_study(runs: dict[str, Run]) -> dict[str, Any]:
    """Estimate drift and tracking per adaptive-law variant, clean and noisy."""
    rows = []
    labels = {label_slug(k): k for k in ADAPTATION_VARIANTS}
    for rel, run in sorted(runs.items()):
        t, th, tq = run["t_s"], run["torque_hat_nm"], run["torque_nm"]
        m = compute_metrics(run)
        late = t >= 3.0
        after = t >= 1.0
        err = th[after] - tq[after]
        t5 = _none(settle_time(t[after], np.abs(err) <= 0.05 * np.abs(tq[after]), 1.0))
        rows.append(AdaptationRow(
            run=rel,
            variant=labels[Path(rel).stem],
            noisy="noisy" in run.scenario.name,
            startup_overshoot_pct=m.segments[0].overshoot_pct,
            torque_hat_min_nm=float(np.min(th)),
            torque_hat_late_mean_nm=float(np.mean(th[late])),
            torque_hat_late_std_nm=float(np.std(th[late])),
            torque_hat_late_drift_nm_s=float(np.polyfit(t[late], th[late], 1)[0]),
            time_to_5pct_s=t5,
            final_error_pct=m.final_error_pct,
            peak_deviation_rad_s=m.segments[-1].peak_deviation_rad_s,
        ))
    return AdaptationStudy(rows=tuple(rows), late_window_s=(3.0, 4.0)).to_dict()


def robustness_study(runs: dict[str, Run]) -> dict[str, Any]:
    """Tracking with the true plant off the design model (assumed parameters swept)."""
    rows = []
    for rel, run in sorted(runs.items()):
        m = compute_metrics(run)
        field, value = Path(rel).parent.name.split("=")
        rows.append(RobustnessRow(
            run=rel,
            parameter=field,
            value=float(value),
            controller=run.controller.name,
            status=run.status,
            startup_overshoot_pct=m.segments[0].overshoot_pct,
            startup_settling_s=m.segments[0].settling_time_s,
            torque_peak_deviation_rad_s=m.segments[-1].peak_deviation_rad_s,
            final_error_pct=m.final_error_pct,
            saturated_fraction=m.saturated_fraction,
            plant_radicand_clipped=run.counters.get("plant_radicand_clipped", 0),
        ))
    return RobustnessStudy(rows=tuple(rows), nominal={k: getattr(PlantParams(), k)
                                                      for k in ROBUSTNESS_SWEEP}).to_dict()


def sample_rate_study(runs: dict[str, Run]) -> dict[str, Any]:
    """Tracking at lower controller rates with the 10 kHz gains, and the linearized limit.

    Per run: the valve-area layer phi_3 (None for the PID), the usual metrics, and the
    error over the last `WINDOW_S` of the run (mean and worst |ref - omega| in % of the
    reference), on which the tracking verdict rests. ``linear``: `rate_limit.rate_limit_study`.
    """
    from ..analysis.rate_limit import rate_limit_study

    rows = []
    for rel, run in sorted(runs.items()):
        m = compute_metrics(run)
        ok = run.status == "ok"
        t = run["t_s"]
        last = t >= t[-1] - WINDOW_S
        err = 100.0 * np.abs(run["omega_ref_rad_s"][last] - run["omega_rad_s"][last]) / np.abs(
            run["omega_ref_rad_s"][last])
        dsc = getattr(run.controller, "dsc", None)
        rows.append(SampleRateRow(
            run=rel,
            rate_hz=round(1.0 / run.config.settings.sample_time_s),
            controller=run.controller.name,
            phi_3_m2=None if dsc is None else dsc.phi_3_m2,
            status=run.status,
            startup_overshoot_pct=m.segments[0].overshoot_pct if ok else None,
            startup_settling_s=m.segments[0].settling_time_s if ok else None,
            torque_peak_deviation_rad_s=m.segments[-1].peak_deviation_rad_s if ok else None,
            u_total_variation_v=m.u_total_variation_v,
            u_change_per_sample_v=m.u_total_variation_v / max(1, len(run) - 1),
            saturated_fraction=m.saturated_fraction,
            final_error_pct=m.final_error_pct if ok else None,
            window_mean_error_pct=float(np.mean(err)) if ok else None,
            window_max_error_pct=float(np.max(err)) if ok else None,
        ))
    linear = from_json(RateLimits, rate_limit_study(tuple(float(r) for r in SAMPLE_RATES_HZ)))
    return SampleRateStudy(rows=tuple(rows), window_s=WINDOW_S, linear=linear).to_dict()


def gamma_sweep_study(runs: dict[str, Run]) -> dict[str, Any]:
    """The ungated law over `GAMMA_SWEEP`: overshoot, final error, learning time.

    ``learning_time_constant_s`` is the closed form J^2 k1/(gamma phi_1): inside the
    boundary layer x1 = phi_1 (T_L - That)/(J k1) and dThat/dt = gamma x1/J.
    """
    rows = []
    for rel, run in sorted(runs.items(), key=lambda kv: -kv[1].controller.adaptive.gamma):
        m = compute_metrics(run)
        g, d = run.controller.adaptive, run.controller.dsc
        t, th, tq = run["t_s"], run["torque_hat_nm"], run["torque_nm"]
        before = t < 1.0
        rows.append(GammaSweepRow(
            run=rel,
            gamma=g.gamma,
            startup_overshoot_pct=m.segments[0].overshoot_pct,
            final_error_pct=m.final_error_pct,
            torque_hat_min_nm=float(np.min(th)),
            torque_hat_at_step_nm=float(th[before][-1]),
            time_to_5pct_s=_time_to_stay_within(t, th, tq, 1.0),
            learning_time_constant_s=(run.config.params.inertia_kg_m2 ** 2 * d.k1_rad_s2
                                      / (g.gamma * d.phi_1_rad_s)),
            peak_deviation_rad_s=m.segments[-1].peak_deviation_rad_s,
        ))
    return GammaSweepStudy(rows=tuple(rows), overshoot_limit_pct=10.0).to_dict()


def _time_to_stay_within(t: np.ndarray, est: np.ndarray, truth: np.ndarray, t0: float,
                         frac: float = 0.05) -> float | None:
    """Time after ``t0`` from which |est - truth| <= frac |truth| for good (None: never)."""
    sel = t >= t0
    return _none(settle_time(t[sel], np.abs(est[sel] - truth[sel]) <= frac * np.abs(truth[sel]), t0))


def _none(x: float) -> float | None:
    return None if math.isnan(x) else x


def torque_learning_study(runs: dict[str, Run]) -> dict[str, Any]:
    """How the in-loop torque estimates (adaptive law, KF-DSC) learn the torque step."""
    out = {}
    for ctrl in ("adaptive-dsc", "kf-dsc"):
        run = runs[f"torque-step/{ctrl}.mcap"]
        t, th, tq = run["t_s"], run["torque_hat_nm"], run["torque_nm"]
        out[ctrl] = dataclasses.asdict(TorqueLearning(
            final_torque_hat_nm=float(th[-1]),
            time_to_5pct_s=_time_to_stay_within(t, th, tq, 1.0),
            time_to_1pct_s=_time_to_stay_within(t, th, tq, 1.0, 0.01),
            torque_hat_before_step_nm=float(th[round(0.999 / run.config.settings.sample_time_s)]),
        ))
    return out
