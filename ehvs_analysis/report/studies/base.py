"""The study protocol: `Study`, the runs it asks for (`StudyRun`), how it gets them back
(`Runs`) and the page its section is written on (`Page`). See the package docstring."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from matplotlib.figure import Figure

from ...estimation.noise import SETTLE_BAND
from ...model.params import PlantParams
from ...model.scenarios import SCENARIOS, Scenario
from ...run import Run, RunConfig, SimSettings
from ...segments import settle_time

__all__ = ["REALISTIC_NOISE", "TORQUE_STEP_S", "TRACK_PCT", "Page", "RunEntry", "Runs",
           "Study", "StudyRun", "config", "noise_words", "none_if_nan", "time_to_stay_within"]

TRACK_PCT = 0.5
"""The report's tracking rule: a run tracks when its final |error| is below this share of the
reference (%); the claims, the gamma sweep, robustness and the sample rates judge by it."""

TORQUE_STEP_S = SCENARIOS["torque-step"].torque_steps[-1][0]
"""When the torque-step case's load steps (s): the studies on that case count from it."""

REALISTIC_NOISE = {"omega_noise_std_rad_s": 0.1, "pressure_noise_std_pa": 5e4}
"""Realistic measurement noise (omega 0.1 rad/s, p_L 50 kPa), as `Scenario` fields."""


def noise_words(omega_noise_std_rad_s: float, pressure_noise_std_pa: float) -> str:
    """Measurement noise (`Scenario` fields) as the prose writes it: ``omega sigma 0.1 rad/s,
    p_L sigma 50 kPa``."""
    return (f"omega sigma {omega_noise_std_rad_s:g} rad/s, "
            f"p_L sigma {pressure_noise_std_pa / 1e3:g} kPa")


class RunEntry(Protocol):
    """What a study asks the simulate stage for: where it lies under ``runs/``, how to
    write it there, how to read it back."""

    relpath: str

    def write(self, runs_dir: Path) -> Path: ...

    def load(self, runs_dir: Path) -> Any: ...


@dataclass(frozen=True)
class StudyRun:
    """One run of a study: where it is written under runs/, and what it is."""

    relpath: str
    config: RunConfig

    def path(self, runs_dir: Path) -> Path:
        """Absolute path of the run file."""
        return Path(runs_dir) / self.relpath

    def write(self, runs_dir: Path) -> Path:
        """Simulate the run and write its file; return the path."""
        from ...io.runfile import write_run
        from ...simulation import simulate

        return write_run(simulate(config=self.config), self.path(runs_dir))

    def load(self, runs_dir: Path) -> Run:
        """The run read back from its file."""
        from ...io.runfile import load_run

        return load_run(self.path(runs_dir))


class Runs(Mapping[str, Any]):
    """A study's runs read back from ``runs/`` by relative path, each loaded on first use
    (and once for every study: the cache is shared). ``dir`` is ``runs/``; ``data_dir`` is
    ``reports/data``, where a study's `Study.inputs` lie."""

    def __init__(self, entries: Iterable[RunEntry], runs_dir: Path, data_dir: Path,
                 cache: dict[str, Any] | None = None) -> None:
        self._entries = {e.relpath: e for e in entries}
        self.dir = Path(runs_dir)
        self.data_dir = Path(data_dir)
        self._cache = {} if cache is None else cache

    def __getitem__(self, relpath: str) -> Any:
        if relpath not in self._cache:
            self._cache[relpath] = self._entries[relpath].load(self.dir)
        return self._cache[relpath]

    def __iter__(self) -> Iterator[str]:
        return iter(self._entries)

    def __len__(self) -> int:
        return len(self._entries)

    def of(self, entries: Iterable[RunEntry]) -> Runs:
        """Other runs, from the same folders and cache."""
        return Runs(entries, self.dir, self.data_dir, self._cache)


def _no_runs() -> Sequence[RunEntry]:
    return ()


@dataclass(frozen=True, kw_only=True)
class Study:
    """One study of the report (the package docstring has the protocol).

    ``name`` is the stem of its ``reports/data/NAME.json``; ``product`` the frozen
    dataclass that file holds; ``runs()`` the runs the simulate stage writes for it;
    ``compute(runs, done)`` its product from its `Runs` and the products of the studies
    named in ``after`` (``done``, by name, as read back from their files); ``section(product,
    page)`` its markdown (None: no section of its own); ``inputs`` the data files it reads
    that another command writes (``nox -s tune``); ``files`` text files the analyze stage
    writes beside the JSON (name -> text).
    """

    name: str
    title: str
    product: type
    compute: Callable[[Runs, Mapping[str, Any]], Any]
    section: Callable[[Any, Page], str | None] | None = None
    runs: Callable[[], Sequence[RunEntry]] = _no_runs
    after: tuple[str, ...] = ()
    inputs: tuple[str, ...] = ()
    files: Mapping[str, str] = field(default_factory=dict)


@dataclass(frozen=True, kw_only=True)
class Page:
    """What a section is written with: the folders, every study's product by name (read
    back from ``reports/data``) and `figure`, which saves a figure under ``figures/``."""

    runs_dir: Path
    data_dir: Path
    out_dir: Path
    products: Mapping[str, Any]
    cache: dict[str, Any] = field(default_factory=dict)

    def figure(self, fig: Figure, name: str) -> str:
        """Save ``fig`` as ``figures/NAME`` (PNG); return that path, relative to the page."""
        from ..figures import save_png

        save_png(fig, self.out_dir / "figures" / name)
        return f"figures/{name}"

    def runs(self, entries: Iterable[RunEntry]) -> Runs:
        """Runs read back from ``runs/`` (shared cache)."""
        return Runs(entries, self.runs_dir, self.data_dir, self.cache)


def config(scenario: Scenario, controller: Any, params: PlantParams | None = None,
           settings: SimSettings | None = None) -> RunConfig:
    """A run's complete configuration (default plant and settings)."""
    return RunConfig(scenario=scenario, controller=controller,
                     params=params or PlantParams(), settings=settings or SimSettings())


def none_if_nan(x: float) -> float | None:
    """None for NaN (a time never reached), else ``x``."""
    return None if math.isnan(x) else x


def time_to_stay_within(t: np.ndarray, est: np.ndarray, truth: np.ndarray, t0: float,
                        frac: float = SETTLE_BAND) -> float | None:
    """Time after ``t0`` from which |est - truth| <= frac |truth| for good (None: never);
    ``frac`` defaults to the estimators' settle band (`ehvs_analysis.estimation.noise`), the
    studies' "time to 5 %"."""
    sel = t >= t0
    return none_if_nan(settle_time(t[sel], np.abs(est[sel] - truth[sel])
                                   <= frac * np.abs(truth[sel]), t0))

