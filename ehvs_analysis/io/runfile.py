"""Run files: one simulation as an MCAP file of protobuf messages, read back exactly.

A run file (``DIR/SCENARIO/CONTROLLER.mcap``, see `run_path`) holds, in this order:

* a metadata record ``ehvs.run`` (all values strings): scenario, controller, status,
  failure, counters, sample count, every scenario field, plant parameter, setting
  and gain under its ``--set`` key (``plant.inertia_kg_m2``, ``dsc.k1_rad_s2``, ...),
  the SHA-256 of the channels, package version, git commit and library versions;
* an attachment ``run_config.json`` (``application/json``): ``RunConfig.to_json()``,
  from which ``simulate(config=...)`` reproduces the run bit for bit;
* one protobuf message per controller sample on each topic of `RUN_TOPICS`, with
  ``log_time = publish_time = round(t_s * 1e9)`` ns of simulation time and
  ``sequence`` = sample index, in zstd-compressed chunks of about 1 MiB, with
  message indexes, a summary (schemas, channels, statistics, chunk, attachment and
  metadata indexes) and the footer.

Metadata and configuration come first so that a truncated file still says what it
holds (``load_run(path, recover=True)``).

Schemas are built at run time with ``descriptor_pb2`` (no protoc): one proto2 file
``ehvs/NAME.proto`` per message type, every field ``optional double``, field 1 is
``t_s`` (simulation time, s), the run's channels follow in `RUN_TOPICS` order. A
schema record holds a serialized ``FileDescriptorSet`` (schema encoding
``protobuf``), which mcap-protobuf-support, Foxglove and Rerun decode.

Speed: proto2 serializes a set optional field even when it is 0.0, so every message
of a type has the same bytes layout (tag, 8-byte little-endian double, in field
order). Messages are encoded and decoded with numpy as fixed-size records; a file
from another writer whose messages differ from that layout is decoded with the
protobuf runtime instead (slower, same values).

Other modules write their own files of this kind (e.g. ``FILE.estimates.mcap``)
through `ProtobufMcapWriter` (atomic, same conventions) and read any such file
with `read_protobuf_mcap`.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import EhvsError, RunFileError, require_type
from ..run import CHANNELS, Run, RunConfig
from ..tables import MISSING
from .mcap_protobuf import (
    FOOTER_TAIL_BYTES,
    MCAP_MAGIC,
    ProtobufMcapWriter,
    as_path,
    check_regular_file,
    has_footer,
    read_protobuf_mcap,
    read_summary,
)
from .provenance import git_state, library_versions, package_version

RUN_TOPICS: dict[str, tuple[str, tuple[str, ...]]] = {
    "/servo/state": ("ServoState", ("omega_rad_s", "p_load_pa", "valve_area_m2", "torque_nm")),
    "/servo/reference": ("ServoReference", ("omega_ref_rad_s",)),
    "/servo/command": ("ServoCommand", ("u_cmd_v", "u_v")),
    "/controller/internals": (
        "ControllerInternals",
        ("x1", "x2", "x3", "alpha_1", "alpha_2", "lyapunov_v", "torque_hat_nm",
         "torque_hat_std_nm", "valve_area_hat_m2"),
    ),
    "/servo/measurement": ("ServoMeasurement", ("omega_meas_rad_s", "p_load_meas_pa")),
}
"""Topic -> (message type in package ``ehvs``, its channel fields after ``t_s``)."""

RUN_METADATA_NAME = "ehvs.run"
CONFIG_ATTACHMENT_NAME = "run_config.json"
FORMAT_VERSION = "ehvs-run/1"
TIME_FIELD = "t_s"




# ---------------------------------------------------------------------------
# Runs


def run_path(out_dir: str | os.PathLike[str], scenario_name: str, controller_name: str) -> Path:
    """``OUT_DIR/SCENARIO/CONTROLLER.mcap``: where a run is filed."""
    for what, name in (("scenario", scenario_name), ("controller", controller_name)):
        if not name or any(c in name for c in "/\\") or name.startswith("."):
            raise RunFileError(f"{what} name {name!r} cannot be a file name; allowed: a word "
                               "without / or \\ not starting with '.'")
    return Path(out_dir) / scenario_name / f"{controller_name}.mcap"


def _text(value: Any) -> str:
    if value is None:
        return "none"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, list | tuple | dict):
        return json.dumps(value)
    return str(value)


def run_metadata(run: Run) -> dict[str, str]:
    """The ``ehvs.run`` metadata record of a run (all values strings).

    Keys: ``format``, ``scenario``, ``controller``, ``status``, ``failure``,
    ``samples``, ``duration_s`` (last sample time), ``sample_time_s``,
    ``max_substep_s``, ``substep_s``, ``substeps``, ``seed``, ``data_sha256``,
    ``counter.NAME`` per counter, one ``SECTION.FIELD`` per configuration field
    (sections as for ``--set``: scenario, plant, sim, and the controller's gain
    sections dsc, adaptive, pid, kalman, model; ``model`` = "true plant" when
    the controller uses the true plant), ``ehvs_analysis_version``, ``git_commit``,
    ``git_dirty`` (empty when unknown) and ``version.LIB`` for python and each library.
    """
    cfg = run.config
    st = cfg.settings
    n = len(run)
    m = {
        "format": FORMAT_VERSION,
        "scenario": cfg.scenario.name,
        "controller": cfg.controller.name,
        "status": run.status,
        "failure": run.failure,
        "samples": str(n),
        "duration_s": repr(float(run["t_s"][-1])) if n else "0.0",
        "sample_time_s": repr(st.sample_time_s),
        "max_substep_s": repr(st.max_substep_s),
        "substep_s": repr(st.substep_s),
        "substeps": str(st.substeps),
        "seed": str(cfg.scenario.seed),
        "data_sha256": run.data_hash(),
    }
    for k, v in run.counters.items():
        m[f"counter.{k}"] = str(v)
    d = cfg.to_dict()
    sections = {"scenario": d["scenario"], "plant": d["params"], "sim": d["settings"]}
    for name, value in d["controller"].items():
        if name == "name":
            continue
        if value is None:
            m[name] = "true plant" if name == "model" else "none"
        else:
            sections[name] = value
    for section, values in sections.items():
        for k, v in values.items():
            m[f"{section}.{k}"] = _text(v)
    commit, dirty = git_state()
    m["ehvs_analysis_version"] = package_version()
    m["git_commit"] = commit
    m["git_dirty"] = dirty
    for lib, version in library_versions():
        m[f"version.{lib}"] = version
    return m


def write_run(run: Run, path: str | os.PathLike[str]) -> Path:
    """Write a run to an MCAP file, atomically (see the module docstring for the layout).

    Parameters
    ----------
    run : Run
        A run from `simulate` (a failed run is written too: ``status=failed``).
    path : path-like
        Output file; parent directories are created. Use `run_path` for the
        standard ``DIR/SCENARIO/CONTROLLER.mcap``.

    Returns
    -------
    Path
        ``path``.
    """
    require_type("run", run, Run, error=RunFileError)
    path = as_path(path)
    try:
        with ProtobufMcapWriter(path, package="ehvs") as w:
            w.add_metadata(RUN_METADATA_NAME, run_metadata(run))
            w.add_attachment(CONFIG_ATTACHMENT_NAME, run.config.to_json().encode(),
                             "application/json")
            for topic, (message, fields) in RUN_TOPICS.items():
                w.add_topic(topic, message, fields)
            if len(run):
                w.write_samples(run["t_s"], {
                    topic: {f: run[f] for f in fields} for topic, (_, fields) in RUN_TOPICS.items()
                })
    except OSError as exc:
        raise RunFileError(f"{path}: cannot write: {exc.strerror or exc}") from None
    return path


def load_run(path: str | os.PathLike[str], recover: bool = False) -> Run:
    """Read a run file back into a `Run`, exactly as `simulate` returned it.

    Parameters
    ----------
    path : path-like
        A file written by `write_run`.
    recover : bool
        Read what a truncated file holds (its complete chunks) instead of
        raising. ``run.metadata`` then has ``recovered_samples`` and
        ``recovery_warning`` ("recovered N samples of M (t = 0 .. X s)").

    Returns
    -------
    Run
        Every channel of `CHANNELS` as float64 (bit-identical to the simulated
        run), its configuration, status, failure and counters; ``metadata`` holds
        the file's ``ehvs.run`` record plus ``source_file``.

    Raises
    ------
    RunFileError
        File missing, not MCAP, truncated (without ``recover``), or not a run
        file (another schema, missing topics, fields or configuration).
    """
    path = as_path(path)
    contents = read_protobuf_mcap(path, recover=recover)
    missing = [t for t in RUN_TOPICS if t not in contents.topics]
    if missing and not contents.complete and RUN_METADATA_NAME in contents.metadata:
        n_expected = contents.metadata[RUN_METADATA_NAME].get("samples", "?")
        raise RunFileError(f"{path}: truncated before its first complete chunk; "
                           f"no samples to recover (of {n_expected})")
    if missing:
        found = ", ".join(contents.topics) or "none"
        raise RunFileError(
            f"{path}: not an ehvs run file (MCAP of another schema): missing topics "
            f"{', '.join(missing)}; found: {found}"
        )
    for topic, (_, fields) in RUN_TOPICS.items():
        lacking = [f for f in (TIME_FIELD, *fields) if f not in contents.topics[topic]]
        if lacking:
            raise RunFileError(f"{path}: topic {topic} ({contents.schemas[topic]}) lacks fields "
                               f"{', '.join(lacking)}; not an ehvs run file")
    meta = contents.metadata.get(RUN_METADATA_NAME)
    raw_config = contents.attachments.get(CONFIG_ATTACHMENT_NAME)
    if meta is None or raw_config is None:
        what = f"metadata record {RUN_METADATA_NAME!r}" if meta is None else \
            f"attachment {CONFIG_ATTACHMENT_NAME!r}"
        raise RunFileError(f"{path}: not an ehvs run file: no {what}")
    try:
        config = RunConfig.from_dict(json.loads(raw_config))
    except (ValueError, TypeError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise RunFileError(f"{path}: {CONFIG_ATTACHMENT_NAME} is not a valid run configuration: "
                           f"{msg}") from None

    lengths = {t: len(contents.log_time_ns[t]) for t in RUN_TOPICS}
    n = min(lengths.values())
    if not contents.complete:
        n_expected = meta.get("samples", "?")
        if n == 0:
            raise RunFileError(f"{path}: truncated before its first complete chunk; "
                               f"no samples to recover (of {n_expected})")
    elif len(set(lengths.values())) != 1:
        raise RunFileError(f"{path}: topics hold different sample counts: {lengths}")
    ref_times = contents.log_time_ns["/servo/state"][:n]
    for topic in RUN_TOPICS:
        if not np.array_equal(contents.log_time_ns[topic][:n], ref_times):
            raise RunFileError(f"{path}: topic {topic} is not sampled with /servo/state")

    channels = {TIME_FIELD: np.ascontiguousarray(contents.topics["/servo/state"][TIME_FIELD][:n])}
    for topic, (_, fields) in RUN_TOPICS.items():
        for f in fields:
            channels[f] = np.ascontiguousarray(contents.topics[topic][f][:n])
    channels = {name: channels[name] for name in CHANNELS}
    try:
        counters = {k.removeprefix("counter."): int(v) for k, v in meta.items()
                    if k.startswith("counter.")}
    except ValueError:
        raise RunFileError(f"{path}: corrupt metadata: a counter.* entry is not an integer") from None
    run = Run(channels=channels, config=config, status=meta.get("status", "ok"),
              failure=meta.get("failure", ""), counters=counters,
              metadata={**meta, "source_file": str(path)})
    if contents.complete:
        stored = meta.get("data_sha256")
        if stored and run.data_hash() != stored:
            raise RunFileError(f"{path}: channel data do not match their recorded SHA-256 "
                               "(file altered or corrupt)")
    else:
        t_end = float(channels[TIME_FIELD][-1])
        warning = (f"{path}: truncated file: recovered {n} samples of {meta.get('samples', '?')} "
                   f"(t = 0 .. {t_end:.6g} s)")
        run.metadata["recovered_samples"] = str(n)
        run.metadata["recovery_warning"] = warning
    return run


@dataclass(frozen=True)
class RunFileInfo:
    """What `read_run_info` reads from a run file's summary and metadata (no messages).

    ``status`` is the run's ok/failed, or ``truncated``/``invalid`` when the file
    cannot be read fully (``error`` says why).
    """

    path: Path
    scenario: str
    controller: str
    duration_s: float
    samples: int
    status: str
    size_bytes: int
    failure: str = ""
    error: str = ""


def read_run_info(path: str | os.PathLike[str]) -> RunFileInfo:
    """Summarize a run file from its footer, summary and metadata only (fast).

    Returns a `RunFileInfo`; unreadable files get status ``truncated`` or
    ``invalid`` rather than an exception.
    """
    path = Path(path)
    nan = math.nan
    try:
        check_regular_file(path)
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
            if head != MCAP_MAGIC:
                raise RunFileError("not an MCAP file")
            f.seek(max(0, size - FOOTER_TAIL_BYTES))
            if size < len(MCAP_MAGIC) + FOOTER_TAIL_BYTES or not has_footer(f.read()):
                return RunFileInfo(path, "?", "?", nan, 0, "truncated", size,
                                   error="no footer (interrupted writer); try --recover")
            f.seek(0)
            reader, summary = read_summary(path, f)
            meta = {}
            for record in reader.iter_metadata():
                if record.name == RUN_METADATA_NAME:
                    meta = dict(record.metadata)
        if summary is None or not meta:
            raise RunFileError(f"no {RUN_METADATA_NAME!r} metadata")
        stats = summary.statistics
        state_ids = [c.id for c in summary.channels.values() if c.topic == "/servo/state"]
        samples = stats.channel_message_counts.get(state_ids[0], 0) if stats and state_ids else 0
        duration = (stats.message_end_time - stats.message_start_time) * 1e-9 if stats and samples else 0.0
        return RunFileInfo(path, meta.get("scenario", "?"), meta.get("controller", "?"), duration,
                           int(samples), meta.get("status", "?"), size, failure=meta.get("failure", ""))
    except Exception as exc:  # EhvsError, OSError, and mcap's own on a corrupt file
        error = str(exc) if isinstance(exc, EhvsError | OSError) else (
            f"corrupt MCAP file ({str(exc)[:80] or type(exc).__name__})")
        return RunFileInfo(path, "?", "?", nan, 0, "invalid",
                           path.stat().st_size if path.exists() else 0, error=error)


def list_runs(directory: str | os.PathLike[str]) -> list[RunFileInfo]:
    """`RunFileInfo` of every run file (``*.mcap`` except ``*.estimates.mcap``) under
    ``directory``, or of ``directory`` itself when it is a run file."""
    if not str(directory):
        raise RunFileError("run folder is empty; allowed: a folder (default runs) or a run file")
    directory = Path(directory)
    if directory.is_file():
        return [read_run_info(directory)]
    if not directory.is_dir():
        raise RunFileError(f"{directory}: no such folder or file; allowed: a folder of run "
                           "files (default runs) or a FILE.mcap")
    files = sorted(p for p in directory.rglob("*.mcap")
                   if not p.name.startswith(".") and not p.name.endswith(".estimates.mcap"))
    return [read_run_info(p) for p in files]


def run_info_dict(info: RunFileInfo, relative_to: Path | None = None) -> dict[str, object]:
    """`RunFileInfo` as a JSON-ready dict (``file`` relative to ``relative_to``; NaN as None)."""
    rel = (info.path.relative_to(relative_to)
           if relative_to and info.path.is_relative_to(relative_to) else info.path)
    return {"file": str(rel), "scenario": info.scenario, "controller": info.controller,
            "duration_s": None if math.isnan(info.duration_s) else info.duration_s,
            "samples": info.samples, "status": info.status, "size_bytes": info.size_bytes,
            "failure": info.failure, "error": info.error}


def format_run_table(infos: Sequence[RunFileInfo], relative_to: Path | None = None) -> str:
    """A table of run files: scenario, controller, duration, samples, status, size, file.

    Each column is as wide as its widest entry, with two spaces between columns, so
    long scenario names never run into the next column.
    """
    head = ("scenario", "controller", "duration s", "samples", "status", "size", "file")
    right = (False, False, True, True, False, True, False)
    rows = []
    for i in infos:
        d = run_info_dict(i, relative_to)
        size = f"{i.size_bytes / 1e6:.2f} MB" if i.size_bytes >= 1e5 else f"{i.size_bytes / 1e3:.1f} kB"
        note = f"  ({i.error})" if i.error else ""
        rows.append((i.scenario, i.controller, MISSING if d["duration_s"] is None else
                     f"{i.duration_s:.4f}", str(i.samples), i.status, size, f"{d['file']}{note}"))
    widths = [max(len(r[k]) for r in [head, *rows]) for k in range(len(head) - 1)]

    def line(cells: Sequence[str]) -> str:
        out = [c.rjust(w) if r else c.ljust(w)
               for c, w, r in zip(cells[:-1], widths, right[:-1], strict=True)]
        return "  ".join([*out, cells[-1]]).rstrip()

    text = line(head)
    return "\n".join([text, "-" * len(text), *(line(r) for r in rows)])
