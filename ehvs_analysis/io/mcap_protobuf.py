"""MCAP files of protobuf messages with fixed-size records, written and read with numpy.

proto2 serializes a set optional field even when it is 0.0, so every message of a type
has the same byte layout (tag, 8-byte little-endian double, in field order): messages
are encoded and decoded as numpy records. A file from another writer whose messages
differ from that layout is decoded with the protobuf runtime instead (slower, same
values). Measured 10x to 40x faster than the mcap libraries' own reader and writer.
"""

from __future__ import annotations

import contextlib
import functools
import io
import os
import re
import struct
import sys
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import zstandard
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from ..errors import RunFileError
from .atomic import atomic_output
from .provenance import package_version

TIME_FIELD = "t_s"

MCAP_MAGIC = b"\x89MCAP0\r\n"
_MSG_HEADER = 31  # opcode 1, length 8, channel 2, sequence 4, log_time 8, publish_time 8
_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")



# ---------------------------------------------------------------------------
# Message types


def _tag_bytes(number: int) -> bytes:
    """Protobuf key of a 64-bit (wire type 1) field, as a varint."""
    key = (number << 3) | 1
    out = bytearray()
    while key >= 0x80:
        out.append((key & 0x7F) | 0x80)
        key >>= 7
    out.append(key)
    return bytes(out)


@dataclass(frozen=True)
class _MessageType:
    """A message type of double fields: its names, numbers and serialized schema."""

    full_name: str
    fields: tuple[str, ...]
    numbers: tuple[int, ...]
    schema_data: bytes

    @functools.cached_property
    def tags(self) -> tuple[bytes, ...]:
        return tuple(_tag_bytes(n) for n in self.numbers)

    @functools.cached_property
    def encoded_size(self) -> int:
        return sum(len(t) + 8 for t in self.tags)

    @classmethod
    def build(cls, package: str, name: str, fields: Sequence[str]) -> _MessageType:
        fd = descriptor_pb2.FileDescriptorProto(
            name=f"{package.replace('.', '/')}/{name}.proto", package=package, syntax="proto2"
        )
        msg = fd.message_type.add(name=name)
        for number, fname in enumerate(fields, start=1):
            msg.field.add(
                name=fname, number=number, json_name=fname,
                type=descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE,
                label=descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL,
            )
        fds = descriptor_pb2.FileDescriptorSet()
        fds.file.append(fd)
        return cls(f"{package}.{name}", tuple(fields), tuple(range(1, len(fields) + 1)),
                   fds.SerializeToString(deterministic=True))

    @classmethod
    def from_schema(cls, name: str, data: bytes) -> _MessageType | None:
        """The double-field layout of schema ``name``, or None if it has other fields."""
        desc = message_class(data, name).DESCRIPTOR
        fields = sorted(desc.fields, key=lambda f: f.number)
        if not fields or any(f.type != f.TYPE_DOUBLE or f.is_repeated for f in fields):
            return None
        return cls(name, tuple(f.name for f in fields), tuple(f.number for f in fields), data)


@functools.lru_cache(maxsize=64)
def message_class(schema_data: bytes, full_name: str) -> type:
    """The protobuf message class of ``full_name`` from a serialized FileDescriptorSet.

    Parameters
    ----------
    schema_data : bytes
        A schema record's data (``FileDescriptorSet``), as stored in the file.
    full_name : str
        Message type, e.g. ``"ehvs.ServoState"``.

    Returns
    -------
    type
        A ``google.protobuf.message.Message`` subclass.
    """
    try:
        fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
        pool = descriptor_pool.DescriptorPool()
        by_name = {fd.name: fd for fd in fds.file}

        def add(fd: descriptor_pb2.FileDescriptorProto) -> None:  # dependencies first
            if by_name.pop(fd.name, None) is None:
                return
            for dep in fd.dependency:
                if dep in by_name:
                    add(by_name[dep])
            pool.Add(fd)

        for fd in list(fds.file):
            add(fd)
        return message_factory.GetMessageClass(pool.FindMessageTypeByName(full_name))
    except Exception as exc:  # protobuf raises several unrelated types
        raise RunFileError(f"schema {full_name!r} is not a valid protobuf FileDescriptorSet: "
                           f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None


# ---------------------------------------------------------------------------
# Writer


def _record(record: Any) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


class ProtobufMcapWriter:
    """Write an MCAP file of protobuf messages with double fields, atomically and fast.

    A context manager: the file appears under ``path`` only when the block exits
    normally (footer written, fsynced, renamed; see `atomic_output`); an exception
    inside the block leaves no file under ``path`` and no temporary file.

    Every message type gets the field ``t_s`` (field 1, simulation time in s) first,
    then its own double fields (2, 3, ... in the order given). Messages are logged
    with ``log_time = publish_time = round(t_s * 1e9)`` ns and ``sequence`` = sample
    index within the `write_samples` call.

    Parameters
    ----------
    path : path-like
        Output file (parents created).
    package : str
        Protobuf package of the message types (default ``"ehvs"``).
    chunk_size_bytes : int
        Uncompressed size a chunk aims at (default 1 MiB).
    compression_level : int
        zstd level (default 3).
    library : str
        Header "library" string.

    Examples
    --------
    >>> with ProtobufMcapWriter("out/run.estimates.mcap") as w:  # doctest: +SKIP
    ...     w.add_metadata("ehvs.estimates", {"source": "runs/constant/dsc.mcap"})
    ...     w.add_attachment("config.json", b"{}", "application/json")
    ...     w.add_topic("/estimator/torque", "TorqueEstimate", ["torque_hat_nm", "torque_std_nm"])
    ...     w.write_samples(t_s, {"/estimator/torque": {"torque_hat_nm": a, "torque_std_nm": s}})

    Notes
    -----
    `write_samples` writes one message per sample on each topic given, all topics
    sharing the time base, interleaved in time order; call it again for topics at
    another rate (their chunks then overlap in time, which MCAP allows). Add
    metadata and attachments before the messages so that a truncated file keeps
    them. Read files back with `read_protobuf_mcap`.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        package: str = "ehvs",
        chunk_size_bytes: int = 1 << 20,
        compression_level: int = 3,
        library: str = "",
    ) -> None:
        if not all(_IDENT.match(p) for p in package.split(".")):
            raise RunFileError(f"protobuf package {package!r}; allowed: dotted identifiers")
        self.path = Path(path)
        self.package = package
        self.chunk_size_bytes = int(chunk_size_bytes)
        self._compressor = zstandard.ZstdCompressor(level=compression_level)
        self._library = library or f"ehvs-analysis/{package_version()}"
        self._stack: contextlib.ExitStack | None = None
        self._f: IO[bytes] | None = None
        self._pos = 0
        self._types: dict[str, _MessageType] = {}
        self._schema_ids: dict[str, int] = {}
        self._schemas: list[Schema] = []
        self._topics: dict[str, tuple[int, _MessageType]] = {}
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._counts: dict[int, int] = {}
        self._t_range: tuple[int, int] | None = None
        self._finished = False

    # -- context management -------------------------------------------------
    def __enter__(self) -> ProtobufMcapWriter:
        stack = contextlib.ExitStack()
        self._f = stack.enter_context(atomic_output(self.path))
        self._stack = stack
        self._emit(MCAP_MAGIC + _record(Header(profile="", library=self._library)))
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> bool:
        assert self._stack is not None
        if exc_type is None:
            try:
                self._finish()
            except BaseException:
                if not self._stack.__exit__(*sys.exc_info()):
                    raise
                return False
        return bool(self._stack.__exit__(exc_type, exc, tb))

    def _emit(self, data: bytes | memoryview) -> None:
        if self._f is None or self._finished:
            raise RunFileError("ProtobufMcapWriter used outside its with-block")
        self._f.write(data)
        self._pos += len(data)

    # -- records ----------------------------------------------------------
    def add_metadata(self, name: str, values: Mapping[str, str]) -> None:
        """Add a metadata record (MCAP metadata maps strings to strings)."""
        record = _record(Metadata(name=name, metadata={str(k): str(v) for k, v in values.items()}))
        self._metadata_indexes.append(MetadataIndex(offset=self._pos, length=len(record), name=name))
        self._emit(record)

    def add_attachment(self, name: str, data: bytes, media_type: str = "application/octet-stream",
                       ) -> None:
        """Add an attachment (times 0: files carry no wall-clock time)."""
        record = _record(Attachment(create_time=0, log_time=0, name=name, media_type=media_type,
                                    data=bytes(data)))
        self._attachment_indexes.append(AttachmentIndex(
            offset=self._pos, length=len(record), log_time=0, create_time=0, data_size=len(data),
            name=name, media_type=media_type))
        self._emit(record)

    def add_message_type(self, name: str, fields: Sequence[str]) -> str:
        """Define message type ``PACKAGE.name`` with ``t_s`` then ``fields`` (doubles).

        Returns the full name. Defining the same name again with other fields is an error.
        """
        fields = tuple(fields)
        bad = [f for f in (name, *fields) if not _IDENT.match(f)]
        if bad or TIME_FIELD in fields or len(set(fields)) != len(fields):
            raise RunFileError(
                f"message type {name!r} fields {list(fields)}; allowed: distinct identifiers, "
                f"not {TIME_FIELD!r} (added as field 1)"
            )
        mt = _MessageType.build(self.package, name, (TIME_FIELD, *fields))
        known = self._types.get(mt.full_name)
        if known is not None and known != mt:
            raise RunFileError(f"message type {mt.full_name} already defined with fields "
                               f"{list(known.fields[1:])}")
        if known is None:
            self._types[mt.full_name] = mt
            schema = Schema(id=len(self._schemas) + 1, name=mt.full_name, encoding="protobuf",
                            data=mt.schema_data)
            self._schemas.append(schema)
            self._schema_ids[mt.full_name] = schema.id
            self._emit(_record(schema))
        return mt.full_name

    def add_topic(self, topic: str, message_type: str, fields: Sequence[str] | None = None) -> None:
        """Register ``topic`` carrying ``message_type`` (defined here when ``fields`` is given)."""
        full = self.add_message_type(message_type, fields) if fields is not None else (
            message_type if "." in message_type else f"{self.package}.{message_type}")
        if full not in self._types:
            raise RunFileError(f"unknown message type {message_type!r}; define it with "
                               "add_message_type or pass fields=")
        mt = self._types[full]
        if topic in self._topics:
            if self._topics[topic][1] != mt:
                raise RunFileError(f"topic {topic} already carries {self._topics[topic][1].full_name}")
            return
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding="protobuf",
                          schema_id=self._schema_ids[full], metadata={})
        self._channels.append(channel)
        self._topics[topic] = (channel.id, mt)
        self._counts[channel.id] = 0
        self._emit(_record(channel))

    def write_samples(self, t_s: np.ndarray, topics: Mapping[str, Mapping[str, Any]]) -> None:
        """Write one message per sample on each topic, interleaved by sample.

        Parameters
        ----------
        t_s : array of float
            Sample times (s), non-decreasing, >= 0; stored in field ``t_s`` and as
            ``log_time`` in ns.
        topics : mapping of topic to mapping of field to array
            Values of each registered topic's fields (every field, arrays of
            ``len(t_s)`` or scalars), converted to float64.
        """
        t = np.ascontiguousarray(t_s, dtype=np.float64).ravel()
        n = t.size
        if n == 0 or not topics:
            return
        if not np.all(np.isfinite(t)) or t[0] < 0 or np.any(np.diff(t) < 0):
            raise RunFileError("write_samples: t_s must be finite, >= 0 and non-decreasing")
        log_time = np.rint(t * 1e9).astype(np.uint64)
        entries = []
        for topic, values in topics.items():
            if topic not in self._topics:
                raise RunFileError(f"write_samples: topic {topic} not registered (add_topic)")
            ch, mt = self._topics[topic]
            missing = [f for f in mt.fields[1:] if f not in values]
            extra = [f for f in values if f not in mt.fields[1:]]
            if missing or extra:
                raise RunFileError(f"write_samples: topic {topic} needs fields {list(mt.fields[1:])}; "
                                   f"missing {missing}, unknown {extra}")
            entries.append((topic, ch, mt, values))

        names: list[str] = []
        formats: list[Any] = []
        for j, (_, _, mt, _) in enumerate(entries):
            names += [f"op{j}", f"len{j}", f"ch{j}", f"seq{j}", f"lt{j}", f"pt{j}"]
            formats += ["u1", "<u8", "<u2", "<u4", "<u8", "<u8"]
            for i, tag in enumerate(mt.tags):
                names += [f"k{j}_{i}", f"v{j}_{i}"]
                formats += [("u1", (len(tag),)), "<f8"]
        row = np.dtype({"names": names, "formats": formats})
        rows = np.empty(n, dtype=row)
        seq = np.arange(n, dtype=np.uint32)
        for j, (topic, ch, mt, values) in enumerate(entries):
            rows[f"op{j}"] = Opcode.MESSAGE
            rows[f"len{j}"] = _MSG_HEADER - 9 + mt.encoded_size
            rows[f"ch{j}"] = ch
            rows[f"seq{j}"] = seq
            rows[f"lt{j}"] = log_time
            rows[f"pt{j}"] = log_time
            for i, (fname, tag) in enumerate(zip(mt.fields, mt.tags, strict=True)):
                rows[f"k{j}_{i}"] = np.frombuffer(tag, np.uint8)
                v = t if i == 0 else np.asarray(values[fname], dtype=np.float64)
                if v.ndim and v.shape != (n,):
                    raise RunFileError(f"write_samples: {topic}.{fname} has "
                                       f"shape {v.shape}, t_s has {n} samples")
                rows[f"v{j}_{i}"] = v
            self._counts[ch] += n
        offsets = [row.fields[f"op{j}"][1] for j in range(len(entries))]
        per_chunk = max(1, self.chunk_size_bytes // row.itemsize)
        for a in range(0, n, per_chunk):
            b = min(n, a + per_chunk)
            self._write_chunk(rows[a:b], log_time[a:b], [e[1] for e in entries], offsets)
        lo, hi = int(log_time[0]), int(log_time[-1])
        self._t_range = (lo, hi) if self._t_range is None else (
            min(lo, self._t_range[0]), max(hi, self._t_range[1]))

    def _write_chunk(self, rows: np.ndarray, log_time: np.ndarray, channels: list[int],
                     offsets: list[int]) -> None:
        content = rows.tobytes()
        data = self._compressor.compress(content)
        t0, t1 = int(log_time[0]), int(log_time[-1])
        body = struct.pack("<QQQII4sQ", t0, t1, len(content), zlib.crc32(content), 4, b"zstd",
                           len(data))
        start = self._pos
        self._emit(struct.pack("<BQ", Opcode.CHUNK, len(body) + len(data)) + body)
        self._emit(data)
        chunk_length = self._pos - start
        index_offsets: dict[int, int] = {}
        index_start = self._pos
        entry = np.dtype([("t", "<u8"), ("o", "<u8")])
        rel = np.arange(len(rows), dtype=np.uint64) * np.uint64(rows.dtype.itemsize)
        for ch, off in zip(channels, offsets, strict=True):
            entries = np.empty(len(rows), dtype=entry)
            entries["t"] = log_time
            entries["o"] = rel + np.uint64(off)
            payload = entries.tobytes()
            index_offsets[ch] = self._pos
            self._emit(struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 6 + len(payload), ch,
                                   len(payload)) + payload)
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=t0, message_end_time=t1, chunk_start_offset=start,
            chunk_length=chunk_length, message_index_offsets=index_offsets,
            message_index_length=self._pos - index_start, compression="zstd",
            compressed_size=len(data), uncompressed_size=len(content)))

    def _finish(self) -> None:
        self._emit(_record(DataEnd(data_section_crc=0)))
        summary_start = self._pos
        builder = RecordBuilder()
        offsets = []
        t0, t1 = self._t_range or (0, 0)
        stats = Statistics(
            message_count=sum(self._counts.values()), schema_count=len(self._schemas),
            channel_count=len(self._channels), attachment_count=len(self._attachment_indexes),
            metadata_count=len(self._metadata_indexes), chunk_count=len(self._chunk_indexes),
            message_start_time=t0, message_end_time=t1, channel_message_counts=dict(self._counts))
        groups = [(Opcode.SCHEMA, self._schemas), (Opcode.CHANNEL, self._channels),
                  (Opcode.STATISTICS, [stats]), (Opcode.CHUNK_INDEX, self._chunk_indexes),
                  (Opcode.ATTACHMENT_INDEX, self._attachment_indexes),
                  (Opcode.METADATA_INDEX, self._metadata_indexes)]
        for opcode, records in groups:
            if not records:
                continue
            group_start = builder.count
            for r in records:
                r.write(builder)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + group_start,
                                         group_length=builder.count - group_start))
        summary_offset_start = summary_start + builder.count
        for o in offsets:
            o.write(builder)
        summary = builder.end()
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start),
                         zlib.crc32(summary))
        self._emit(summary + _record(Footer(summary_start=summary_start,
                                            summary_offset_start=summary_offset_start,
                                            summary_crc=crc)) + MCAP_MAGIC)
        self._finished = True


# ---------------------------------------------------------------------------
# Reader


@dataclass
class McapContents:
    """What `read_protobuf_mcap` found in a file.

    Attributes
    ----------
    path : Path
        The file read.
    topics : dict of str to dict of str to ndarray
        Per topic, each decoded numeric field as a float64 array (one entry per
        message, in log-time order), ``t_s`` included when the schema has it.
    log_time_ns : dict of str to ndarray
        Per topic, the messages' ``log_time`` (uint64 ns).
    schemas : dict of str to str
        Per topic, its schema (message type) name.
    metadata : dict of str to dict of str to str
        Metadata records by name.
    attachments : dict of str to bytes
        Attachments by name.
    skipped : dict of str to str
        Topics not decoded (another message encoding, or a schema that does not
        build), with the reason.
    complete : bool
        False when read from a truncated file with ``recover=True``.
    """

    path: Path
    topics: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    log_time_ns: dict[str, np.ndarray] = field(default_factory=dict)
    schemas: dict[str, str] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    skipped: dict[str, str] = field(default_factory=dict)
    complete: bool = True


class _ChannelPieces:
    """Messages of one channel collected from chunks: (log_times, data rows) pieces."""

    def __init__(self) -> None:
        self.times: list[np.ndarray] = []
        self.blocks: list[np.ndarray | list[bytes]] = []

    def add_block(self, times: np.ndarray, data: np.ndarray) -> None:
        self.times.append(times)
        self.blocks.append(data)

    def add_one(self, log_time: int, data: bytes) -> None:
        self.times.append(np.array([log_time], dtype=np.uint64))
        self.blocks.append([bytes(data)])


def _read_body(record_cls: Any, body: memoryview) -> Any:
    return record_cls.read(ReadDataStream(io.BytesIO(body)))


def _scan_messages(content: memoryview, pieces: dict[int, _ChannelPieces],
                   on_record: Any) -> None:
    """Collect the message records of an uncompressed chunk (or data section slice).

    Runs of records repeating with a fixed period (the same channels and sizes per
    sample, as `ProtobufMcapWriter` writes them) are sliced with numpy; anything
    else is walked record by record.
    """
    n = len(content)
    arr = np.frombuffer(content, dtype=np.uint8)
    pos = 0
    while pos + 9 <= n:
        opcode, length = struct.unpack_from("<BQ", content, pos)
        end = pos + 9 + length
        if end > n:
            raise RunFileError("chunk record overruns its chunk")
        if opcode == Opcode.MESSAGE and length >= 22:
            step = _scan_periodic(content, arr, pos, pieces)
            if step:
                pos += step
                continue
            ch, _, lt = struct.unpack_from("<HIQ", content, pos + 9)
            pieces.setdefault(ch, _ChannelPieces()).add_one(lt, content[pos + _MSG_HEADER:end])
        else:
            on_record(opcode, content[pos + 9:end])
        pos = end


def _scan_periodic(content: memoryview, arr: np.ndarray, start: int,
                   pieces: dict[int, _ChannelPieces]) -> int:
    n = len(content)
    pattern: list[tuple[int, int, int]] = []  # (offset in row, channel, record length)
    pos = start
    seen = set()
    while pos + _MSG_HEADER <= n:
        opcode, length = struct.unpack_from("<BQ", content, pos)
        if opcode != Opcode.MESSAGE or length < 22 or pos + 9 + length > n:
            break
        (ch,) = struct.unpack_from("<H", content, pos + 9)
        if ch in seen:
            break
        seen.add(ch)
        pattern.append((pos - start, ch, length))
        pos += 9 + length
    period = pos - start
    if not pattern or period == 0:
        return 0
    nrows = (n - start) // period
    if nrows < 2:
        return 0
    rows = arr[start:start + nrows * period].reshape(nrows, period)
    ok = np.ones(nrows, dtype=bool)
    for off, ch, length in pattern:
        ok &= rows[:, off] == Opcode.MESSAGE
        ok &= np.ascontiguousarray(rows[:, off + 1:off + 9]).view("<u8")[:, 0] == length
        ok &= np.ascontiguousarray(rows[:, off + 9:off + 11]).view("<u2")[:, 0] == ch
    m = nrows if ok.all() else int(np.argmin(ok))
    if m < 2:
        return 0
    for off, ch, length in pattern:
        times = np.ascontiguousarray(rows[:m, off + 15:off + 23]).view("<u8")[:, 0]
        pieces.setdefault(ch, _ChannelPieces()).add_block(times, rows[:m, off + _MSG_HEADER:off + 9 + length])
    return m * period


def _decompress(compression: str, data: memoryview, size: int) -> bytes:
    if compression == "zstd":
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "":
        return bytes(data)
    if compression == "lz4":
        try:
            import lz4.frame  # type: ignore[import-not-found]
        except ImportError:
            raise RunFileError("chunk compressed with lz4, which is not installed") from None
        return lz4.frame.decompress(bytes(data))
    raise RunFileError(f"chunk compression {compression!r} unsupported; allowed: zstd, lz4, none")


def _decode_channel(pieces: _ChannelPieces, mt: _MessageType | None, schema: Schema
                    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    times = np.concatenate(pieces.times) if pieces.times else np.zeros(0, np.uint64)
    order = None
    if times.size > 1 and np.any(np.diff(times.astype(np.int64)) < 0):
        order = np.argsort(times, kind="stable")
        times = times[order]
    widths = {b.shape[1] if isinstance(b, np.ndarray) else -1 for b in pieces.blocks}
    fixed = mt is not None and widths == {mt.encoded_size}
    if fixed:
        data = np.concatenate(pieces.blocks) if len(pieces.blocks) > 1 else pieces.blocks[0]
        if order is not None:
            data = data[order]
        out: dict[str, np.ndarray] = {}
        pos = 0
        for fname, tag in zip(mt.fields, mt.tags, strict=True):
            if not np.all(data[:, pos:pos + len(tag)] == np.frombuffer(tag, np.uint8)):
                fixed = False
                break
            pos += len(tag)
            out[fname] = np.ascontiguousarray(data[:, pos:pos + 8]).view("<f8")[:, 0].astype(np.float64)
            pos += 8
        if fixed:
            return times, out
    # General path: the protobuf runtime, message by message.
    cls = message_class(schema.data, schema.name)
    numeric = [f for f in cls.DESCRIPTOR.fields if not f.is_repeated and f.type in _NUMERIC_TYPES]
    messages = [bytes(m) for b in pieces.blocks for m in
                (b if isinstance(b, list) else (r.tobytes() for r in b))]
    if order is not None:
        messages = [messages[i] for i in order]
    cols = {f.name: np.empty(len(messages)) for f in numeric}
    try:
        for k, raw in enumerate(messages):
            msg = cls.FromString(raw)
            for f in numeric:
                cols[f.name][k] = getattr(msg, f.name)
    except Exception as exc:
        raise RunFileError(f"message {k} of {schema.name} does not decode: {exc}") from None
    return times, cols


_NUMERIC_TYPES = {
    descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE, descriptor_pb2.FieldDescriptorProto.TYPE_FLOAT,
    descriptor_pb2.FieldDescriptorProto.TYPE_INT64, descriptor_pb2.FieldDescriptorProto.TYPE_UINT64,
    descriptor_pb2.FieldDescriptorProto.TYPE_INT32, descriptor_pb2.FieldDescriptorProto.TYPE_UINT32,
    descriptor_pb2.FieldDescriptorProto.TYPE_SINT64, descriptor_pb2.FieldDescriptorProto.TYPE_SINT32,
    descriptor_pb2.FieldDescriptorProto.TYPE_FIXED64, descriptor_pb2.FieldDescriptorProto.TYPE_FIXED32,
    descriptor_pb2.FieldDescriptorProto.TYPE_SFIXED64, descriptor_pb2.FieldDescriptorProto.TYPE_SFIXED32,
    descriptor_pb2.FieldDescriptorProto.TYPE_BOOL,
}


def as_path(path: Any) -> Path:
    if not isinstance(path, str | os.PathLike) or "\0" in os.fspath(path):
        raise RunFileError(f"path {path!r} is not a file path; allowed: a str or os.PathLike "
                           "naming a file")
    return Path(path)


def check_regular_file(path: Path) -> None:
    """A FIFO or a device would block or never end: only regular files are read."""
    import stat

    try:
        mode = path.stat().st_mode
    except OSError:
        return  # the read that follows reports it
    if not stat.S_ISREG(mode) and not stat.S_ISDIR(mode):
        raise RunFileError(f"{path}: not a regular file; allowed: an MCAP file")


def _read_bytes(path: Path) -> bytes:
    check_regular_file(path)
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise RunFileError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise RunFileError(f"{path}: is a directory, not an MCAP file") from None
    except OSError as exc:
        raise RunFileError(f"{path}: cannot read: {exc.strerror or exc}") from None


FOOTER_TAIL_BYTES = 29 + len(MCAP_MAGIC)  # footer record (opcode, length, 20-byte body), then the magic


def has_footer(tail: bytes) -> bool:
    """Whether bytes ending a file (at least its last `FOOTER_TAIL_BYTES`) end with a footer and the magic."""
    return (len(tail) >= FOOTER_TAIL_BYTES and tail.endswith(MCAP_MAGIC) and tail[-FOOTER_TAIL_BYTES] == Opcode.FOOTER
            and struct.unpack_from("<Q", tail, len(tail) - FOOTER_TAIL_BYTES + 1)[0] == 20)


def read_protobuf_mcap(path: str | os.PathLike[str], *, recover: bool = False) -> McapContents:
    """Read every protobuf topic, metadata record and attachment of an MCAP file.

    Parameters
    ----------
    path : path-like
        An MCAP file (chunked or not, zstd/lz4/uncompressed).
    recover : bool
        Read a truncated file (no footer) up to its last complete record instead
        of raising; ``complete`` is then False.

    Returns
    -------
    McapContents
        Numeric fields as float64 arrays per topic (channels with another message
        encoding are skipped).

    Raises
    ------
    RunFileError
        File missing, not MCAP, truncated (unless ``recover``), or corrupt.
    """
    path = as_path(path)
    buf, complete = _read_mcap_bytes(path, recover=recover)
    out = McapContents(path=path, complete=complete)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    pieces: dict[int, _ChannelPieces] = {}
    on_record = _record_reader(out, schemas, channels, pieces)
    ended = _scan_data_section(path, buf, on_record, recover=recover)
    if complete and not ended:
        raise RunFileError(f"{path}: corrupt MCAP file (data section has no end record)")
    if complete:
        _check_statistics(path, buf, pieces)
    _decode_topics(out, schemas, channels, pieces)
    return out


def _read_mcap_bytes(path: Path, *, recover: bool) -> tuple[bytes, bool]:
    """The file's bytes, and whether it ends with a footer (complete); a truncated file
    is refused unless ``recover``."""
    buf = _read_bytes(path)
    if not buf.startswith(MCAP_MAGIC):
        raise RunFileError(f"{path}: not an MCAP file (no MCAP magic at its start)")
    complete = len(buf) >= len(MCAP_MAGIC) + FOOTER_TAIL_BYTES and has_footer(buf)
    if not complete and not recover:
        raise RunFileError(
            f"{path}: truncated MCAP file (no footer/summary: its writer did not finish); "
            "load_run(path, recover=True) or `ehvs metrics --recover` reads the complete part"
        )
    return buf, complete


def _record_reader(out: McapContents, schemas: dict[int, Schema], channels: dict[int, Channel],
                   pieces: dict[int, _ChannelPieces]) -> Callable[[int, memoryview], None]:
    """The handler of one record (opcode, body) that a message run does not take: it
    fills ``schemas``, ``channels``, ``out``'s metadata and attachments and ``pieces``,
    and opens chunks (whose records come back to it)."""

    def on_record(opcode: int, body: memoryview) -> None:
        if opcode == Opcode.SCHEMA:
            s = _read_body(Schema, body)
            schemas[s.id] = s
        elif opcode == Opcode.CHANNEL:
            c = _read_body(Channel, body)
            channels[c.id] = c
        elif opcode == Opcode.METADATA:
            m = _read_body(Metadata, body)
            out.metadata[m.name] = dict(m.metadata)
        elif opcode == Opcode.ATTACHMENT:
            a = _read_body(Attachment, body)
            out.attachments[a.name] = a.data
        elif opcode == Opcode.CHUNK:
            _scan_chunk(body, pieces, on_record)
        elif opcode == Opcode.MESSAGE:
            ch, _, lt = struct.unpack_from("<HIQ", body, 0)
            pieces.setdefault(ch, _ChannelPieces()).add_one(lt, body[22:])

    return on_record


def _scan_chunk(body: memoryview, pieces: dict[int, _ChannelPieces],
                on_record: Callable[[int, memoryview], None]) -> None:
    """Decompress a chunk record's body, check its CRC and collect its records."""
    _, _, size, crc, clen = struct.unpack_from("<QQQII", body, 0)
    compression = bytes(body[32:32 + clen]).decode()
    (dlen,) = struct.unpack_from("<Q", body, 32 + clen)
    data = body[40 + clen:40 + clen + dlen]
    if len(data) != dlen:
        raise RunFileError("chunk data overruns its record")
    try:
        content = _decompress(compression, data, size)
    except zstandard.ZstdError as exc:
        raise RunFileError(f"chunk does not decompress: {exc}") from None
    if crc and zlib.crc32(content) != crc:
        raise RunFileError("chunk CRC mismatch")
    _scan_messages(memoryview(content), pieces, on_record)


def _scan_data_section(path: Path, buf: bytes, on_record: Callable[[int, memoryview], None],
                       *, recover: bool) -> bool:
    """Hand each record of the data section to ``on_record``; whether its end record was
    reached. A record that does not decode raises, or (``recover``) ends the section."""
    view = memoryview(buf)
    pos, n = len(MCAP_MAGIC), len(buf)
    while pos + 9 <= n:
        opcode, length = struct.unpack_from("<BQ", buf, pos)
        end = pos + 9 + length
        if end > n:
            break
        if opcode == Opcode.DATA_END:
            return True
        try:
            on_record(opcode, view[pos + 9:end])
        except Exception as exc:  # mcap's parsers raise EndOfFile, struct.error, ValueError...
            if not recover:
                raise RunFileError(f"{path}: corrupt MCAP file: record at byte {pos} does not "
                                   f"decode ({str(exc) or type(exc).__name__})") from None
            break
        pos = end
    return False


def _decode_topics(out: McapContents, schemas: dict[int, Schema], channels: dict[int, Channel],
                   pieces: dict[int, _ChannelPieces]) -> None:
    """Decode each protobuf channel's messages into ``out``'s topics; note the others
    in ``out.skipped`` with the reason."""
    for ch_id, chan in sorted(channels.items()):
        schema = schemas.get(chan.schema_id)
        if chan.message_encoding != "protobuf" or schema is None or schema.encoding != "protobuf":
            out.skipped[chan.topic] = (f"message encoding {chan.message_encoding!r}, schema "
                                       f"encoding {schema.encoding if schema else None!r}")
            continue
        try:
            mt = _MessageType.from_schema(schema.name, schema.data)
        except RunFileError as exc:
            out.skipped[chan.topic] = str(exc)
            continue
        times, cols = _decode_channel(pieces.get(ch_id, _ChannelPieces()), mt, schema)
        out.topics[chan.topic] = cols
        out.log_time_ns[chan.topic] = times
        out.schemas[chan.topic] = schema.name


def read_summary(path: Path, stream: IO[bytes]) -> tuple[Any, Any]:
    """Parse footer and summary with mcap's seeking reader."""
    from mcap.reader import SeekingReader

    try:
        reader = SeekingReader(stream)
        summary = reader.get_summary()
        return reader, summary
    except Exception as exc:  # mcap raises struct/EndOfFile/McapError on damage
        raise RunFileError(f"{path}: unreadable MCAP summary: {exc or type(exc).__name__}") from None


def _check_statistics(path: Path, buf: bytes, pieces: dict[int, _ChannelPieces]) -> None:
    _, summary = read_summary(path, io.BytesIO(buf))
    if summary is None or summary.statistics is None:
        return
    for ch, expected in summary.statistics.channel_message_counts.items():
        got = sum(len(t) for t in pieces[ch].times) if ch in pieces else 0
        if got != expected:
            raise RunFileError(f"{path}: channel {ch} holds {got} messages, its summary says {expected}")


