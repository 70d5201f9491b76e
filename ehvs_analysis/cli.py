"""The ``ehvs`` command line.

Every verb turns bad input into one line on stderr and exit status 2; no traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from .controllers import CONTROLLERS, PAPER_CONTROLLERS
from .errors import EhvsError
from .metrics import compute_metrics, format_metrics_table
from .overrides import apply_overrides
from .run import RunConfig
from .scenarios import SCENARIOS, resolve_scenario

__all__ = ["main"]


class _Parser(argparse.ArgumentParser):
    """argparse that exits 2 with one line (not the usage block) on bad arguments."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def _controller_names(choice: str) -> list[str]:
    return list(PAPER_CONTROLLERS) if choice == "all" else [choice]


def _check_sections_apply(names: list[str], items: list[str]) -> None:
    """With several controllers, a gains section must apply to at least one of them."""
    import dataclasses

    from .overrides import parse_override

    have = {f.name for n in names for f in dataclasses.fields(CONTROLLERS[n])}
    for item in items:
        section, _, _ = parse_override(item)
        if section not in {"scenario", "plant", "sim"} and section not in have:
            raise EhvsError(
                f"--set {item!r}: none of {', '.join(names)} has a {section!r} section"
            )


def _cmd_simulate(args: argparse.Namespace) -> int:
    names = _controller_names(args.controller)
    scenario = resolve_scenario(args.scenario)
    if len(names) > 1:
        _check_sections_apply(names, args.set or [])
    failed = []
    results = []
    for name in names:
        config = RunConfig(scenario=scenario, controller=CONTROLLERS[name]())
        config = apply_overrides(config, args.set or [], skip_missing_sections=len(names) > 1)
        from .simulation import simulate

        run = simulate(config=config)
        results.append(run)
        if run.status != "ok":
            failed.append(f"{run.name}: {run.failure}")
    metrics = [compute_metrics(r) for r in results]
    if args.json:
        for m in metrics:
            print(json.dumps(m.to_dict(), sort_keys=True))
    else:
        print(format_metrics_table(metrics))
    if failed:
        print(f"ehvs: error: {'; '.join(failed)}", file=sys.stderr)
        return 2
    return 0


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="ehvs", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="verb", required=True, parser_class=_Parser)

    p = sub.add_parser("simulate", help="simulate a paper case and print its metrics")
    p.add_argument("scenario", help=f"one of: {', '.join(SCENARIOS)}")
    p.add_argument("--controller", default="all", choices=[*CONTROLLERS, "all"],
                   help="controller to run (all = the paper's pid, dsc, adaptive-dsc)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a field: scenario.*, plant.*, sim.*, dsc.*, adaptive.*, pid.*, kalman.*, model.*")
    p.add_argument("--json", action="store_true", help="one JSON object of metrics per run")
    p.set_defaults(func=_cmd_simulate)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ehvs`` console script; returns the exit status."""
    parser = _build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except EhvsError as exc:
        print(f"ehvs: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ehvs: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
