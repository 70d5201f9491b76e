"""ehvs: simulate, log, analyze and replay the electro-hydraulic velocity servo.

Every verb turns bad input into one line on stderr and exit status 2; no traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import warnings
from collections.abc import Sequence

from . import interrupt
from .analysis.metrics import compute_metrics, format_metrics_table
from .controllers import CONTROLLERS, PAPER_CONTROLLERS
from .errors import EhvsError
from .model.scenarios import SCENARIOS, resolve_scenario
from .overrides import apply_overrides
from .run import RunConfig
from .tables import format_number
from .tuning.space import FAMILIES

__all__ = ["main"]


class _Parser(argparse.ArgumentParser):
    """argparse that exits 2 with one line (not the usage block) on bad arguments."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


CONTROLLER_CHOICES = (*CONTROLLERS, "paper", "all")
"""``--controller`` of every verb: one controller, ``paper`` (the paper's pid, dsc and
adaptive-dsc) or ``all`` (every controller: those and kf-dsc)."""


def _controller_names(choice: str) -> list[str]:
    if choice == "paper":
        return list(PAPER_CONTROLLERS)
    return list(CONTROLLERS) if choice == "all" else [choice]


def _check_simulate_flags(args: argparse.Namespace) -> None:
    """Refuse flags that contradict each other, before anything runs."""
    from .overrides import check_distinct

    if args.no_write and args.out is not None:
        raise EhvsError(f"--no-write writes no file, so --out {args.out} has no effect; "
                        "give one of them")
    if args.out is None:
        args.out = "runs"
    check_distinct(args.set or [])


def _check_sections_apply(names: list[str], items: list[str]) -> None:
    """With several controllers, a gains section must apply to at least one of them."""
    import dataclasses

    from .overrides import RUN_SECTIONS, parse_override

    have = {f.name for n in names for f in dataclasses.fields(CONTROLLERS[n])}
    for item in items:
        section, _, _ = parse_override(item)
        if section not in RUN_SECTIONS and section not in have:
            raise EhvsError(
                f"--set {item!r}: none of {', '.join(names)} has a {section!r} section"
            )


def _write_runs(runs: list, args: argparse.Namespace) -> None:
    """Write each run to ``--out/SCENARIO/CONTROLLER.mcap`` and say where."""
    if args.no_write:
        return
    if not args.out:
        raise EhvsError("--out is empty; allowed: a folder (default runs) or --no-write")
    from .io.runfile import run_path, write_run

    for run in runs:
        path = write_run(run, run_path(args.out, run.scenario.name, run.controller.name))
        note = "" if run.status == "ok" else " (status=failed)"
        print(f"wrote {path}{note}", file=sys.stderr if args.json else sys.stdout)


def _print_metrics(runs: list, as_json: bool) -> None:
    metrics = [compute_metrics(r) for r in runs]
    if as_json:
        from .analysis.outcomes import metrics_outcome

        for run, m in zip(runs, metrics, strict=True):
            outcome, cause = metrics_outcome(run.status, m)
            print(json.dumps(m.to_dict() | {"outcome": outcome, "outcome_cause": cause},
                             sort_keys=True))
    else:
        print(format_metrics_table(metrics))


def _simulate_from_run(args: argparse.Namespace) -> int:
    """``simulate --from-run FILE``: rerun a stored configuration (plus any --set)."""
    from .io.runfile import load_run
    from .simulation import simulate

    if args.scenario is not None or args.controller is not None:
        raise EhvsError("--from-run takes scenario and controller from the file; "
                        "drop SCENARIO and --controller")
    source = load_run(args.from_run)
    config = apply_overrides(source.config, args.set or [])
    if args.set and not args.no_write and args.out:
        from pathlib import Path

        from .io.runfile import run_path

        target = run_path(args.out, config.scenario.name, config.controller.name)
        if Path(target).resolve() == Path(args.from_run).resolve():
            raise EhvsError(f"--from-run {args.from_run} with --set would overwrite its source; "
                            "allowed: --out another folder, or --no-write")
    if args.set:
        print(f"ehvs: note: --set changes the configuration stored in {args.from_run}: this is a "
              "new run, not a bit-for-bit reproduction of it", file=sys.stderr)
    live = _open_rerun_live(args, config.scenario.name, [config.controller.name])
    try:
        run = simulate(config=config)
        if live is not None:
            live.send(run)
        _print_metrics([run], args.json)
        _write_runs([run], args)
    except BaseException:
        if live is not None:
            live.close(complete=False)  # no partial .rrd; a viewer spawned for it stops
        raise
    _close_rerun_live(live, args)
    if run.status != "ok":
        print(f"ehvs: error: {run.name}: {run.failure}", file=sys.stderr)
        return 2
    if not args.set and run.data_hash() != source.metadata.get("data_sha256"):
        print(f"ehvs: warning: rerun of {args.from_run} differs from its stored channels",
              file=sys.stderr)
        return 1
    if not args.set:
        print(f"reproduced {args.from_run} bit for bit (sha256 {run.data_hash()[:16]}...)",
              file=sys.stderr if args.json else sys.stdout)
    return 0


def _open_rerun_live(args: argparse.Namespace, scenario: str, controllers: list[str]):
    """The Rerun stream of ``--rerun/--rerun-save/--rerun-connect``, or None without them."""
    if not (args.rerun or args.rerun_save is not None or args.rerun_connect is not None):
        return None
    from .viewer import LiveView, entity_prefix

    live = LiveView([entity_prefix(scenario, c) for c in controllers], spawn=args.rerun,
                    save=args.rerun_save, connect=args.rerun_connect,
                    recording_name=f"simulate {scenario}: {', '.join(controllers)}")
    _say_if_reused(live.viewer)
    return live


def _say_if_reused(viewer) -> None:
    """One line on stderr when --rerun/--spawn found a viewer listening instead of starting one."""
    if viewer is not None and viewer.reused:
        print(f"ehvs: a Rerun viewer already listens at {viewer.grpc_url}: sending there "
              "(not starting one)", file=sys.stderr)


def _close_rerun_live(live, args: argparse.Namespace) -> None:
    if live is None:
        return
    saved = live.close()
    out = sys.stderr if args.json else sys.stdout
    if live.viewer is not None or args.rerun_connect:
        print(f"sent to the Rerun viewer at {args.rerun_connect or live.viewer.grpc_url}", file=out)
    if saved is not None:
        print(f"wrote {saved} (open it with: rerun {saved})", file=out)


def _cmd_replay(args: argparse.Namespace) -> int:
    from .viewer import replay, serve_until_interrupted

    result = replay(args.files, save=args.save, spawn=args.spawn, serve=args.serve,
                    host=args.host, port=args.port, web_port=args.web_port)
    names = ", ".join(r.prefix.strip("/") for r in result.runs)  # a sweep's row: .../sample-N
    print(f"replayed {names} in {result.elapsed_s:.2f} s")
    if result.saved is not None:
        print(f"wrote {result.saved} (open it with: rerun {result.saved})")
    if args.spawn:
        _say_if_reused(result.viewer)
        print(f"sent to the Rerun viewer at {result.viewer.grpc_url}")
    if args.serve:
        print(f"serving until Ctrl-C: web viewer {result.viewer.web_url} ; "
              f"native viewer: rerun {result.viewer.grpc_url}", flush=True)
        return serve_until_interrupted(result.viewer)
    return 0


def _cmd_simulate(args: argparse.Namespace) -> int:
    _check_simulate_flags(args)
    if args.from_run is not None:
        return _simulate_from_run(args)
    if args.scenario is None:
        raise EhvsError(f"simulate needs a SCENARIO ({', '.join(SCENARIOS)}) or --from-run FILE.mcap")
    names = _controller_names(args.controller or "paper")
    scenario = resolve_scenario(args.scenario)
    if len(names) > 1:
        _check_sections_apply(names, args.set or [])
    failed = []
    results = []
    # Every configuration validated before the first run starts.
    configs = [apply_overrides(RunConfig(scenario=scenario, controller=CONTROLLERS[name]()),
                               args.set or [], skip_missing_sections=len(names) > 1)
               for name in names]
    live = _open_rerun_live(args, scenario.name, names)
    try:
        from .simulation import simulate

        for config in configs:
            run = simulate(config=config)
            results.append(run)
            if live is not None:
                live.send(run)
            if run.status != "ok":
                failed.append(f"{run.name}: {run.failure}")
        _print_metrics(results, args.json)
        _write_runs(results, args)
    except BaseException:
        if live is not None:
            live.close(complete=False)  # no partial .rrd; a viewer spawned for it stops
        raise
    _close_rerun_live(live, args)
    if failed:
        print(f"ehvs: error: {'; '.join(failed)}", file=sys.stderr)
        return 2
    return 0


def _cmd_runs(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .io.runfile import format_run_table, list_runs, run_info_dict

    infos = list_runs(args.dir)
    base = Path(args.dir) if Path(args.dir).is_dir() else None
    if args.json:
        for info in infos:
            print(json.dumps(run_info_dict(info, base), sort_keys=True))
        return 0
    if not infos:
        print(f"no run files under {args.dir}")
        return 0
    print(format_run_table(infos, relative_to=base))
    return 0


def _cmd_metrics(args: argparse.Namespace) -> int:
    from .io.runfile import load_run

    runs = []
    for path in args.files:
        run = load_run(path, recover=args.recover)
        if "recovery_warning" in run.metadata:
            print(f"ehvs: warning: {run.metadata['recovery_warning']}", file=sys.stderr)
        runs.append(run)
    _print_metrics(runs, args.json)
    return 0


def _cmd_estimate(args: argparse.Namespace) -> int:
    from .estimation.compare import compare_estimates, format_comparison_table
    from .estimation.estimate import estimate_torque
    from .estimation.files import estimates_path, write_estimates
    from .estimation.noise import FILTERS
    from .io.runfile import load_run

    run = load_run(args.file)
    names = list(FILTERS) if args.filter == "all" else [args.filter]
    estimates = {name: estimate_torque(run, name) for name in names}
    comparison = compare_estimates(run, estimates)
    if args.json:
        print(json.dumps(comparison.to_dict(), sort_keys=True))
    else:
        print(format_comparison_table(comparison))
    if not args.no_write:
        path = write_estimates(estimates, estimates_path(args.file), source=str(args.file),
                               source_sha256=run.data_hash())
        print(f"wrote {path}", file=sys.stderr if args.json else sys.stdout)
    return 0


def _margins_row(name: str, m, open_loop_unstable: int | None = None) -> str:
    return (f"{name:<30}{format_number(m.gain_margin_db):>9}"
            f"{format_number(m.phase_crossover_rad_s):>11}{format_number(m.phase_margin_deg):>9}"
            f"{format_number(m.crossover_rad_s):>10}{format_number(m.delay_margin_s * 1e3):>10}"
            f"{format_number(m.disk_margin.alpha):>8}"
            f"{'yes' if m.closed_loop_stable else 'NO':>8}"
            f"{'' if open_loop_unstable is None else open_loop_unstable:>9}")


# "OL unst": the loop's poles outside the unit circle with this break point cut open. A
# loop stable when closed yet unstable open has negative gain or phase margins that are
# not a fault (Nyquist: the plot must encircle -1 that many times).
_MARGINS_HEAD = (f"{'loop':<30}{'GM dB':>9}{'w180 r/s':>11}{'PM deg':>9}{'wc r/s':>10}"
                 f"{'DM ms':>10}{'disk a':>8}{'stable':>8}{'OL unst':>9}")


def _cmd_margins(args: argparse.Namespace) -> int:
    from .analysis.break_points import break_point_margins
    from .analysis.linearization import linearize_controller

    names = _controller_names(args.controller)
    rows = []
    for name in names:
        lin = linearize_controller(name, args.speed, args.torque)
        rows.append((name, lin, break_point_margins(name, args.speed, args.torque)))
    if args.json:
        for name, lin, bp in rows:
            print(json.dumps({"controller": name, "omega_rad_s": args.speed,
                              "torque_nm": args.torque, "reference_rad_s": lin.reference_rad_s,
                              "margins": bp.margins["plant-input"].to_dict(), **bp.to_dict()},
                             sort_keys=True))
        return 0
    print(f"{args.speed:g} rad/s, {args.torque:g} N m, 10 kHz digital loop (exact zero-order "
          "hold); each loop cut at one break point, the others closed")
    print(_MARGINS_HEAD)
    print("-" * len(_MARGINS_HEAD))
    for name, _, bp in rows:
        for point, m in bp.margins.items():
            mark = " <- worst" if point == bp.worst else ""
            print(_margins_row(f"{name} @ {point}", m, bp.open_loop_unstable_poles[point]) + mark)
        if bp.multiloop is not None:
            ml = bp.multiloop
            print(f"{name} @ both sensors at once: multi-loop disk margin alpha = {ml.alpha:.4g} "
                  f"(+-{ml.gain_margin_db:.3g} dB, +-{ml.phase_margin_deg:.3g} deg; conservative "
                  f"singular-value bound {ml.alpha_singular_value_bound:.4g})")
    return 0


def _open_loop_unstable(loop) -> int:
    """Poles of a discrete loop outside the unit circle (as `break_point_margins` counts)."""
    import numpy as np

    return int(np.sum(np.abs(np.linalg.eigvals(loop.A)) > 1.0 + 1e-9))


def _cmd_tune_pid(args: argparse.Namespace) -> int:
    from .analysis.linearization import linearize
    from .analysis.margins import stability_margins
    from .analysis.pidtune import PhaseMarginNotMetWarning, pid_loop, tune_pid

    plant = linearize(args.speed, args.torque, sample_time_s=1e-4)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", PhaseMarginNotMetWarning)
        gains = tune_pid(plant, form=args.form, phase_margin_deg=args.phase_margin,
                         crossover_rad_s=args.crossover)
    for w in caught:  # the target was out of reach: the best design, said on stderr
        if issubclass(w.category, PhaseMarginNotMetWarning):
            print(f"warning: {w.message}", file=sys.stderr)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    m = stability_margins(pid_loop(plant, gains))
    out = {"form": args.form, "kp": gains.kp, "ki": gains.ki, "kd": gains.kd,
           "tf_s": gains.tf_s if gains.kd > 0 else None, "margins": m.to_dict()}
    if args.json:
        print(json.dumps(out, sort_keys=True))
        return 0
    print(f"{args.form} at {args.speed:g} rad/s, {args.torque:g} N m, 10 kHz "
          f"(target phase margin {args.phase_margin:g} deg)")
    print(f"  kp = {gains.kp:.6g} V/(rad/s)   ki = {gains.ki:.6g} V/rad   kd = {gains.kd:.6g} "
          f"V s^2/rad" + (f"   tf_s = {gains.tf_s:.6g} s" if gains.kd > 0 else ""))
    print(f"  use: --set pid.kp={gains.kp:.4g} --set pid.ki={gains.ki:.4g}"
          + (f" --set pid.kd={gains.kd:.4g} --set pid.tf_s={gains.tf_s:.4g}" if gains.kd > 0 else ""))
    print(_MARGINS_HEAD)
    print("-" * len(_MARGINS_HEAD))
    print(_margins_row("pid (tuned)", m, _open_loop_unstable(pid_loop(plant, gains))))
    return 0


def _cmd_tune(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .errors import ExecutorError, OutputError
    from .io.atomic import check_output_file
    from .progress import Progress
    from .sweep.executors import open_executor
    from .tuning.optimizer import check_checkpoint, check_settings, tune, write_tuning_json

    check_settings(args.family, args.generations, args.population, args.seed)
    # Every path refused before the first evaluation, not after the last one.
    out = check_output_file(args.out or f"runs/tuning/{args.family}-front.json", "--out")
    checkpoint = Path(args.checkpoint) if args.checkpoint else out.with_name(
        f"{out.stem}.checkpoint.json")
    if args.fresh:
        check_output_file(checkpoint, "--checkpoint").unlink(missing_ok=True)
    check_checkpoint(checkpoint, args.family, args.population, args.seed)
    if args.scheduler is None:
        from .sweep.engine import warm_up
        from .sweep.executors import warmed

        warmed(warm_up)  # before the fork: the local workers inherit the compiled engine
    try:
        with open_executor(args.workers, args.scheduler) as ex:
            with Progress(args.generations * args.population, sys.stderr, f"tune {args.family}",
                          "eval", where=ex.description) as bar:
                front = tune(args.family, generations=args.generations,
                             population=args.population, seed=args.seed, executor=ex,
                             checkpoint=checkpoint, progress=bar.update)
    except KeyboardInterrupt as exc:  # interrupt.Interrupted for SIGINT, SIGTERM, SIGHUP
        name = exc.signal_name if isinstance(exc, interrupt.Interrupted) else "SIGINT"
        print(f"ehvs: tune stopped by {name}; {checkpoint} keeps every finished generation: "
              "the same command continues", file=sys.stderr)
        return interrupt.exit_status(exc)
    except (ExecutorError, OutputError) as exc:  # a lost scheduler, a full disk
        kept = (f"{checkpoint} keeps every finished generation: the same command continues"
                if checkpoint.exists() else "no generation was finished")
        raise type(exc)(f"{exc}; {kept}") from None
    write_tuning_json(out, {args.family: front})
    print(f"{args.family}: {len(front.points)} front points from {front.evaluations} evaluations "
          f"({front.feasible_evaluations} feasible, {front.replayed_generations} generations "
          f"replayed from {checkpoint}) on {ex.description}; wrote {out}")
    return 0


_NUMBER = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?")
MOSTLY_NOT_OK_STATUS = 3
"""Exit status of ``ehvs sweep`` when more than half of its rows are invalid or failed."""


def _sweep_health(written) -> str | None:
    """The warning line of a sweep whose rows are mostly not ok (counts by reason), or None."""
    bad = written.rows - written.statuses.get("ok", 0)
    if 2 * bad <= written.rows:
        return None
    reasons: dict[str, int] = {}
    for (status, failure), n in written.reasons.items():
        # The reason without its numbers: "sim.sample_time_s = 2.3e-05 ..." of every row alike.
        key = f"{status}: {_NUMBER.sub('#', failure)}"
        reasons[key] = reasons.get(key, 0) + n
    top = sorted(reasons.items(), key=lambda kv: (-kv[1], kv[0]))
    text = "; ".join(f"{n} {why}" for why, n in top[:3])
    more = f"; {len(top) - 3} other reasons" if len(top) > 3 else ""
    return (f"ehvs: warning: {bad} of {written.rows} rows are not ok ({text}{more}); "
            f"the rows are written; exit status {MOSTLY_NOT_OK_STATUS}")


def _cmd_sweep(args: argparse.Namespace) -> int:
    """``ehvs sweep SPEC.toml --out DIR``: run or continue a sweep; SIGINT/SIGTERM stop it
    cleanly (`interrupt`: the blocks in flight are dropped, the committed ones stay)."""
    from .sweep.runner import run_sweep
    from .sweep.spec import load_spec
    from .sweep.worst import check_worst, write_worst

    check_worst(args.worst)
    spec = load_spec(args.spec)
    committed = [0, spec.runs]

    def on_commit(done: int, total: int) -> None:
        committed[:] = [done, total]

    try:
        result = run_sweep(spec, args.out, workers=args.workers, scheduler=args.scheduler,
                           force=args.force, progress=sys.stderr, on_commit=on_commit)
    except KeyboardInterrupt as exc:
        status = interrupt.exit_status(exc)
        name = exc.signal_name if isinstance(exc, interrupt.Interrupted) else "SIGINT"
        print(f"ehvs: sweep stopped by {name}: {committed[0]} of {committed[1]} runs committed "
              f"in {args.out}; the same command continues", file=sys.stderr)
        return status
    w = result.written
    counts = ", ".join(f"{w.statuses.get(k, 0)} {k}" for k in ("ok", "failed", "invalid")
                       if w.statuses.get(k) or k == "ok")
    if result.ran:
        print(f"wrote {result.path}: {result.runs} rows ({counts}); {result.ran} runs in "
              f"{result.elapsed_s:.1f} s ({result.ran / max(result.elapsed_s, 1e-9):.0f} runs/s) "
              f"on {result.where}")
    else:
        print(f"{result.path} is complete: {result.runs} rows ({counts})")
    if args.worst:
        from pathlib import Path

        for path in write_worst(spec, result.table, args.worst, Path(args.out) / "worst",
                                progress=sys.stderr):
            print(f"wrote {path}")
    warning = _sweep_health(w)
    if warning is not None:
        print(warning, file=sys.stderr)
        return MOSTLY_NOT_OK_STATUS
    return 0


def _build_parser() -> argparse.ArgumentParser:
    from importlib import metadata

    parser = _Parser(prog="ehvs", description=__doc__.splitlines()[0])
    try:
        version = metadata.version("ehvs-analysis")
    except metadata.PackageNotFoundError:  # run from a source tree that is not installed
        from . import __version__ as version
    parser.add_argument("--version", action="version", version=f"ehvs {version}")
    sub = parser.add_subparsers(dest="verb", required=True, parser_class=_Parser)
    _simulate_arguments(sub.add_parser(
        "simulate", help="simulate a paper case and print its metrics"))
    _replay_arguments(sub.add_parser(
        "replay", help="show run files in Rerun, overlaid, with the ready layout"))
    _runs_arguments(sub.add_parser(
        "runs", help="list the run files in a folder (from their summaries)"))
    _metrics_arguments(sub.add_parser(
        "metrics", help="compute the metrics of run files"))
    _estimate_arguments(sub.add_parser(
        "estimate", help="estimate the load torque of a run file (Kalman filters) "
                         "and compare with the truth and the adaptive law"))
    _margins_arguments(sub.add_parser(
        "margins", help="gain, phase, delay and disk margins of each digital loop"))
    _tune_pid_arguments(sub.add_parser(
        "tune-pid", help="tune the PID at an operating point for a phase margin"))
    _tune_arguments(sub.add_parser(
        "tune", help="NSGA-II over a controller family's gains: its Pareto front "
                     "on four objectives (tracking, torque dip, effort, robustness)"))
    _sweep_arguments(sub.add_parser(
        "sweep", help="run a spec's plants x controllers in compiled blocks into "
                      "DIR/results.parquet (resumable)"))
    return parser


def _simulate_arguments(p: argparse.ArgumentParser) -> None:
    """The `simulate` verb's arguments."""
    p.add_argument("scenario", nargs="?", help=f"one of: {', '.join(SCENARIOS)} (or --from-run)")
    p.add_argument("--controller", default=None, choices=CONTROLLER_CHOICES,
                   help="controller to run: one, paper (the default: the paper's pid, dsc, "
                        "adaptive-dsc) or all (every controller, kf-dsc too)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="write each run to DIR/SCENARIO/CONTROLLER.mcap (default: runs)")
    p.add_argument("--no-write", action="store_true", help="print metrics only, write no file")
    p.add_argument("--from-run", metavar="FILE.mcap",
                   help="rerun the configuration stored in a run file (bit for bit)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a field: scenario.*, plant.*, sim.*, dsc.*, adaptive.*, pid.*, kalman.*, model.*")
    p.add_argument("--json", action="store_true", help="one JSON object of metrics per run")
    p.add_argument("--rerun", action="store_true",
                   help="stream each run to a Rerun viewer on 127.0.0.1:9876 (spawned unless running)")
    p.add_argument("--rerun-save", metavar="FILE.rrd", help="write the runs to a Rerun recording")
    p.add_argument("--rerun-connect", metavar="URL",
                   help="stream to a running Rerun viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    p.set_defaults(func=_cmd_simulate)


def _replay_arguments(p: argparse.ArgumentParser) -> None:
    """The `replay` verb's arguments."""
    p.add_argument("files", nargs="+", metavar="FILE.mcap",
                   help="run files; FILE.estimates.mcap beside one adds its torque estimates")
    p.add_argument("--save", metavar="OUT.rrd",
                   help="write a Rerun recording (the default without --spawn/--serve: "
                        "beside the first file, e.g. runs/torque-step/pid+dsc.rrd)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--spawn", action="store_true",
                   help="stream to a native Rerun viewer on --host:--port (started unless running)")
    g.add_argument("--serve", action="store_true",
                   help="host a gRPC server and web viewer on --host until Ctrl-C")
    p.add_argument("--host", default="127.0.0.1",
                   help="bind address of a viewer or server started (default 127.0.0.1: this "
                        "machine only; 0.0.0.0 exposes it to the network)")
    p.add_argument("--port", type=int, default=9876, help="gRPC port (default 9876)")
    p.add_argument("--web-port", type=int, default=9090,
                   help="web viewer HTTP port with --serve (default 9090)")
    p.set_defaults(func=_cmd_replay)


def _runs_arguments(p: argparse.ArgumentParser) -> None:
    """The `runs` verb's arguments."""
    p.add_argument("dir", nargs="?", default="runs",
                   help="folder to search (default: runs), or one run file")
    p.add_argument("--json", action="store_true", help="one JSON object per run file")
    p.set_defaults(func=_cmd_runs)


def _metrics_arguments(p: argparse.ArgumentParser) -> None:
    """The `metrics` verb's arguments."""
    p.add_argument("files", nargs="+", metavar="FILE.mcap")
    p.add_argument("--json", action="store_true", help="one JSON object of metrics per run")
    p.add_argument("--recover", action="store_true",
                   help="read what a truncated file holds instead of failing")
    p.set_defaults(func=_cmd_metrics)


def _estimate_arguments(p: argparse.ArgumentParser) -> None:
    """The `estimate` verb's arguments."""
    p.add_argument("file", metavar="FILE.mcap", help="a run file")
    p.add_argument("--filter", default="all", choices=["kf", "ekf", "ukf", "all"],
                   help="reduced linear KF, EKF or UKF on the full servo model (default: all)")
    p.add_argument("--json", action="store_true", help="the comparison as one JSON object")
    p.add_argument("--no-write", action="store_true",
                   help="do not write the traces to FILE.estimates.mcap")
    p.set_defaults(func=_cmd_estimate)


def _margins_arguments(p: argparse.ArgumentParser) -> None:
    """The `margins` verb's arguments."""
    p.add_argument("--controller", default="all", choices=CONTROLLER_CHOICES,
                   help="loop to analyse: one, paper (pid, dsc, adaptive-dsc) or all (the "
                        "default: every controller, kf-dsc too)")
    p.add_argument("--speed", type=float, default=40.0, metavar="RAD_S",
                   help="operating speed (default 40 rad/s)")
    p.add_argument("--torque", type=float, default=-0.7, metavar="NM",
                   help="operating external torque (default -0.7 N m)")
    p.add_argument("--json", action="store_true", help="one JSON object per loop")
    p.set_defaults(func=_cmd_margins)


def _tune_pid_arguments(p: argparse.ArgumentParser) -> None:
    """The `tune-pid` verb's arguments."""
    p.add_argument("--phase-margin", type=float, default=60.0, metavar="DEG",
                   help="target phase margin (default 60 deg)")
    p.add_argument("--form", default="PI", choices=["PI", "PID"], help="structure (default PI)")
    p.add_argument("--crossover", type=float, default=None, metavar="RAD_S",
                   help="gain crossover; default: the one maximizing ki (see pidtune)")
    p.add_argument("--speed", type=float, default=40.0, metavar="RAD_S",
                   help="operating speed (default 40 rad/s)")
    p.add_argument("--torque", type=float, default=-0.7, metavar="NM",
                   help="operating external torque (default -0.7 N m)")
    p.add_argument("--json", action="store_true", help="gains and margins as one JSON object")
    p.set_defaults(func=_cmd_tune_pid)


def _tune_arguments(p: argparse.ArgumentParser) -> None:
    """The `tune` verb's arguments."""
    p.add_argument("family", choices=list(FAMILIES),
                   help="controller family whose gains are tuned (bounds: ehvs_analysis.tuning)")
    p.add_argument("--generations", type=int, default=25, metavar="N",
                   help="generations, the initial one included (default 25, as the report)")
    p.add_argument("--population", type=int, default=32, metavar="N",
                   help="individuals per generation (default 32, as the report)")
    p.add_argument("--seed", type=int, default=14, help="optimizer seed (default 14)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="local worker processes (default: every core), or with --scheduler "
                        "the most evaluations in flight")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="tcp://HOST:PORT of a dask.distributed scheduler to evaluate on")
    p.add_argument("--out", default=None, metavar="FILE.json",
                   help="where the front goes, in tuning.json's shape (default "
                        "runs/tuning/FAMILY-front.json)")
    p.add_argument("--checkpoint", default=None, metavar="FILE.json",
                   help="evaluations so far, replayed to resume (default: OUT's name with "
                        ".checkpoint.json)")
    p.add_argument("--fresh", action="store_true", help="discard the checkpoint and start afresh")
    p.set_defaults(func=_cmd_tune)


def _sweep_arguments(p: argparse.ArgumentParser) -> None:
    """The `sweep` verb's arguments."""
    p.add_argument("spec", metavar="SPEC.toml", help="the sweep specification (see README: Sweeps)")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="the sweep's folder: results.parquet, committed blocks, worst/")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="local processes (default: all cores), or with --scheduler the most "
                        "blocks in flight")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run the blocks on a dask.distributed cluster at tcp://HOST:PORT")
    p.add_argument("--worst", type=int, default=0, metavar="K",
                   help="re-simulate the K worst rows per controller into DIR/worst/ (MCAP)")
    p.add_argument("--force", action="store_true",
                   help="replace another spec's sweep in DIR")
    p.set_defaults(func=_cmd_sweep)


_NUMERIC_OPTIONS = ("--speed", "--torque", "--phase-margin", "--crossover")
_NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)(e[-+]?\d+)?$|^-inf$", re.IGNORECASE)


def _join_negative_numbers(argv: Sequence[str]) -> list[str]:
    """``--torque -1e3`` as ``--torque=-1e3``: argparse takes ``-1e3`` for an option."""
    out: list[str] = []
    for arg in argv:
        if out and out[-1] in _NUMERIC_OPTIONS and _NEGATIVE_NUMBER.match(arg):
            out[-1] = f"{out[-1]}={arg}"
        else:
            out.append(arg)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ehvs`` console script; returns the exit status."""
    # The Rerun SDK logs its failures to stderr itself (coloured, several lines); the CLI
    # reports each as its one line. RUST_LOG set by the user still wins.
    os.environ.setdefault("RUST_LOG", "off")
    parser = _build_parser()
    args = parser.parse_args(_join_negative_numbers(sys.argv[1:] if argv is None else argv))
    # SIGINT, SIGTERM and SIGHUP unwind like Ctrl-C: temporaries removed, the Rerun
    # processes ehvs started stopped, exit 128 + the signal's number (see interrupt).
    with interrupt.handling():
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    try:
        return int(args.func(args))
    except EhvsError as exc:
        print(f"ehvs: error: {exc}", file=sys.stderr)
        return 2
    except interrupt.Interrupted as exc:
        return exc.report()
    except KeyboardInterrupt:
        print("ehvs: interrupted by SIGINT; stopped, no partial file or process left",
              file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader of stdout went away (e.g. `| head`): stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except MemoryError:
        print("ehvs: error: out of memory; allowed: fewer samples (scenario.duration_s / "
              "sim.sample_time_s) or a machine with more memory", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
