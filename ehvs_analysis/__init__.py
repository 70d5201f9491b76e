"""ehvs-analysis: dynamic surface control of an electro-hydraulic velocity servo.

Model (``PlantParams``, ``plant_rhs``, ``equilibrium``), scenarios (``SCENARIOS``),
controllers (``Dsc``, ``AdaptiveDsc``, ``Pid``, ``KfDsc``), simulation
(``simulate`` -> ``Run``) and metrics (``compute_metrics``).
"""

from . import _jit  # noqa: F401  - first: numba's cache stamped with all compiled sources
from .controllers import (
    CONTROLLERS,
    AdaptationGains,
    AdaptiveDsc,
    Controller,
    Dsc,
    DscGains,
    KalmanGains,
    KfDsc,
    Pid,
    PidGains,
)
from .errors import (
    DivergenceError,
    EhvsError,
    ParameterError,
    RunFileError,
)
from .io.runfile import load_run, write_run
from .model.params import PlantParams
from .model.plant import (
    Equilibrium,
    equilibrium,
    plant_jacobian,
    plant_rhs,
)
from .model.scenarios import SCENARIOS, Scenario
from .run import (
    CHANNELS,
    Run,
    RunConfig,
    SimSettings,
)
from .simulation import simulate

__version__ = "0.1.0"

__all__ = [
    "CHANNELS",
    "CONTROLLERS",
    "SCENARIOS",
    "AdaptationGains",
    "AdaptiveDsc",
    "Controller",
    "DivergenceError",
    "Dsc",
    "DscGains",
    "EhvsError",
    "Equilibrium",
    "KalmanGains",
    "KfDsc",
    "ParameterError",
    "Pid",
    "PidGains",
    "PlantParams",
    "Run",
    "RunConfig",
    "RunFileError",
    "Scenario",
    "SimSettings",
    "__version__",
    "equilibrium",
    "load_run",
    "plant_jacobian",
    "plant_rhs",
    "simulate",
    "write_run",
]

# Linear analysis, loaded on first use (PEP 562): it imports python-control, which
# would otherwise add about a second to every `import ehvs_analysis` and CLI call.
_LAZY = {
    "linearize": "analysis.linearization",
    "loop_transfer": "analysis.linearization",
    "Margins": "analysis.margins",
    "stability_margins": "analysis.margins",
    "tune_pid": "analysis.pidtune",
    "estimate_torque": "estimation",
    "TorqueEstimate": "estimation",
    "TorqueKalmanFilter": "estimation",
    "ServoKalmanFilter": "estimation",
    "FilterNoiseModel": "estimation",
    "compute_metrics": "analysis.metrics",
}
"""Names imported on first use: python-control and filterpy add about 1 s to start-up."""
__all__ += list(_LAZY)


def __getattr__(name: str):  # PEP 562 lazy attributes
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
