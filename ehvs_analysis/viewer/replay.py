"""Replay of logged runs in Rerun: run files (and their estimates files) read back,
given a prefix, label and colour each, and sent overlaid with the ready layout to a
``.rrd`` file, a native viewer or a web-viewer server (`replay`).
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import EhvsError
from ..run import Run
from .naming import RunIdentity, family_colors, identify, nominal_config, runs_markdown
from .processes import (
    DEFAULT_GRPC_PORT,
    DEFAULT_HOST,
    DEFAULT_WEB_PORT,
    RerunProcess,
    check_host,
    check_port,
    spawn_viewer,
    start_server,
)
from .recording import (
    CONTROLLER_COLORS,
    EXTRA_COLORS,
    RecordingSinks,
    check_save_path,
    data_ranges,
    entity_path,
    open_recording,
    send_layout,
    send_properties,
    send_run,
)
from .recording import Color as Color

__all__ = ["Replay", "ReplayRun", "default_save_path", "replay", "replay_runs"]


@dataclass
class ReplayRun:
    """A logged run prepared for replay: where it goes and how the legend names it."""

    source: Path | None
    """The run file (None: the nominal run simulated to overlay a sweep's rows on)."""
    run: Run
    estimates: dict[str, Any]
    prefix: str
    label: str
    color: Color
    identity: RunIdentity | None = None
    """What names it: controller, sweep sample, parameters varied from the nominal."""
    short_label: str = ""
    """``label`` without the varied parameters (``pid #12``): names its detail and estimate
    series (empty: ``label``)."""


@dataclass
class Replay:
    """What `replay` did.

    Attributes
    ----------
    runs : list of ReplayRun
    saved : Path or None
        The ``.rrd`` written, if any.
    viewer : RerunProcess or None
        The viewer (``spawn``) or server (``serve``) the runs went to.
    elapsed_s : float
        Wall time from loading the files to the recording being complete (s).
    """

    runs: list[ReplayRun]
    saved: Path | None
    viewer: RerunProcess | None
    elapsed_s: float


def _estimates_file(run_file: Path) -> Path:
    from ..estimation.files import estimates_path  # the rule; imports no filter

    return estimates_path(run_file)


def _read_estimates(path: Path, run_sha256: str | None = None) -> dict[str, dict[str, np.ndarray]]:
    """The torque traces of an estimates file (`ehvs_analysis.estimation.write_estimates`).

    Read with the run-file reader rather than ``estimation.load_estimates``: importing
    the estimators (filterpy, scipy) costs 0.8 s, most of a replay's time budget.
    Topics ``/estimates/NAME`` with ``t_s`` and ``torque_hat_nm`` give ``NAME -> fields``.
    With ``run_sha256``, estimates recorded for other data (the run file was rewritten
    since) are left out, with a warning: they would overlay another run's estimate.

    Raises
    ------
    RunFileError
        Not MCAP, truncated, corrupt, or without such topics.
    """
    from ..errors import RunFileError
    from ..io.mcap_protobuf import read_protobuf_mcap

    contents = read_protobuf_mcap(path)
    stored = contents.metadata.get("ehvs.estimates", {}).get("source_sha256")
    if run_sha256 and stored and stored != run_sha256:
        print(f"ehvs: warning: {path} was computed from other data than its run file (rewritten "
              "since); not overlaid. Rerun `ehvs estimate` on the run", file=sys.stderr)
        return {}
    out = {topic.removeprefix("/estimates/"): fields
           for topic, fields in contents.topics.items()
           if topic.startswith("/estimates/") and {"t_s", "torque_hat_nm"} <= set(fields)}
    if not out:
        raise RunFileError(f"{path}: no /estimates/NAME topics with t_s and torque_hat_nm "
                           f"(found: {', '.join(contents.topics) or 'none'}); not an estimates file")
    return out


def replay_runs(paths: Sequence[str | os.PathLike[str]]) -> list[ReplayRun]:
    """Load run files (and their ``.estimates.mcap``) and give each a prefix, label and colour.

    ``X.estimates.mcap`` among ``paths`` stands for its run ``X.mcap`` (so a shell glob
    ``runs/torque-step/*.mcap`` works); each run appears once. Two runs of the same
    scenario and controller get prefixes ``/s/c`` and ``/s/c_2``; a sweep's row
    (``sample-N.mcap`` of ``ehvs sweep --worst``) goes to ``/s/c/sample-N`` and is labelled
    ``c #N`` with the parameters that differ from the nominal (`naming.RunIdentity`),
    and the nominal run of its controller is simulated and put first unless given.
    Labels start with the controller name when all runs share a scenario, else with
    ``scenario/controller``. Colours: `naming.family_colors` of each controller.

    Raises
    ------
    RunFileError
        A file is missing or not a run file.
    """
    from ..errors import RunFileError
    from ..io.runfile import load_run

    files: list[Path] = []
    for raw in paths:
        p = Path(raw)
        if p.name.endswith(".estimates.mcap"):
            p = p.with_name(p.name.removesuffix(".estimates.mcap") + ".mcap")
        if p not in files:
            files.append(p)
    if not files:
        raise RunFileError("no run file given; allowed: one or more FILE.mcap written by ehvs")
    loaded = []
    for f in files:
        run = load_run(f)
        est_file = _estimates_file(f)
        est = (_read_estimates(est_file, run.metadata.get("data_sha256"))
               if est_file.is_file() else {})
        loaded.append((f, run, est))
    return _name_and_colour(_with_nominal_runs(loaded))


def _with_nominal_runs(loaded: list[tuple[Path | None, Run, dict]]
                       ) -> list[tuple[Path | None, Run, dict, RunIdentity]]:
    """Identify each run; for a sweep's rows, put the nominal run of their controller first
    (simulated from the nominal configuration unless given), so they overlay on it."""
    named = [(f, run, est, identify(run, f)) for f, run, est in loaded]
    have = {(i.scenario, i.controller) for *_, i in named if i.is_nominal}
    nominal: list[tuple[Path | None, Run, dict, RunIdentity]] = []
    for f, run, _, ident in named:
        key = (ident.scenario, ident.controller)
        if ident.sample is None or key in have:
            continue
        from ..simulation import simulate

        have.add(key)
        config = nominal_config(run, f)
        nominal.append((None, simulate(config=config), {},
                        RunIdentity(scenario=config.scenario.name, controller=ident.controller)))
    return nominal + named


def _name_and_colour(named: list[tuple[Path | None, Run, dict, RunIdentity]]) -> list[ReplayRun]:
    """Prefixes, labels and colours: one hue family per controller (`family_colors`),
    the nominal (or first) run of each in the controller's own colour."""
    one_scenario = len({i.scenario for *_, i in named}) == 1
    per_controller: dict[str, int] = {}
    for *_, i in named:
        per_controller[i.controller] = per_controller.get(i.controller, 0) + 1
    order = sorted(range(len(named)), key=lambda k: not named[k][3].is_nominal)
    shade_index: dict[int, int] = {}
    seen: dict[str, int] = {}
    for k in order:
        c = named[k][3].controller
        shade_index[k] = seen.get(c, 0)
        seen[c] = shade_index[k] + 1
    used_prefixes: set[str] = set()
    out = []
    for k, (f, run, est, ident) in enumerate(named):
        prefix = base = entity_path(*ident.path_parts())
        n = 1
        while prefix in used_prefixes:
            n += 1
            prefix = f"{base}_{n}"
        used_prefixes.add(prefix)
        label = ident.label(with_scenario=not one_scenario)
        short = ident.short_label(with_scenario=not one_scenario)
        if n > 1:
            label, short = f"{label} ({n})", f"{short} ({n})"
        family = family_colors(CONTROLLER_COLORS.get(ident.controller, EXTRA_COLORS[0]),
                               per_controller[ident.controller])
        out.append(ReplayRun(f, run, est, prefix, label, family[shade_index[k]], ident, short))
    return out


def default_save_path(paths: Sequence[str | os.PathLike[str]]) -> Path:
    """Where `replay` saves without a sink given: beside the first input.

    One run ``DIR/pid.mcap`` gives ``DIR/pid.rrd``; several give
    ``DIR/pid+dsc+adaptive-dsc.rrd`` (``DIR`` of the first, stems in order), or
    ``DIR/FIRST+N-more.rrd`` when the joined stems would make too long a file name.
    """
    stems: list[str] = []
    for raw in paths:
        stem = Path(raw).name.removesuffix(".mcap").removesuffix(".estimates")
        if stem not in stems:
            stems.append(stem)
    name = "+".join(stems)
    if len(name.encode()) > 200:  # file names stop at 255 bytes: count the runs instead
        name = f"{stems[0]}+{len(stems) - 1}-more"
    return Path(paths[0]).parent / (name + ".rrd")


def replay(
    paths: Sequence[str | os.PathLike[str]],
    *,
    save: str | os.PathLike[str] | None = None,
    spawn: bool = False,
    serve: bool = False,
    host: str = DEFAULT_HOST,
    port: int = DEFAULT_GRPC_PORT,
    web_port: int = DEFAULT_WEB_PORT,
) -> Replay:
    """Send logged runs to Rerun with the ready layout, overlaid.

    Parameters
    ----------
    paths : sequence of path
        Run files ``X.mcap``; ``X.estimates.mcap`` beside one adds its estimates.
    save : path, optional
        Write the recording here (``.rrd``). Without ``save``, ``spawn`` and
        ``serve``, it is saved to `default_save_path`.
    spawn : bool
        Stream to a native viewer on ``host:port`` (started unless one is running there).
    serve : bool
        Start a gRPC proxy and web viewer on ``host`` (`start_server`) and stream to it.
        The server keeps running after this returns; stop it with ``result.viewer.stop()``
        (it is owned: it also stops when the interpreter exits or ehvs is interrupted).
    host : str
        Bind address of any viewer or server started; 127.0.0.1 by default.
    port, web_port : int
        gRPC and web-viewer ports.

    Returns
    -------
    Replay
    """
    if spawn and serve:
        raise EhvsError("--spawn and --serve both start a viewer; give one of them")
    check_host(host)
    check_port("port", port)
    check_port("web_port", web_port)
    if save is None and not spawn and not serve and paths:
        save = default_save_path(paths)
    if save is not None:
        check_save_path(Path(save))
    t0 = time.perf_counter()
    runs = replay_runs(paths)
    viewer = None
    if spawn:
        viewer = spawn_viewer(host=host, port=port)
    elif serve:
        viewer = start_server(host=host, port=port, web_port=web_port)
    try:
        rec = open_recording("replay: " + ", ".join(r.run.name for r in runs))
        sinks = RecordingSinks(rec, save=save, connect=None if viewer is None else viewer.grpc_url)
        with sinks:
            send_layout(rec, [r.prefix for r in runs], [r.label for r in runs],
                        ranges=data_ranges([r.run for r in runs], [r.estimates for r in runs]),
                        estimate_names=[n for r in runs for n in r.estimates],
                        runs_markdown=runs_markdown([(r.label, r.color, r.identity)
                                                     for r in runs]))
            for r in runs:
                about = r.identity.describe() if r.identity is not None else []
                send_run(rec, r.run, prefix=r.prefix, estimates=r.estimates, label=r.label,
                         color=r.color, about=about, short_label=r.short_label or None)
            send_properties(rec, {r.prefix: (r.label, r.identity) for r in runs})
    except BaseException:
        if viewer is not None:
            viewer.stop()  # a viewer or server started for a replay that failed (no-op if reused)
        raise
    if spawn and viewer is not None:
        viewer.detach()  # the user's window: it stays open after ehvs ends
    saved = sinks.path if save is not None else None
    return Replay(runs=runs, saved=saved, viewer=viewer, elapsed_s=time.perf_counter() - t0)
