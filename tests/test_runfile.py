"""Run files (MCAP + protobuf): exact round trip, reproduction, damage, atomicity, compatibility.

Every comparison of channels is exact (``np.array_equal(..., equal_nan=True)`` on
float64): a run file must give back the very bits `simulate` produced.
"""


from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.reader import make_reader
from mcap.writer import Writer as McapWriter
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.writer import Writer as ProtobufWriter

from ehvs_analysis import (
    SCENARIOS,
    RunConfig,
    Scenario,
    load_run,
    simulate,
    write_run,
)
from ehvs_analysis.analysis.metrics import compute_metrics
from ehvs_analysis.cli import main
from ehvs_analysis.controllers import resolve_controller
from ehvs_analysis.errors import OutputError, RunFileError
from ehvs_analysis.io.mcap_protobuf import ProtobufMcapWriter, message_class, read_protobuf_mcap
from ehvs_analysis.io.runfile import (
    CONFIG_ATTACHMENT_NAME,
    RUN_METADATA_NAME,
    RUN_TOPICS,
    list_runs,
    read_run_info,
    run_path,
)
from ehvs_analysis.model.params import PlantParams
from ehvs_analysis.run import CHANNELS

# A noisy case with a torque step: measurement channels differ from the true ones
# and the seed matters, so reproduction is a real test.
NOISY = Scenario(
    name="noisy-torque-step",
    torque_steps=((0.0, -0.7), (0.2, -1.4)),
    duration_s=0.4,
    omega_noise_std_rad_s=0.05,
    pressure_noise_std_pa=2e4,
    seed=7,
)
# A torque far beyond what the motor can hold: omega leaves its bounds after 0.1 s.
RUNAWAY = Scenario(name="runaway", torque_steps=((0.0, -0.7), (0.1, 500.0)), duration_s=0.3)


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == np.float64 and b.dtype == np.float64 and np.array_equal(a, b, equal_nan=True)


@pytest.fixture(scope="module", params=["pid", "adaptive-dsc", "kf-dsc"])
def stored(request, tmp_path_factory):
    """(run, path): a simulated run and the file written from it."""
    run = simulate(NOISY, request.param)
    path = write_run(run, run_path(tmp_path_factory.mktemp("runs"), NOISY.name, request.param))
    return run, path


@pytest.fixture(scope="module")
def kf_stored(tmp_path_factory):
    """(run, path) of one controller, for the slower third-party reader tests."""
    run = simulate(NOISY, "kf-dsc")
    return run, write_run(run, tmp_path_factory.mktemp("kf") / "kf-dsc.mcap")


@pytest.fixture(scope="module")
def paper_file(tmp_path_factory):
    """The 2 s paper case at 10 kHz (20001 samples x 5 topics)."""
    run = simulate("torque-step", "adaptive-dsc")
    return run, write_run(run, tmp_path_factory.mktemp("paper") / "adaptive-dsc.mcap")


# ---------------------------------------------------------------------------
# Round trip


def test_run_path_layout(tmp_path):
    assert run_path(tmp_path, "constant", "dsc") == tmp_path / "constant" / "dsc.mcap"
    with pytest.raises(RunFileError, match="cannot be a file name"):
        run_path(tmp_path, "a/b", "dsc")


@pytest.mark.parametrize("topic", list(RUN_TOPICS))
def test_round_trip_each_topic_is_exact(stored, topic):
    run, path = stored
    back = load_run(path)
    _, fields = RUN_TOPICS[topic]
    for name in ("t_s", *fields):
        assert _same(back[name], run[name]), f"{topic}.{name}"


def test_round_trip_gives_every_channel_in_order(stored):
    run, path = stored
    back = load_run(path)
    assert list(back.channels) == list(CHANNELS)
    assert len(back) == len(run) == round(NOISY.duration_s / 1e-4) + 1
    assert back.data_hash() == run.data_hash()


def test_topics_cover_every_channel_once():
    fields = [f for _, fs in RUN_TOPICS.values() for f in fs]
    assert sorted(fields) == sorted(set(CHANNELS) - {"t_s"})


def test_metadata_and_config_round_trip(stored):
    run, path = stored
    back = load_run(path)
    assert back.config.to_dict() == run.config.to_dict()
    assert (back.status, back.failure, back.counters) == (run.status, run.failure, run.counters)
    m = back.metadata
    assert m["scenario"] == NOISY.name and m["controller"] == run.controller.name
    assert m["status"] == "ok" and m["samples"] == str(len(run)) and m["seed"] == "7"
    assert float(m["sample_time_s"]) == run.config.settings.sample_time_s
    assert float(m["substep_s"]) == run.config.settings.substep_s
    assert int(m["substeps"]) == run.config.settings.substeps
    for f in dataclasses.fields(PlantParams):  # every plant parameter, exactly (repr round-trips)
        assert float(m[f"plant.{f.name}"]) == getattr(run.config.params, f.name)
    for section, gains in run.controller.to_dict().items():
        if section == "name" or gains is None:
            continue
        for k, v in gains.items():
            key = f"{section}.{k}"
            assert key in m, key
            if isinstance(v, float):
                assert float(m[key]) == v, key
    for k, v in run.counters.items():
        assert m[f"counter.{k}"] == str(v)
    assert m["model"] == "true plant"
    for lib in ("python", "numpy", "scipy", "numba", "control", "mcap", "protobuf"):
        assert m[f"version.{lib}"], lib
    assert "git_commit" in m and m["ehvs_analysis_version"]
    assert m["source_file"] == str(path)


def test_config_attachment_reproduces_the_run_bit_for_bit(stored):
    run, path = stored
    attachment = read_protobuf_mcap(path).attachments[CONFIG_ATTACHMENT_NAME]
    rerun = simulate(config=RunConfig.from_dict(json.loads(attachment)))
    assert rerun.data_hash() == run.data_hash()


def test_same_run_gives_the_same_bytes(tmp_path):
    """No wall-clock time in a file: writing a run twice gives identical files."""
    run = simulate(NOISY, "dsc")
    a = write_run(run, tmp_path / "a.mcap").read_bytes()
    b = write_run(run, tmp_path / "b.mcap").read_bytes()
    assert a == b


def test_failed_run_is_written_with_its_reason(tmp_path):
    run = simulate(RUNAWAY, "pid")
    assert run.status == "failed" and 0 < len(run) < 3001
    back = load_run(write_run(run, tmp_path / "f.mcap"))
    assert back.status == "failed" and back.failure == run.failure
    assert back.metadata["status"] == "failed" and back.metadata["failure"] == run.failure
    assert back.data_hash() == run.data_hash()


# ---------------------------------------------------------------------------
# Protobuf encoding and third-party readers


def test_encoding_equals_protobuf_runtime_serialization(tmp_path):
    """The numpy encoder writes exactly the bytes protobuf's serializer writes."""
    special = np.array([0.0, -0.0, np.nan, np.inf, -np.inf, 5e-324, 1.7976931348623157e308,
                        -1.25, 40.0, 1e-12])
    t = np.arange(special.size) * 0.1
    path = tmp_path / "enc.mcap"
    with ProtobufMcapWriter(path) as w:
        for topic, (message, fields) in RUN_TOPICS.items():
            w.add_topic(topic, message, fields)
        w.write_samples(t, {topic: {f: np.roll(special, i) for i, f in enumerate(fields)}
                            for topic, (_, fields) in RUN_TOPICS.items()})
    checked = 0
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            cls = message_class(schema.data, schema.name)
            k = message.sequence
            _, fields = RUN_TOPICS[channel.topic]
            values = {"t_s": t[k], **{f: np.roll(special, i)[k] for i, f in enumerate(fields)}}
            assert message.data == cls(**values).SerializeToString()
            decoded = cls.FromString(message.data)
            for name, v in values.items():  # bitwise, so -0.0 and NaN count
                assert np.float64(getattr(decoded, name)).tobytes() == np.float64(v).tobytes()
            assert message.log_time == message.publish_time == round(t[k] * 1e9)
            checked += 1
    assert checked == special.size * len(RUN_TOPICS)


def test_mcap_protobuf_decoder_reads_every_topic(kf_stored):
    run, path = kf_stored
    values: dict[str, dict[str, list[float]]] = {t: {} for t in RUN_TOPICS}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, proto in reader.iter_decoded_messages():
            for fd, v in proto.ListFields():
                values[channel.topic].setdefault(fd.name, []).append(v)
        summary = reader.get_summary()
    for topic, (_, fields) in RUN_TOPICS.items():
        assert set(values[topic]) == {"t_s", *fields}
        for name in ("t_s", *fields):
            assert _same(np.array(values[topic][name]), run[name]), f"{topic}.{name}"
    assert {s.name for s in summary.schemas.values()} == {f"ehvs.{m}" for m, _ in RUN_TOPICS.values()}
    assert all(s.encoding == "protobuf" for s in summary.schemas.values())
    assert summary.statistics.message_count == len(run) * len(RUN_TOPICS)
    assert all(c.compression == "zstd" for c in summary.chunk_indexes)
    assert all(c.message_index_offsets for c in summary.chunk_indexes)
    assert [m.name for m in summary.metadata_indexes] == [RUN_METADATA_NAME]
    assert [(a.name, a.media_type) for a in summary.attachment_indexes] == [
        (CONFIG_ATTACHMENT_NAME, "application/json")]


def _rerun(*args: str) -> str:
    out = subprocess.run([sys.executable, "-m", "rerun", *args], capture_output=True, text=True,
                         timeout=120, check=True)
    return out.stdout


def test_rerun_importer_decodes_protobuf_structs(kf_stored, tmp_path):
    """``rerun mcap convert`` turns each topic into a struct of Float64 fields, not bytes."""
    run, path = kf_stored
    rrd = tmp_path / "run.rrd"
    _rerun("mcap", "convert", str(path), "-o", str(rrd))
    text = _rerun("rrd", "print", "-vv", str(rrd))
    for message, fields in RUN_TOPICS.values():
        struct = ", ".join(f'"{f}": Float64' for f in ("t_s", *fields))
        assert f"Struct({struct})" in text, message
        assert f"ehvs.{message}:message" in text
    rows = sum(int(line.split(" with ")[1].split()[0]) for line in _rerun("rrd", "print", str(rrd)).splitlines()
               if line.startswith("Chunk(") and "- /servo/state -" in line and "ServoState:message" in line)
    assert rows == len(run)


def test_foreign_writer_file_loads_exactly(kf_stored, tmp_path):
    """A run rewritten by mcap's own Writer with protobuf-runtime messages (zero fields omitted,
    so messages vary in size) decodes through the general path to the same channels."""
    run, path = kf_stored
    contents = read_protobuf_mcap(path)
    out = tmp_path / "foreign.mcap"
    with open(out, "wb") as f:
        w = McapWriter(f)
        w.start()
        w.add_metadata(RUN_METADATA_NAME, contents.metadata[RUN_METADATA_NAME])
        w.add_attachment(0, 0, CONFIG_ATTACHMENT_NAME, "application/json",
                         contents.attachments[CONFIG_ATTACHMENT_NAME])
        with open(path, "rb") as g:
            summary = make_reader(g).get_summary()
        channel_ids = {}
        for topic, (message, fields) in RUN_TOPICS.items():
            schema = next(s for s in summary.schemas.values() if s.name == f"ehvs.{message}")
            sid = w.register_schema(schema.name, "protobuf", schema.data)
            channel_ids[topic] = (w.register_channel(topic, "protobuf", sid),
                                  message_class(schema.data, schema.name), ("t_s", *fields))
        for k in range(len(run)):
            for cid, cls, fields in channel_ids.values():
                msg = cls(**{f: float(run[f][k]) for f in fields})
                for f in fields:
                    if np.float64(run[f][k]).tobytes() == bytes(8):  # +0.0: leave unset
                        msg.ClearField(f)
                lt = round(float(run["t_s"][k]) * 1e9)
                w.add_message(cid, lt, msg.SerializeToString(), lt)
        w.finish()
    back = load_run(out)
    assert back.data_hash() == run.data_hash()


# ---------------------------------------------------------------------------
# Damaged, foreign and missing files


def test_truncated_file_is_an_error(stored, tmp_path):
    _, path = stored
    data = path.read_bytes()
    for cut in (len(data) - 1, len(data) // 2, 100):
        bad = tmp_path / f"cut{cut}.mcap"
        bad.write_bytes(data[:cut])
        with pytest.raises(RunFileError, match="truncated MCAP file") as info:
            load_run(bad)
        assert "\n" not in str(info.value)


def test_recover_reads_the_complete_chunks(paper_file, tmp_path):
    run, path = paper_file
    data = path.read_bytes()
    bad = tmp_path / "half.mcap"
    bad.write_bytes(data[: len(data) // 2])
    back = load_run(bad, recover=True)
    n = len(back)
    assert 0 < n < len(run)
    for name in CHANNELS:
        assert _same(back[name], run[name][:n]), name
    assert back.config.to_dict() == run.config.to_dict()
    assert back.metadata["recovered_samples"] == str(n)
    t_end = run["t_s"][n - 1]
    assert back.metadata["recovery_warning"].endswith(
        f"recovered {n} samples of {len(run)} (t = 0 .. {t_end:.6g} s)")
    too_short = tmp_path / "head.mcap"
    too_short.write_bytes(data[:4000])
    with pytest.raises(RunFileError, match="no samples to recover"):
        load_run(too_short, recover=True)


def test_not_mcap_missing_and_directory(tmp_path):
    text = tmp_path / "notes.mcap"
    text.write_text("not an mcap file\n")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    for path in (text, empty):
        with pytest.raises(RunFileError, match="not an MCAP file"):
            load_run(path)
    with pytest.raises(RunFileError, match="no such file"):
        load_run(tmp_path / "missing.mcap")
    with pytest.raises(RunFileError, match="is a directory"):
        load_run(tmp_path)


def test_mcap_of_another_schema_is_an_error(tmp_path):
    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start()
        sid = w.register_schema("Pose", "jsonschema", b'{"type": "object"}')
        cid = w.register_channel("/robot/pose", "json", sid)
        w.add_message(cid, 0, b'{"x": 1}', 0)
        w.finish()
    with pytest.raises(RunFileError, match=r"another schema.*missing topics /servo/state"):
        load_run(path)
    assert "/robot/pose" in read_protobuf_mcap(path).skipped
    clock = tmp_path / "clock.mcap"  # a real protobuf type, written by mcap-protobuf-support
    with open(clock, "wb") as f, ProtobufWriter(f) as w:
        for k in range(3):
            w.write_message("/clock", Timestamp(seconds=k, nanos=5), log_time=k, publish_time=k)
    contents = read_protobuf_mcap(clock)
    assert contents.schemas == {"/clock": "google.protobuf.Timestamp"}
    assert _same(contents.topics["/clock"]["seconds"], np.array([0.0, 1.0, 2.0]))
    with pytest.raises(RunFileError, match=r"another schema.*found: /clock"):
        load_run(clock)
    other_proto = tmp_path / "proto.mcap"
    with ProtobufMcapWriter(other_proto) as w:
        w.add_topic("/servo/state", "ServoState", ["omega_rad_s"])
        w.write_samples(np.arange(3) * 0.1, {"/servo/state": {"omega_rad_s": np.ones(3)}})
    with pytest.raises(RunFileError, match="another schema"):
        load_run(other_proto)


def test_corrupt_chunk_is_detected_by_its_crc(paper_file, tmp_path):
    _, path = paper_file
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        first_chunk = make_reader(f).get_summary().chunk_indexes[0]
    data[first_chunk.chunk_start_offset + first_chunk.chunk_length // 2] ^= 0xFF
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(RunFileError, match="corrupt"):
        load_run(bad)
    assert read_run_info(bad).samples == 20001  # the summary alone is intact


# ---------------------------------------------------------------------------
# Atomic writes


def _leftovers(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.rglob("*") if p.is_file())


def test_exception_inside_writer_leaves_no_file(tmp_path):
    path = tmp_path / "sub" / "x.mcap"
    with pytest.raises(ZeroDivisionError), ProtobufMcapWriter(path) as w:
        w.add_topic("/a", "A", ["v"])
        w.write_samples(np.arange(5) * 1.0, {"/a": {"v": np.zeros(5)}})
        1 / 0  # noqa: B018
    assert _leftovers(tmp_path) == []


def test_interrupted_write_run_keeps_the_old_file(tmp_path, monkeypatch):
    """A failure midway (here: after the first chunk) leaves the previous file intact
    and no temporary file; KeyboardInterrupt is cleaned up the same way."""
    path = tmp_path / "r.mcap"
    good = write_run(simulate(NOISY, "dsc"), path).read_bytes()
    long_run = simulate("constant", "dsc")  # several chunks
    original = ProtobufMcapWriter._write_chunk
    for exc, expected in ((OSError(28, "No space left on device"), OutputError),
                          (KeyboardInterrupt(), KeyboardInterrupt)):
        calls = []

        def failing(self, *args, _calls=calls, _exc=exc, **kwargs):
            _calls.append(1)
            if len(_calls) > 1:
                raise _exc
            return original(self, *args, **kwargs)

        monkeypatch.setattr(ProtobufMcapWriter, "_write_chunk", failing)
        with pytest.raises(expected):
            write_run(long_run, path)
        assert len(calls) == 2
        assert _leftovers(tmp_path) == ["r.mcap"]
        assert path.read_bytes() == good


def test_generic_writer_round_trip_two_rates(tmp_path):
    """`ProtobufMcapWriter` as another module would use it: its own topics, two rates."""
    path = tmp_path / "x.estimates.mcap"
    t_fast = np.arange(101) * 1e-3
    t_slow = np.arange(11) * 1e-2
    with ProtobufMcapWriter(path) as w:
        w.add_metadata("ehvs.estimates", {"source": "runs/constant/dsc.mcap"})
        w.add_attachment("filter.json", b'{"q": 1}', "application/json")
        w.add_topic("/estimator/torque", "TorqueEstimate", ["torque_hat_nm", "torque_std_nm"])
        w.add_topic("/estimator/innovation", "Innovation", ["omega_rad_s"])
        w.write_samples(t_fast, {"/estimator/torque": {"torque_hat_nm": np.sin(t_fast),
                                                       "torque_std_nm": 0.1}})
        w.write_samples(t_slow, {"/estimator/innovation": {"omega_rad_s": np.cos(t_slow)}})
        with pytest.raises(RunFileError, match="missing"):
            w.write_samples(t_slow, {"/estimator/torque": {"torque_hat_nm": t_slow}})
    c = read_protobuf_mcap(path)
    assert c.schemas == {"/estimator/torque": "ehvs.TorqueEstimate",
                         "/estimator/innovation": "ehvs.Innovation"}
    assert _same(c.topics["/estimator/torque"]["torque_hat_nm"], np.sin(t_fast))
    assert _same(c.topics["/estimator/torque"]["torque_std_nm"], np.full(101, 0.1))
    assert _same(c.topics["/estimator/innovation"]["t_s"], t_slow)
    assert np.array_equal(c.log_time_ns["/estimator/innovation"], np.rint(t_slow * 1e9).astype(np.uint64))
    assert c.metadata == {"ehvs.estimates": {"source": "runs/constant/dsc.mcap"}}
    assert c.attachments == {"filter.json": b'{"q": 1}'}
    with open(path, "rb") as f:
        n = sum(1 for _ in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    assert n == 101 + 11


# ---------------------------------------------------------------------------
# CLI


def test_cli_simulate_writes_files_and_from_run_reproduces(tmp_path, capsys):
    out = tmp_path / "runs"
    assert main(["simulate", "constant", "--controller", "dsc", "--out", str(out)]) == 0
    path = out / "constant" / "dsc.mcap"
    assert f"wrote {path}" in capsys.readouterr().out
    original = load_run(path)
    again = tmp_path / "again"
    assert main(["simulate", "--from-run", str(path), "--out", str(again)]) == 0
    text = capsys.readouterr().out
    assert "bit for bit" in text
    assert load_run(again / "constant" / "dsc.mcap").data_hash() == original.data_hash()
    direct = simulate(config=original.config)
    assert direct.data_hash() == original.data_hash()


def test_cli_diverged_run_is_written_then_exit_2(tmp_path, capsys):
    out = tmp_path / "runs"
    code = main(["simulate", "constant", "--controller", "pid", "--out", str(out),
                 "--set", "scenario.torque_steps=0:-0.7,1:500"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "plausibility" in err
    back = load_run(out / "constant" / "pid.mcap")
    assert back.status == "failed" and back.failure in err


def test_cli_runs_lists_from_summaries(stored, tmp_path, capsys):
    run, path = stored
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "c.mcap").write_bytes(path.read_bytes())
    (tmp_path / "s" / "cut.mcap").write_bytes(path.read_bytes()[:5000])
    (tmp_path / "s" / "c.estimates.mcap").write_bytes(b"ignored")
    assert main(["runs", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    row = next(line for line in lines if line.endswith("s/c.mcap"))
    assert row.split()[:5] == [NOISY.name, run.controller.name, f"{NOISY.duration_s:.4f}",
                               str(len(run)), "ok"]
    assert any("truncated" in line and "cut.mcap" in line for line in lines)
    assert not any("estimates" in line for line in lines)
    infos = list_runs(tmp_path)
    assert [i.status for i in infos] == ["ok", "truncated"]
    assert main(["runs", str(tmp_path / "nowhere")]) == 2


def test_cli_metrics_from_file(stored, tmp_path, capsys):
    run, path = stored
    assert main(["metrics", str(path), "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    from ehvs_analysis.analysis.outcomes import run_outcome

    outcome, cause, _ = run_outcome(run)  # the same outcome as the run it was written from
    assert got == json.loads(json.dumps(compute_metrics(run).to_dict()
                                        | {"outcome": outcome, "outcome_cause": cause}))
    bad = tmp_path / "cut.mcap"
    bad.write_bytes(path.read_bytes()[:-100])
    assert main(["metrics", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "truncated" in err
    not_mcap = tmp_path / "x.mcap"
    not_mcap.write_text("hello")
    assert main(["metrics", str(not_mcap)]) == 2
    assert "not an MCAP file" in capsys.readouterr().err


def test_cli_metrics_recover_warns(paper_file, tmp_path, capsys):
    _, path = paper_file
    bad = tmp_path / "half.mcap"
    bad.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    assert main(["metrics", str(bad), "--recover"]) == 0
    captured = capsys.readouterr()
    assert "warning" in captured.err and "recovered" in captured.err and "of 20001" in captured.err
    assert "adaptive-dsc" in captured.out


def test_cli_simulate_needs_scenario_or_run(tmp_path, capsys):
    assert main(["simulate"]) == 2
    assert "--from-run" in capsys.readouterr().err
    assert main(["simulate", "constant", "--from-run", str(tmp_path / "x.mcap")]) == 2
    assert main(["simulate", "--from-run", str(tmp_path / "x.mcap")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_paper_case_file_size(paper_file):
    """Budget: a 2 s, 10 kHz run in <= 8 MB (speed is measured in benchmarks/bench_runfile.py)."""
    run, path = paper_file
    assert path.stat().st_size <= 8e6
    assert load_run(path).data_hash() == run.data_hash()


def test_resolve_controller_names_in_metadata(tmp_path):
    """A controller with its own design model records ``model.*`` instead of "true plant"."""
    ctrl = dataclasses.replace(resolve_controller("dsc"), model=PlantParams(inertia_kg_m2=4e-3))
    run = simulate(NOISY, ctrl)
    meta = load_run(write_run(run, tmp_path / "m.mcap")).metadata
    assert float(meta["model.inertia_kg_m2"]) == 4e-3 and "model" not in meta

# --- The run file's layout against a fixed schema, read by the mcap library itself. ---

ROOT = Path(__file__).resolve().parents[1]

SCHEMA = {  # topic -> (message, fields in order); every field an optional double
    "/servo/state": ("ehvs.ServoState",
                     ("t_s", "omega_rad_s", "p_load_pa", "valve_area_m2", "torque_nm")),
    "/servo/reference": ("ehvs.ServoReference", ("t_s", "omega_ref_rad_s")),
    "/servo/command": ("ehvs.ServoCommand", ("t_s", "u_cmd_v", "u_v")),
    "/controller/internals": ("ehvs.ControllerInternals",
                              ("t_s", "x1", "x2", "x3", "alpha_1", "alpha_2", "lyapunov_v",
                               "torque_hat_nm", "torque_hat_std_nm", "valve_area_hat_m2")),
    "/servo/measurement": ("ehvs.ServoMeasurement",
                           ("t_s", "omega_meas_rad_s", "p_load_meas_pa")),
}


def readme_schema() -> dict[str, tuple[str, tuple[str, ...]]]:
    """The topic table of runs/README.md, parsed."""
    out: dict[str, tuple[str, list[str]]] = {}
    topic = None
    for line in (ROOT / "runs" / "README.md").read_text().splitlines():
        m = re.match(r"^\| (`[^`]*`)? *\| (`[^`]*`)? *\| `([^`]+)` \|", line)
        if not m:
            continue
        if m.group(1):
            topic = m.group(1).strip("`")
            out[topic] = (m.group(2).strip("`"), [])
        out[topic][1].append(m.group(3))
    return {t: (msg, tuple(fields)) for t, (msg, fields) in out.items()}


def test_the_documented_schema_is_the_fixed_one():
    assert readme_schema() == SCHEMA


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    sc = dataclasses.replace(SCENARIOS["torque-step"], duration_s=0.05,
                             torque_steps=((0.0, -0.7), (0.025, -1.4)),
                             omega_noise_std_rad_s=0.1, pressure_noise_std_pa=5e4, seed=3)
    run = simulate(sc, "kf-dsc")
    return run, write_run(run, tmp_path_factory.mktemp("schema") / "kf-dsc.mcap")


def test_the_file_has_the_schema_and_each_field_holds_its_channel(noisy):
    run, path = noisy
    got: dict[str, dict[str, list[float]]] = {}
    messages: dict[str, str] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            assert schema.encoding == "protobuf" and channel.message_encoding == "protobuf"
            messages[channel.topic] = schema.name
        for _, channel, message, decoded in reader.iter_decoded_messages():
            fields = [fd.name for fd in decoded.DESCRIPTOR.fields]
            assert tuple(fields) == SCHEMA[channel.topic][1], channel.topic
            assert all(fd.type == fd.TYPE_DOUBLE for fd in decoded.DESCRIPTOR.fields)
            assert message.log_time == message.publish_time == round(decoded.t_s * 1e9)
            rows = got.setdefault(channel.topic, {})
            for name in fields:
                rows.setdefault(name, []).append(getattr(decoded, name))
    assert messages == {t: msg for t, (msg, _) in SCHEMA.items()}
    for topic, (_, fields) in SCHEMA.items():
        for name in fields:
            np.testing.assert_array_equal(np.array(got[topic][name]), run[name],
                                          err_msg=f"{topic} {name}")
    # the noise makes the two speeds differ: a swap of the topics would show
    assert np.max(np.abs(run["omega_meas_rad_s"] - run["omega_rad_s"])) > 0.05
