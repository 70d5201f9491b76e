"""The run file's layout against a fixed schema, read by the mcap library itself.

The other run-file tests read files with the package's own reader, which shares the
writer's topic table: swapping a channel between two topics passes them all. Here the
schema is written out in full, once, and must equal the table of runs/README.md (the
documentation users read); the file is decoded with ``mcap`` and
``mcap-protobuf-support``, not with ehvs, and each field is compared with the channel
it is documented to hold, on a run with measurement noise (so the true and the
measured speed differ).
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from ehvs_analysis import SCENARIOS, simulate, write_run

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
