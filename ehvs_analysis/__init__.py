"""ehvs-analysis: dynamic surface control of an electro-hydraulic velocity servo.

Model (``PlantParams``, ``plant_rhs``, ``equilibrium``), scenarios (``SCENARIOS``),
controllers (``Dsc``, ``AdaptiveDsc``, ``Pid``, ``KfDsc``), simulation
(``simulate`` -> ``Run``) and metrics (``compute_metrics``).
"""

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
from .errors import DivergenceError, EhvsError, ParameterError, RunFileError
from .params import PlantParams
from .plant import Equilibrium, equilibrium, plant_jacobian, plant_rhs
from .run import CHANNELS, Run, RunConfig, SimSettings
from .runfile import load_run, write_run
from .scenarios import SCENARIOS, Scenario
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
