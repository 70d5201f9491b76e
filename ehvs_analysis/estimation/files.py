"""Estimates as data and as files: `TorqueEstimate`, ``NAME.estimates.mcap`` (no filterpy import)."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import (
    RunFileError,
)
from ..run import ChannelAccess
from .noise import FilterNoiseModel

# ---------------------------------------------------------------------------
# Estimates


@dataclass(eq=False)
class TorqueEstimate(ChannelAccess):
    """An estimator's output on a run: channels at the filter rate.

    Attributes
    ----------
    channels : dict of str to ndarray
        ``t_s`` (s), ``torque_hat_nm`` and ``torque_std_nm`` (N m), ``omega_hat_rad_s``;
        EKF/UKF also ``p_load_hat_pa`` and ``valve_area_hat_m2``; ``nis`` (normalized
        innovation squared, NaN at the first sample). ``est["torque_hat_nm"]``.
    estimator : str
        ``"kf"``, ``"ekf"``, ``"ukf"``, or the in-loop estimate of the controller
        (``"adaptive-law"``, ``"kf-dsc-loop"``).
    rate_hz : float
        Filter rate.
    sample_index : ndarray of int
        Index of each estimate's sample in the run's channels.
    state_names : tuple of str
        Run channel names of the filter's states (the truth they are scored on).
    state_scale : ndarray
        SI value of one filter unit of each state.
    states, covariances : ndarray or None
        Posterior states (n, dim) and covariances (n, dim, dim) in filter units.
    noise : FilterNoiseModel or None
        The resolved noise model the filter used.
    run_name : str
        ``"SCENARIO/CONTROLLER"`` of the run it was computed from.
    """

    channels: dict[str, np.ndarray]
    estimator: str
    rate_hz: float
    sample_index: np.ndarray
    state_names: tuple[str, ...] = ()
    state_scale: np.ndarray = field(default_factory=lambda: np.ones(0))
    states: np.ndarray | None = None
    covariances: np.ndarray | None = None
    noise: FilterNoiseModel | None = None
    run_name: str = ""



# ---------------------------------------------------------------------------
# Estimates files

ESTIMATES_TOPIC_PREFIX = "/estimates/"
"""Topic of each estimator in an estimates file: ``/estimates/kf``, ``/estimates/ekf``, ..."""

ESTIMATES_MESSAGE = "TorqueEstimate"
ESTIMATES_FIELDS = ("torque_hat_nm", "torque_std_nm", "run_sample_index")
ESTIMATES_METADATA_NAME = "ehvs.estimates"
ESTIMATES_ATTACHMENT_NAME = "estimates.json"


def estimates_path(run_file: str | os.PathLike[str]) -> Path:
    """The estimates file beside a run file: ``DIR/NAME.mcap`` -> ``DIR/NAME.estimates.mcap``."""
    p = Path(run_file)
    return p.with_name(f"{p.stem}.estimates.mcap" if p.suffix == ".mcap" else f"{p.name}.estimates.mcap")


def write_estimates(estimates: Mapping[str, TorqueEstimate], path: str | os.PathLike[str], *,
                    source: str = "", source_sha256: str = "") -> Path:
    """Write estimate traces to an MCAP file of protobuf messages, atomically.

    One topic per estimator, ``/estimates/NAME``, message ``ehvs.TorqueEstimate``
    with fields ``t_s`` (s), ``torque_hat_nm``, ``torque_std_nm`` (N m) and
    ``run_sample_index`` (the sample of the run it belongs to); ``log_time`` is the
    simulation time in ns, as in the run file, so a replay can overlay the two. A
    metadata record ``ehvs.estimates`` names the source run and each estimator's
    rate; the attachment ``estimates.json`` holds each estimator's noise model.

    Parameters
    ----------
    estimates : mapping of name to TorqueEstimate
        Names become topic suffixes (identifier characters and ``-``).
    path : path-like
        Output file (see `estimates_path`).
    source : str
        The run file the estimates came from. Its file name is recorded (the estimates
        file sits beside it), not the path as typed, so the CLI and the report write
        the same bytes for the same run.
    source_sha256 : str
        That run's ``data_hash()``, so a replay can tell estimates of another
        version of the run (rewritten since) from its own.

    Returns
    -------
    Path
    """
    from ..io.mcap_protobuf import ProtobufMcapWriter

    path = Path(path)
    meta = {"format": "ehvs-estimates/1", "source": Path(str(source)).name if source else "",
            "source_sha256": str(source_sha256)}
    config = {}
    for name, est in estimates.items():
        # 1 / (k Ts) is 10000.0000000011 in floating point: 10 significant digits say 10000
        rate = f"{float(est.rate_hz):.10g}"
        meta[f"run.{name}"] = est.run_name
        meta[f"rate_hz.{name}"] = rate
        meta[f"estimator.{name}"] = est.estimator
        config[name] = {"estimator": est.estimator, "rate_hz": float(rate),
                        "run": est.run_name,
                        "noise": est.noise.to_dict() if est.noise is not None else None}
    try:
        with ProtobufMcapWriter(path, package="ehvs") as w:
            w.add_metadata(ESTIMATES_METADATA_NAME, meta)
            w.add_attachment(ESTIMATES_ATTACHMENT_NAME,
                             json.dumps(config, sort_keys=True).encode(), "application/json")
            w.add_message_type(ESTIMATES_MESSAGE, ESTIMATES_FIELDS)
            for name in estimates:
                w.add_topic(ESTIMATES_TOPIC_PREFIX + name, ESTIMATES_MESSAGE)
            for name, est in estimates.items():
                w.write_samples(est["t_s"], {ESTIMATES_TOPIC_PREFIX + name: {
                    "torque_hat_nm": est["torque_hat_nm"], "torque_std_nm": est["torque_std_nm"],
                    "run_sample_index": est.sample_index.astype(float)}})
    except OSError as exc:
        raise RunFileError(f"{path}: cannot write: {exc.strerror or exc}") from None
    return path


def load_estimates(path: str | os.PathLike[str]) -> dict[str, TorqueEstimate]:
    """Read an estimates file written by `write_estimates`.

    Returns
    -------
    dict of str to TorqueEstimate
        Per estimator: channels ``t_s``, ``torque_hat_nm``, ``torque_std_nm``; the
        torque's mean and variance as ``states``/``covariances`` (so the torque NEES
        can be computed again; the other states are not stored).

    Raises
    ------
    RunFileError
        Not an MCAP file, truncated, or without ``/estimates/*`` topics.
    """
    from ..io.mcap_protobuf import read_protobuf_mcap

    contents = read_protobuf_mcap(path)
    meta = contents.metadata.get(ESTIMATES_METADATA_NAME, {})
    try:  # an attachment's CRC may be zero (unchecked): its bytes can be anything
        config = json.loads(contents.attachments.get(ESTIMATES_ATTACHMENT_NAME, b"{}") or b"{}")
        if not isinstance(config, dict):
            raise ValueError("not a JSON object")
    except ValueError as exc:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise RunFileError(f"{path}: attachment {ESTIMATES_ATTACHMENT_NAME} is corrupt "
                           f"({str(exc).splitlines()[0][:80]}); not an ehvs estimates file") from None
    out: dict[str, TorqueEstimate] = {}
    for topic, fields in contents.topics.items():
        if not topic.startswith(ESTIMATES_TOPIC_PREFIX):
            continue
        name = topic.removeprefix(ESTIMATES_TOPIC_PREFIX)
        lacking = [f for f in ("t_s", *ESTIMATES_FIELDS) if f not in fields]
        if lacking:
            raise RunFileError(f"{path}: topic {topic} lacks fields {', '.join(lacking)}; "
                               "not an ehvs estimates file")
        that = np.ascontiguousarray(fields["torque_hat_nm"])
        std = np.ascontiguousarray(fields["torque_std_nm"])
        cfg = config.get(name, {})
        try:
            noise = (FilterNoiseModel(**cfg["noise"])
                     if isinstance(cfg, dict) and cfg.get("noise") else None)
            rate_hz = float(meta.get(f"rate_hz.{name}", "nan"))
        except (TypeError, ValueError) as exc:
            raise RunFileError(f"{path}: estimator {name!r} has a corrupt noise model or rate "
                               f"({str(exc).splitlines()[0][:80]}); not an ehvs estimates "
                               "file") from None
        out[name] = TorqueEstimate(
            channels={"t_s": np.ascontiguousarray(fields["t_s"]), "torque_hat_nm": that,
                      "torque_std_nm": std},
            estimator=meta.get(f"estimator.{name}", name),
            rate_hz=rate_hz,
            sample_index=np.rint(fields["run_sample_index"]).astype(np.int64),
            state_names=("torque_nm",), state_scale=np.ones(1),
            states=that[:, None].copy(), covariances=(std**2)[:, None, None].copy(),
            noise=noise, run_name=meta.get(f"run.{name}", ""),
        )
    if not out:
        found = ", ".join(contents.topics) or "none"
        raise RunFileError(f"{path}: no {ESTIMATES_TOPIC_PREFIX}* topics (found: {found}); "
                           "not an ehvs estimates file")
    return out
