"""ehvs-analysis: dynamic surface control of an electro-hydraulic velocity servo.

The user-facing names, by the way data flows:

- the model: `PlantParams`, `Scenario`, `SCENARIOS`;
- the controllers and their gains: `Dsc`, `AdaptiveDsc`, `Pid`, `KfDsc`, `DscGains`,
  `AdaptationGains`, `PidGains`, `KalmanNoise`;
- simulation: `simulate` -> `Run` (with its `RunConfig`, `SimSettings`);
- run files: `write_run`, `load_run`;
- analysis: `compute_metrics`, `linearize`, `stability_margins`, `tune_pid`;
- estimation: `estimate_torque`;
- errors: `EhvsError` (every error of the package) and `ParameterError`.

Everything else lives in its module (``ehvs_analysis.model.plant.plant_rhs``,
``ehvs_analysis.analysis.margins.Margins``, ...). The analysis, estimation and run-file
names are imported on first use: python-control and filterpy add about a second to
start-up, the MCAP and protobuf modules a tenth (a sweep's workers never need them).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from ._cpu import pin_kernels as _pin_kernels  # noqa: F401  (first: runs before numpy loads)
from .controllers import (
    AdaptationGains,
    AdaptiveDsc,
    Dsc,
    DscGains,
    KalmanNoise,
    KfDsc,
    Pid,
    PidGains,
)
from .errors import EhvsError, ParameterError
from .io.provenance import package_version as _package_version
from .model.params import PlantParams
from .model.scenarios import SCENARIOS, Scenario
from .run import Run, RunConfig, SimSettings
from .simulation import simulate

if TYPE_CHECKING:
    from .analysis.linearization import linearize
    from .analysis.margins import stability_margins
    from .analysis.metrics import compute_metrics
    from .analysis.pidtune import tune_pid
    from .estimation.estimate import estimate_torque
    from .io.runfile import load_run, write_run

__version__ = _package_version()
"""The installed version (package metadata)."""

_LAZY = {
    "compute_metrics": "analysis.metrics",
    "linearize": "analysis.linearization",
    "stability_margins": "analysis.margins",
    "tune_pid": "analysis.pidtune",
    "estimate_torque": "estimation.estimate",
    "load_run": "io.runfile",
    "write_run": "io.runfile",
}
"""Names imported on first use (PEP 562), by module."""

__all__ = [
    "SCENARIOS",
    "AdaptationGains",
    "AdaptiveDsc",
    "Dsc",
    "DscGains",
    "EhvsError",
    "KalmanNoise",
    "KfDsc",
    "ParameterError",
    "Pid",
    "PidGains",
    "PlantParams",
    "Run",
    "RunConfig",
    "Scenario",
    "SimSettings",
    "__version__",
    "compute_metrics",
    "estimate_torque",
    "linearize",
    "load_run",
    "simulate",
    "stability_margins",
    "tune_pid",
    "write_run",
]


def __getattr__(name: str):  # PEP 562 lazy attributes
    if name in _LAZY:
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
