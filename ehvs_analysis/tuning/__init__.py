"""Every controller family tuned by one multi-objective optimizer on the same objectives.

`evaluate` scores a family's gains on four objectives (tracking, disturbance rejection,
valve effort under noise, robustness over a fixed plant set; `objectives`), `tune` runs
NSGA-II over a family's bounds (`space.FAMILIES`) on an executor and returns its Pareto
front (`optimizer`). The report's tuning study, every family in turn into
``reports/data/tuning.json``, is the report application's (``ehvs_analysis.report.tune``).
"""

from .objectives import CONSTRAINTS, OBJECTIVES, Assessment, assess, evaluate, plant_set
from .optimizer import Front, FrontPoint, dominates, non_dominated, tune, write_tuning_json
from .space import FAMILIES, GainBound, family_space

__all__ = [
    "CONSTRAINTS",
    "FAMILIES",
    "OBJECTIVES",
    "Assessment",
    "Front",
    "FrontPoint",
    "GainBound",
    "assess",
    "dominates",
    "evaluate",
    "family_space",
    "non_dominated",
    "plant_set",
    "tune",
    "write_tuning_json",
]
