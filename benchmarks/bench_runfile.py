"""Wall time and size of a run file: the 2 s paper case at 10 kHz (20001 samples x 5 topics).

Times `write_run` (encode, compress, fsync, rename) and `load_run` (read, decompress,
decode, verify SHA-256) on the ``torque-step`` case under ``adaptive-dsc``, and, for
comparison, the same messages through the plain ``mcap`` library: its ``Writer``
with messages built by the protobuf runtime, and its reader with
mcap-protobuf-support's decoder. Budget (issue 3): write <= 1 s, read <= 1 s,
file <= 8 MB.

Usage: ``python benchmarks/bench_runfile.py [--repeat 5] [--baseline]``
"""

from __future__ import annotations

import argparse
import io
import statistics
import tempfile
import time
from pathlib import Path

from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_protobuf.decoder import DecoderFactory

from ehvs_analysis import load_run, simulate, write_run
from ehvs_analysis.io.mcap_protobuf import message_class, read_protobuf_mcap
from ehvs_analysis.io.runfile import RUN_TOPICS


def _best(times: list[float]) -> str:
    return f"min {min(times) * 1e3:7.1f} ms, median {statistics.median(times) * 1e3:7.1f} ms"


def baseline(path: Path, run) -> tuple[float, float, int]:
    """Write the same messages with mcap's Writer + protobuf runtime, read with its decoder."""
    contents = read_protobuf_mcap(path)
    with open(path, "rb") as f:
        schemas = {s.name: s for s in make_reader(f).get_summary().schemas.values()}
    t0 = time.perf_counter()
    buf = io.BytesIO()
    w = Writer(buf)
    w.start()
    chans = []
    for topic, (message, fields) in RUN_TOPICS.items():
        s = schemas[f"ehvs.{message}"]
        sid = w.register_schema(s.name, "protobuf", s.data)
        cols = [contents.topics[topic][f] for f in ("t_s", *fields)]
        chans.append((w.register_channel(topic, "protobuf", sid), message_class(s.data, s.name),
                      ("t_s", *fields), cols))
    lt = contents.log_time_ns["/servo/state"].tolist()
    for k in range(len(run)):
        for cid, cls, fields, cols in chans:
            msg = cls(**{f: float(c[k]) for f, c in zip(fields, cols, strict=True)})
            w.add_message(cid, lt[k], msg.SerializeToString(), lt[k])
    w.finish()
    t_write = time.perf_counter() - t0
    t0 = time.perf_counter()
    buf.seek(0)
    n = sum(1 for _ in make_reader(buf, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    t_read = time.perf_counter() - t0
    assert n == len(run) * len(RUN_TOPICS)
    return t_write, t_read, len(buf.getvalue())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--baseline", action="store_true",
                        help="also time the plain mcap Writer/reader (slow: several seconds)")
    args = parser.parse_args()
    run = simulate("torque-step", "adaptive-dsc")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "torque-step" / "adaptive-dsc.mcap"
        write_run(run, path)  # warm-up: imports, git query, caches
        load_run(path)
        writes, reads = [], []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            write_run(run, path)
            writes.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            back = load_run(path)
            reads.append(time.perf_counter() - t0)
        assert back.data_hash() == run.data_hash()
        size = path.stat().st_size
        n_msg = len(run) * len(RUN_TOPICS)
        print(f"run: {run.name}, {len(run)} samples x {len(RUN_TOPICS)} topics = {n_msg} messages")
        print(f"write_run: {_best(writes)}   (budget 1000 ms)")
        print(f"load_run:  {_best(reads)}   (budget 1000 ms)")
        print(f"file:      {size / 1e6:.2f} MB   (budget 8 MB)")
        if args.baseline:
            tw, tr, sz = baseline(path, run)
            print(f"plain mcap Writer + protobuf runtime: write {tw * 1e3:.0f} ms, "
                  f"read+decode {tr * 1e3:.0f} ms, {sz / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
