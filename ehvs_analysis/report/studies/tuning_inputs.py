"""The tuning study's inputs, read: ``tuning.json`` (the multi-seed fronts) and
``tuning_assessments.json`` and ``tuning_recheck.json`` beside it (today's defaults and the
proposals; the fronts checked again with fresh seeds), as ``nox -s tune`` writes them."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ...controllers import ALL_CONTROLLERS
from ...errors import EhvsError

__all__ = ["ASSESSMENTS_NAME", "RECHECK_NAME", "families_of", "front_key", "outcomes_of", "read_assessments", "read_recheck",
           "read_tuning", "read_tuning_file"]

ASSESSMENTS_NAME = "tuning_assessments.json"
"""Beside tuning.json: today's defaults and the proposed front points, assessed."""
RECHECK_NAME = "tuning_recheck.json"
"""Beside tuning.json: each family's front checked again for cheap improvements, fresh seeds."""


def read_tuning(data_dir: str | Path) -> dict[str, Any]:
    """``data_dir/tuning.json``: `read_tuning_file`."""
    return read_tuning_file(Path(data_dir) / "tuning.json")


def read_tuning_file(path: str | Path) -> dict[str, Any]:
    """A tuning.json; `EhvsError` saying how to make it if it is missing or is not the
    multi-seed study's document."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
        fams = doc["families"]
        doc["verdicts"]["curves"], doc["budgets"]["tv_caps_v"]
        for e in fams.values():
            e["seeds"], e["convergence"]["seeds"], e["validation"]["front"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise EhvsError(f"{path} is missing or not a multi-seed tuning.json "
                        f"({type(exc).__name__}: {exc}); run the tuning study first: "
                        "nox -s tune") from None
    return doc


def read_assessments(data_dir: str | Path) -> dict[str, Any]:
    """``data_dir/tuning_assessments.json`` (written by ``nox -s tune`` beside tuning.json)."""
    path = Path(data_dir) / ASSESSMENTS_NAME
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise EhvsError(f"{path} is missing or unreadable ({type(exc).__name__}); run the "
                        "tuning study first: nox -s tune") from None


def read_recheck(data_dir: str | Path) -> dict[str, Any]:
    """``data_dir/tuning_recheck.json`` (written by ``nox -s tune`` beside tuning.json)."""
    path = Path(data_dir) / RECHECK_NAME
    try:
        doc = json.loads(path.read_text())
        for e in doc.values():
            e["rows"], e["front_of"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise EhvsError(f"{path} is missing or unreadable ({type(exc).__name__}); run the "
                        "tuning study's re-check: nox -s tune -- --recheck-only") from None
    return doc


def front_key(front: Sequence[Mapping[str, Any]]) -> str:
    """SHA-256 (16 hex digits) of a front's points (gains and objectives)."""
    import hashlib

    return hashlib.sha256(json.dumps(list(front), sort_keys=True).encode()).hexdigest()[:16]


def families_of(tuning: Mapping[str, Any]) -> list[str]:
    """The document's families in the package's controller order."""
    return [f for f in ALL_CONTROLLERS if f in tuning["families"]]


def outcomes_of(entry: Mapping[str, Any]) -> dict[str, int] | None:
    """A validation entry's outcome counts (``{OUTCOME: plants}``), beside its objectives or
    inside them; None where it has none."""
    out = entry.get("outcomes", entry.get("objectives", {}).get("outcomes"))
    return None if out is None else {k: int(v) for k, v in out.items()}
