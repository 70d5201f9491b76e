"""Where every run of the report came from, and the libraries' versions (``provenance.json``).

No section of its own: the page frame (`ehvs_analysis.report.writer`) states the model's
counters and the reproducibility from it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from .base import Runs, Study, StudyRun

__all__ = ["REPORT_LIBRARIES", "Provenance", "RunProvenance", "of"]

REPORT_LIBRARIES = ("numpy", "scipy", "numba", "control", "filterpy", "mcap", "protobuf",
                    "rerun-sdk", "matplotlib")
"""The libraries whose versions the report's provenance records."""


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


def compute(runs: Runs, done: Mapping[str, Any]) -> Provenance:
    """Each run's case, controller, seed, length, status, data hash and counters."""
    from ...io.provenance import library_versions

    rows = {}
    for rel in runs:
        r = runs[rel]
        rows[rel] = RunProvenance(
            scenario=r.scenario.name, controller=r.controller.name,
            seed=r.scenario.seed, samples=len(r), status=r.status,
            data_sha256=r.data_hash()[:16],
            counters=dict(sorted(r.counters.items())),
        )
    return Provenance(
        runs=rows,
        libraries=dict(library_versions(REPORT_LIBRARIES, python="minor",
                                        missing="not installed")),
        hash="SHA-256 of the channels' float64 bytes, names sorted (first 16 hex digits)",
    )


def of(studies: Sequence[Study]) -> Study:
    """The provenance study of ``studies``: every run file they ask for (the sweep's rows are
    its own record). It comes last in `STUDIES`, made from the studies before it."""
    def runs() -> list[StudyRun]:
        return list({e.relpath: e for s in studies for e in s.runs()
                     if isinstance(e, StudyRun)}.values())

    return Study(name="provenance", title="Provenance", product=Provenance, runs=runs,
                 compute=compute)
